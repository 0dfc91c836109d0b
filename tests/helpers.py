"""Small configurations shared by the tests."""

from taichi_cfd.config import load_config  # noqa: E402


def small_unconfined(*extra: str):
    """A 10-cells-per-D unconfined case on a short domain (131 x 80 cells)."""
    return load_config(None, ["flow.cells_per_d=10", "flow.x_min=-3", "flow.x_max=10", "flow.y_half=4",
                              "observation.x_max=9", "observation.y_min=-2", "observation.y_max=2", *extra])


def small_dfg(*extra: str):
    return load_config(None, ["flow.case='dfg'", "flow.cells_per_d=10", "flow.re=20", "flow.u_lattice=0.05",
                              "observation.x_min=-1.5", "observation.y_min=-1.5", "observation.y_max=1.5", *extra])


# The tiny budget of every stage of the demo and the study (tests/test_cli.py, tests/test_study.py)
TINY_SETS = ["--set", "sim.snapshots=24", "--set", "sim.warmup_min=20", "--set", "sim.warmup_max=30",
             "--set", "mpc.horizon=6", "--set", "mpc.history=6", "--set", "model.widths=[4, 8]",
             "--set", "model.latent=6", "--set", "train.window=9", "--set", "train.epochs=2", "--set", "train.batch=4",
             "--set", "train.group=2", "--set", "eval.history=4", "--set", "eval.horizons=[8]",
             "--set", "eval.sequences=8"]
# The demo's options inside the study; `koop demo` with these and TINY_SETS on the study's re50 folder
# finds every stage done (tests/test_cli.py)
TINY_DEMO = ["--validate-cells", "10", "--windows", "2", "--campaign-scale", "1", "--control-steps", "20",
             "--unforced-epochs", "2", "--baselines", "--starts", "2", "--goal", "re45"]
