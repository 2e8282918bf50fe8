import os

import numpy as np
import pytest

from clvox.cl import get_runtime


@pytest.fixture(scope="session")
def runtime():
    """The OpenCL runtime the tests run on ($CLVOX_DEVICE, else the default device)."""
    return get_runtime(os.environ.get("CLVOX_DEVICE"))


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
