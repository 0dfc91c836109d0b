"""koop: simulate, learn and control unsteady cylinder flow (Morton et al., NeurIPS 2018).

The application layer over the three libraries (``taichi_cfd`` -> files -> ``learn`` -> model ->
``mpc``): the project config, the demo, the study, the benchmarks and the terminal side. The main
API in a few names (each loaded on first use, so ``import koop`` starts neither Taichi nor torch)::

    import koop

    sets = ["sim.snapshots=128", "forcing.kind='steps'", "model.kind='dmd'", "eval.horizons=[32]",
            "eval.table_steps=[32]", "mpc.steps=40"]
    k = koop.load_config("configs/tiny.toml", sets)
    koop.init(k, "cpu")                                      # Taichi and torch with the config's threads
    ep = koop.simulate(k.sim, "runs/api/steps.h5")           # warm-up, then 128 snapshots under random input steps
    m = koop.train(k.sim, k.learn, [ep.path], "runs/api/dmd")  # the model folder: m.out
    t = koop.load_config("configs/tiny.toml", [*sets, f"sim.initial='{ep.path}'"])
    test = koop.simulate(t.sim, "runs/api/test.h5")          # the 128 snapshots after them, unseen
    r = koop.evaluate([m.out], [test.path], "runs/api/eval")  # r.evaluation.table: DMD beside the mean field
    g = koop.load_config("configs/tiny.toml", ["flow.re=45", "sim.steady_max=300"])
    goal = koop.steady(g.sim, "runs/api/goal_re45.h5")       # the MPC's goal: the Re 45 steady state (the demo's)
    c = koop.run_mpc(k.sim, k.control.mpc, m.out, goal.path, ep.path, "runs/api/mpc")  # from ep's final state
    print(r.evaluation.table, c.lift_ratio, c.verdict)

``koop.run_pcontrol(k.sim, k.control.pcontrol, ep.path, "runs/api/pcontrol")`` closes the loop with the
P-law instead, and ``koop.run_demo(k.sim, k.learn, "runs/demo", control=k.control, campaign=k.campaign)``
runs the whole loop, cached and resumable (``koop demo``). Each function refuses a bad argument - a string
where a list of files is expected, the whole ``k`` for ``k.sim`` - with one line, a ``KoopError``, as the
command line does (``taichi_cfd.errors``).
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("koop")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0.0.0+unknown"

# name -> (module, attribute)
_API = {
    "load_config": ("koop.config", "load"),            # a TOML file + --set overrides -> KoopConfig
    "KoopConfig": ("koop.config", "KoopConfig"),
    "init": ("koop.console", "init"),                  # Taichi with [solver]; init(k, "cpu"): torch too
    "simulate": ("taichi_cfd.episode", "run_episode"),  # one episode (unforced, forced, or a policy's)
    "steady": ("taichi_cfd.episode", "run_steady"),     # a steady state or, sfd=True, the base flow
    "train": ("learn.pipeline", "train_files"),        # a model folder from episode files
    "evaluate": ("learn.pipeline", "evaluate_files"),  # the paper's prediction protocol on held-out files
    "run_mpc": ("mpc.run", "run_mpc"),                 # MPC over a learned (A, B) in closed loop
    "run_pcontrol": ("mpc.pcontrol", "run_pcontrol"),  # u = K v(probe) / U in closed loop
    "run_demo": ("koop.demo", "run_demo"),             # the whole loop, cached and resumable
    "run_study": ("koop.study", "run_study"),          # the demo at several Reynolds numbers
}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'koop' has no attribute {name!r}")
    module, attr = _API[name]
    return getattr(import_module(module), attr)


def __dir__() -> list[str]:
    return sorted(__all__)
