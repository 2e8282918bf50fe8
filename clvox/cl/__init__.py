"""OpenCL runtime: device selection, contexts and queues, kernel sources and the program cache."""
from .programs import build_program, kernel_source
from .runtime import (DeviceEntry, Runtime, describe_devices, get_runtime, host_memory_available, list_devices,
                      round_up, select_device, select_devices, sub_devices)

__all__ = ["DeviceEntry", "Runtime", "build_program", "describe_devices", "get_runtime", "host_memory_available",
           "kernel_source", "list_devices", "round_up", "select_device", "select_devices", "sub_devices"]
