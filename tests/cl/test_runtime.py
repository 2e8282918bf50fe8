import os
import subprocess
import sys

import pytest

from clvox import DeviceError
from clvox.cl import get_runtime, kernel_source, list_devices, select_device
from clvox.cl import programs


def test_a_device_is_found():
    assert list_devices(), "no OpenCL device: is PoCL installed?"


def test_spec_matching_no_device_lists_devices():
    with pytest.raises(DeviceError) as err:
        select_device("no-such-device-xyz")
    text = str(err.value)
    assert "matches no OpenCL device" in text and "0:0" in text


def test_env_variable_selects_device(monkeypatch):
    monkeypatch.setenv("CLVOX_DEVICE", "no-such-device-xyz")
    with pytest.raises(DeviceError, match=r"\$CLVOX_DEVICE 'no-such-device-xyz'"):
        select_device()
    first = list_devices()[0]
    monkeypatch.setenv("CLVOX_DEVICE", first.spec)
    assert select_device() == first.device


def test_index_and_kind_specs():
    first = list_devices()[0]
    assert select_device(first.spec) == first.device
    assert select_device(first.kind) is not None


def test_includes_are_expanded_once():
    src = kernel_source("resampling/frames")
    assert "#include" not in src
    assert src.count("#define CLVOX_COMMON_CL") == 1


def test_program_cache_reuses_binaries(tmp_path, monkeypatch, runtime):
    monkeypatch.setenv("CLVOX_CACHE_DIR", str(tmp_path))
    programs.build_program(runtime.context, runtime.device, "resampling/frames")
    files = list(tmp_path.glob("*.bin"))
    assert len(files) == 1
    # a corrupt cache entry is rebuilt, not fatal
    files[0].write_bytes(b"junk")
    prog = programs.build_program(runtime.context, runtime.device, "resampling/frames")
    assert prog.yarn_frames is not None
    # a different define is a different program
    programs.build_program(runtime.context, runtime.device, "resampling/spline", {"ARC_LENGTH": None})
    assert len(list(tmp_path.glob("*.bin"))) == 2


def test_runtime_is_shared(runtime):
    assert get_runtime(runtime.device) is runtime
    assert get_runtime(runtime) is runtime


def test_build_errors_name_the_file(runtime, tmp_path, monkeypatch):
    (tmp_path / "broken.cl").write_text("__kernel void k() { this is not C; }")
    monkeypatch.setattr(programs, "kernel_dir", lambda: tmp_path)
    with pytest.raises(DeviceError, match="kernels/broken.cl failed to build"):
        programs.build_program(runtime.context, runtime.device, "broken")


def test_cli_info_lists_devices():
    env = {k: v for k, v in os.environ.items() if k != "CLVOX_DEVICE"}
    out = subprocess.run([sys.executable, "-m", "clvox", "info"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert "platform 0:" in out.stdout and "selected (default)" in out.stdout


def test_cli_info_bad_device_fails_clearly():
    out = subprocess.run([sys.executable, "-m", "clvox", "info", "--device", "nope"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "matches no OpenCL device" in out.stderr and "Traceback" not in out.stderr
