import pytest

from taichi_cfd.runtime import init_taichi


@pytest.fixture
def taichi():
    """A fresh Taichi runtime on the CPU in fp32 (Taichi is never initialised at import)."""
    init_taichi("cpu", threads=2, precision="fp32")
    yield


@pytest.fixture
def taichi64():
    """A fresh Taichi runtime in fp64, for comparisons to round-off."""
    init_taichi("cpu", threads=2, precision="fp64")
    yield
