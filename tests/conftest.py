import os

import numpy as np
import pytest

from clvox.cl import get_runtime


@pytest.fixture(scope="session")
def runtime():
    """The OpenCL runtime the tests run on ($CLVOX_DEVICE, else the default device)."""
    return get_runtime(os.environ.get("CLVOX_DEVICE"))


@pytest.fixture(scope="module")
def waving_frames(tmp_path_factory):
    """Four frames of a waving weave written with clvox.io.bcc.write (frame_0001.bcc ...); frame 3
    is truncated (a bad file among good ones)."""
    import clvox
    from clvox.io import bcc

    folder = tmp_path_factory.mktemp("frames")
    base = clvox.generate.plain_weave(3, 3, spacing=1.0, radius=0.3)
    for f in range(1, 5):
        yarns = [y + np.stack([0 * y[:, 0], 0 * y[:, 0], 0.3 * np.sin(0.8 * y[:, 0] + f)], axis=1)
                 for y in base.yarns]
        bcc.write(clvox.Scene(yarns, radius=0.3), folder / f"frame_{f:04d}.bcc")
    bad = folder / "frame_0003.bcc"
    bad.write_bytes(bad.read_bytes()[:100])
    return folder


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def no_slice_downloads(monkeypatch):
    """Any copy of a slices field from the device to the host raises (Slices.field is the only
    place that copies one); yields the list of the Slices objects whose field was read on the host."""
    from clvox.types.slices import Slices

    read, field = [], Slices.field

    def guarded(self, name):
        if name not in self.host_fields:
            raise AssertionError(f"slices field {name!r} copied from the device to the host")
        read.append(self)
        return field(self, name)

    monkeypatch.setattr(Slices, "field", guarded)
    yield read
