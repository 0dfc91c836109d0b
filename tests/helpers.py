"""Small configurations shared by the tests."""

from taichi_cfd.config import load_config  # noqa: E402


def small_unconfined(*extra: str):
    """A 10-cells-per-D unconfined case on a short domain (131 x 80 cells)."""
    return load_config(None, ["flow.cells_per_d=10", "flow.x_min=-3", "flow.x_max=10", "flow.y_half=4",
                              "observation.x_max=9", "observation.y_min=-2", "observation.y_max=2", *extra])


def small_dfg(*extra: str):
    return load_config(None, ["flow.case='dfg'", "flow.cells_per_d=10", "flow.re=20", "flow.u_lattice=0.05",
                              "observation.x_min=-1.5", "observation.y_min=-1.5", "observation.y_max=1.5", *extra])
