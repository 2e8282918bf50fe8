"""OpenCL runtime: device selection, contexts and queues, kernel sources and the program cache, and
the one launcher of kernels, buffers and stage timings (:mod:`.launch`)."""
from .runtime import (DeviceEntry, Runtime, describe_devices, get_runtime, host_memory_available,  # noqa: I001
                      list_devices, round_up, select_device, select_devices,
                      sub_devices)  # first: it prepares PoCL's cache directory
from .launch import Launcher, StageTimes, free_memory, launcher
from .programs import build_program, kernel_source

__all__ = ["DeviceEntry", "Launcher", "Runtime", "StageTimes", "build_program", "describe_devices", "free_memory",
           "get_runtime", "host_memory_available", "kernel_source", "launcher", "list_devices", "round_up",
           "select_device", "select_devices", "sub_devices"]
