"""setup.cfg lists every package of clvox/ and ships every kernel and shader of kernels/."""
import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_and_kernel_folder_is_shipped():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    packages = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "clvox").rglob("__init__.py")}
    assert packages <= listed, sorted(packages - listed)
    patterns = [s.strip() for s in cfg["options.package_data"]["clvox.kernels"].split(",")]
    kernels = ROOT / "kernels"
    shipped = {p for pattern in patterns for p in kernels.glob(pattern)}
    sources = {p for p in kernels.rglob("*") if p.is_file()}
    assert sources <= shipped, sorted(str(p.relative_to(kernels)) for p in sources - shipped)
