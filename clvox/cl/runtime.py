"""OpenCL devices, contexts and queues.

Device selection, in order of precedence:
  1. the ``device`` argument of a clvox call (a spec string or a ``pyopencl.Device``);
  2. the environment variable ``CLVOX_DEVICE``;
  3. the default: the first GPU of any platform, else the first CPU device of PoCL, else the
     first device found.

A spec string is ``"gpu"``, ``"cpu"``, ``"P:D"`` (platform and device index as ``clvox info``
prints them) or a case-insensitive part of ``"<platform name> / <device name>"`` such as
``"pocl"`` or ``"nvidia"``. A spec that matches no device raises :class:`DeviceError` listing
the devices there are.

Several devices (:func:`select_devices`): ``"all"`` (every GPU, else every device), a spec
string (every device it matches: ``"nvidia"`` is every NVIDIA GPU) or a list of specs;
:func:`sub_devices` splits one device into equal sub-devices (PoCL's CPU device can be split).
"""
from __future__ import annotations

import os
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import DeviceError

ENV_DEVICE = "CLVOX_DEVICE"


def _ensure_pocl_cache_dir() -> None:
    """PoCL silently drops its device when its kernel cache directory is not writable."""
    if "POCL_CACHE_DIR" in os.environ:
        return
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "pocl"
    try:
        default.mkdir(parents=True, exist_ok=True)
        if os.access(default, os.W_OK):
            return
    except OSError:
        pass
    os.environ["POCL_CACHE_DIR"] = tempfile.mkdtemp(prefix="clvox-pocl-")


_ensure_pocl_cache_dir()

import pyopencl as cl  # noqa: E402  (PoCL reads POCL_CACHE_DIR when it loads)


@dataclass(frozen=True)
class DeviceEntry:
    """One OpenCL device as ``clvox info`` lists it."""

    platform_index: int
    device_index: int
    platform: cl.Platform
    device: cl.Device

    @property
    def spec(self) -> str:
        return f"{self.platform_index}:{self.device_index}"

    @property
    def label(self) -> str:
        return f"{self.platform.name.strip()} / {self.device.name.strip()}"

    @property
    def kind(self) -> str:
        t = self.device.type
        if t & cl.device_type.GPU:
            return "gpu"
        if t & cl.device_type.CPU:
            return "cpu"
        return "accelerator" if t & cl.device_type.ACCELERATOR else "other"


def list_devices() -> list[DeviceEntry]:
    """Every OpenCL device of every platform the ICD loader finds."""
    entries = []
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    for pi, platform in enumerate(platforms):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        for di, device in enumerate(devices):
            entries.append(DeviceEntry(pi, di, platform, device))
    return entries


def describe_devices(entries: list[DeviceEntry] | None = None) -> str:
    """A few lines naming each device with the spec that selects it."""
    entries = list_devices() if entries is None else entries
    if not entries:
        return "  (no OpenCL device found: install PoCL, e.g. `apt-get install pocl-opencl-icd`)"
    return "\n".join(f"  {e.spec}  [{e.kind}]  {e.label}" for e in entries)


def select_device(spec: "str | cl.Device | None" = None) -> cl.Device:
    """The device named by ``spec``, ``$CLVOX_DEVICE`` or the default (see module docstring)."""
    if isinstance(spec, cl.Device):
        return spec
    entries = list_devices()
    if not entries:
        raise DeviceError("no OpenCL device found\n" + describe_devices(entries))
    origin = "device argument"
    if spec is None and os.environ.get(ENV_DEVICE):
        spec, origin = os.environ[ENV_DEVICE], f"${ENV_DEVICE}"
    if spec is None:
        for wanted in ("gpu", "pocl-cpu", "cpu"):
            for e in entries:
                if wanted == "pocl-cpu":
                    if e.kind == "cpu" and "portable computing language" in e.platform.name.lower():
                        return e.device
                elif e.kind == wanted:
                    return e.device
        return entries[0].device
    text = spec.strip().lower()
    matches = []
    if ":" in text and all(part.isdigit() for part in text.split(":", 1)):
        matches = [e for e in entries if e.spec == text]
    elif text in ("gpu", "cpu", "accelerator"):
        matches = [e for e in entries if e.kind == text]
    else:
        aliases = {"pocl": "portable computing language"}
        needle = aliases.get(text, text)
        matches = [e for e in entries if needle in e.label.lower()]
    if not matches:
        raise DeviceError(f"{origin} {spec!r} matches no OpenCL device; available devices:\n"
                          + describe_devices(entries))
    return matches[0].device


def select_devices(spec: "str | cl.Device | Runtime | list | tuple | None" = None) -> list:
    """The devices (or runtimes, where given) named by ``spec`` (see the module docstring), in
    ``clvox info`` order for a string."""
    if spec is None or isinstance(spec, (cl.Device, Runtime)):
        return [spec if spec is not None else select_device(None)]
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise DeviceError("devices must name at least one device")
        return [d if isinstance(d, Runtime) else select_device(d) for d in spec]
    if not isinstance(spec, str):
        raise DeviceError(f"devices must be 'all', a device spec or a list of them, got {spec!r}")
    entries = list_devices()
    if not entries:
        raise DeviceError("no OpenCL device found\n" + describe_devices(entries))
    text = spec.strip().lower()
    if text == "all":
        gpus = [e.device for e in entries if e.kind == "gpu"]
        return gpus or [e.device for e in entries]
    if ":" in text and all(part.isdigit() for part in text.split(":", 1)):
        return [select_device(spec)]
    if text in ("gpu", "cpu", "accelerator"):
        matches = [e.device for e in entries if e.kind == text]
    else:
        needle = {"pocl": "portable computing language"}.get(text, text)
        matches = [e.device for e in entries if needle in e.label.lower()]
    if not matches:
        raise DeviceError(f"devices {spec!r} matches no OpenCL device; available devices:\n"
                          + describe_devices(entries))
    return matches


_sub_devices: dict = {}


def sub_devices(device: "str | cl.Device | None", n: int) -> list:
    """``device`` split into ``n`` sub-devices of equal compute units (created once per process)."""
    dev = select_device(device)
    cu = int(dev.max_compute_units)
    if int(n) < 1 or cu // int(n) < 1:
        raise DeviceError(f"cannot split {dev.name.strip()} ({cu} compute units) into {n} sub-devices")
    most = int(getattr(dev, "partition_max_sub_devices", 0) or 0)
    if most < int(n):
        raise DeviceError(f"{dev.name.strip()} cannot be partitioned into {n} sub-devices "
                          f"(CL_DEVICE_PARTITION_MAX_SUB_DEVICES is {most})")
    key = (dev.int_ptr, int(n))
    with _runtimes_lock:
        if key not in _sub_devices:
            try:
                subs = dev.create_sub_devices([cl.device_partition_property.EQUALLY, cu // int(n)])
            except (cl.Error, cl.LogicError, cl.RuntimeError) as exc:
                raise DeviceError(f"{dev.name.strip()} cannot be partitioned into sub-devices: {exc}") from exc
            _sub_devices[key] = list(subs[:int(n)])
        return _sub_devices[key]


@dataclass
class Runtime:
    """A device with its context, an in-order profiling queue and its built programs."""

    device: cl.Device
    context: cl.Context
    queue: cl.CommandQueue
    _programs: dict = field(default_factory=dict, repr=False)
    _kernels: dict = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def create(cls, device: cl.Device) -> "Runtime":
        """A new runtime of its own (context, queue, programs) on ``device``; :func:`get_runtime`
        shares one per device."""
        ctx = cl.Context([device])
        return cls(device, ctx, cl.CommandQueue(ctx, device, properties=cl.command_queue_properties.PROFILING_ENABLE))

    @property
    def name(self) -> str:
        return f"{self.device.platform.name.strip()} / {self.device.name.strip()}"

    @property
    def is_gpu(self) -> bool:
        return bool(self.device.type & cl.device_type.GPU)

    @property
    def shares_host_memory(self) -> bool:
        """Whether the device's global memory is the host's (CPU devices such as PoCL)."""
        return bool(self.device.host_unified_memory) and not self.is_gpu

    def program(self, name: str, defines: dict | None = None, options=()) -> cl.Program:
        """The built program of ``kernels/<name>.cl`` with ``defines`` as ``-D`` options and extra
        compiler ``options`` (e.g. ``-cl-fp32-correctly-rounded-divide-sqrt``)."""
        from .programs import build_program

        key = (name, tuple(sorted((defines or {}).items())), tuple(options))
        with self._lock:
            prog = self._programs.get(key)
            if prog is None:
                prog = build_program(self.context, self.device, name, defines, tuple(options))
                self._programs[key] = prog
        return prog

    def kernel(self, program_name: str, kernel_name: str, defines: dict | None = None, options=()) -> cl.Kernel:
        """A kernel of a built program, created once and shared; clvox launches it through
        :meth:`clvox.cl.Launcher.launch` (typed scalar arguments, stage timings)."""
        key = (program_name, kernel_name, tuple(sorted((defines or {}).items())), tuple(options))
        k = self._kernels.get(key)
        if k is None:
            k = self._kernels[key] = cl.Kernel(self.program(program_name, defines, options), kernel_name)
        return k


_runtimes: dict = {}
_runtimes_lock = threading.Lock()


def get_runtime(device: "str | cl.Device | Runtime | None" = None) -> Runtime:
    """The shared :class:`Runtime` of a device (created once per process and device)."""
    if isinstance(device, Runtime):
        return device
    dev = select_device(device)
    key = (dev.platform.name, dev.name, dev.int_ptr)
    with _runtimes_lock:
        rt = _runtimes.get(key)
        if rt is None:
            rt = _runtimes[key] = Runtime.create(dev)
    return rt


def host_memory_available() -> int:
    """Bytes of host memory a new allocation can get now: the kernel's MemAvailable, less where a
    cgroup (container) limit leaves less; the physical memory where /proc/meminfo is missing."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit, usage in (("memory.max", "memory.current"), ("memory/memory.limit_in_bytes",
                                                             "memory/memory.usage_in_bytes")):
        try:
            cap = Path("/sys/fs/cgroup", limit).read_text().strip()
            used = int(Path("/sys/fs/cgroup", usage).read_text().strip())
        except (OSError, ValueError):
            continue
        if cap.isdigit():
            avail = min(avail, max(0, int(cap) - used))
    return int(avail)


def round_up(n: int, multiple: int) -> int:
    """``n`` rounded up to a multiple of ``multiple`` (global sizes padded to the local size)."""
    return ((int(n) + multiple - 1) // multiple) * multiple
