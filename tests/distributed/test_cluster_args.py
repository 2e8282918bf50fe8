"""The cluster options without a cluster: one-line errors (dask missing, a single scene, both
options), the per-worker device mapping, and that ``import clvox`` does not import dask."""
import subprocess
import sys

import pytest

import clvox
from clvox.commands import main
from clvox.errors import ClvoxError, InputError


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "weave.npz"
    clvox.save_scene(clvox.generate.plain_weave(2, 2, radius=0.3), path)
    return path


def test_import_clvox_does_not_import_dask():
    code = "import sys, clvox; clvox.voxelize; print('distributed' in sys.modules or 'dask' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_missing_dask_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    rc = main(["prep", str(tmp_path / "frame_%04d.bcc"), "-o", str(tmp_path / "out"), "--workers", "2"])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.count("\n") == 1 and "pip install 'clvox[dask]'" in err and err.startswith("clvox prep: ")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, needle", [
    (["--workers", "2"], "apply to a numbered sequence"),
    (["--workers", "0"], "--workers"),
])
def test_cluster_options_refused_one_line(scene, tmp_path, capsys, argv, needle):
    pattern = str(scene) if "sequence" in needle else str(tmp_path / "frame_%04d.bcc")
    rc = main(["prep", pattern, "-o", str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_workers_and_scheduler_together_are_refused(tmp_path, capsys):
    (tmp_path / "frame_0001.bcc").write_bytes(b"")
    rc = main(["prep", str(tmp_path / "frame_%04d.bcc"), "-o", str(tmp_path / "out"), "--workers", "2",
               "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2 and "not both" in capsys.readouterr().err


def test_device_mapping_gives_each_worker_its_spec():
    from clvox.distributed.cluster import device_specs
    from clvox.distributed.plugin import DevicePlugin

    specs = device_specs("0:0, 0:1")
    assert specs == ["0:0", "0:1"]
    plugin = DevicePlugin(specs)
    assert [plugin.spec_for(k) for k in range(4)] == ["0:0", "0:1", "0:0", "0:1"]
    assert DevicePlugin(["gpu"]).spec_for("head-node") == "gpu"
    assert DevicePlugin(None).spec_for(0) is None  # the worker's $CLVOX_DEVICE, else the default
    with pytest.raises(ClvoxError, match="dask worker --name"):
        plugin.spec_for("head-node")
    with pytest.raises(InputError, match="--device"):
        device_specs("0:0,,0:1")


def test_a_spec_matching_several_devices_gives_worker_k_the_kth(monkeypatch):
    import clvox.cl
    from clvox.distributed.plugin import DevicePlugin

    gpus = ["gpu 0", "gpu 1", "gpu 2"]
    monkeypatch.setattr(clvox.cl, "select_devices", lambda spec: gpus if spec == "gpu" else [f"only {spec}"])
    plugin = DevicePlugin(["gpu"])
    assert [plugin.device_for(k) for k in range(4)] == ["gpu 0", "gpu 1", "gpu 2", "gpu 0"]
    assert plugin.device_for("head-node") == "gpu 0"
    assert DevicePlugin(["0:1", "gpu"]).device_for(2) == "only 0:1"
    assert DevicePlugin(None).device_for(5) is None
