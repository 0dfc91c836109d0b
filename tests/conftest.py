import pytest

from taichi_cfd.runtime import init_taichi


@pytest.fixture(scope="session")
def taichi():
    """Initialise Taichi once per test session on the CPU (never at import)."""
    init_taichi("cpu", threads=2)
    yield

