"""``koop bench env``: Gymnasium environment steps per second and the share of time in the solver."""

from __future__ import annotations

import time

import numpy as np

from taichi_cfd.config import ConfigError
from taichi_cfd.env import CylinderEnv


def bench_env(config: str, steps: int = 100, obs: str = "probes", seed: int = 0) -> dict:
    if steps < 1:
        raise ConfigError(f"steps = {steps} must be >= 1")
    env = CylinderEnv(config=config, obs=obs)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    env.solver_s = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-env.u_max, env.u_max, 1).astype(np.float32))
    wall = time.perf_counter() - t0
    return {"config": config, "obs": obs, "steps": steps, "steps_per_s": steps / wall,
            "solver_fraction": env.solver_s / wall, "ms_per_step": 1e3 * wall / steps,
            "solver_steps_per_env_step": env.steps_per_action}


def table(r: dict) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """(columns, rows) of a ``bench_env`` result."""
    return (("steps", "env steps/s", "ms per step", "solver share"),
            [(str(r["steps"]), f"{r['steps_per_s']:.2f}", f"{r['ms_per_step']:.1f}", f"{100 * r['solver_fraction']:.1f} %")])
