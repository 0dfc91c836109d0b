"""``koop bench env``: Gymnasium environment steps per second and the share of time in the solver."""

from __future__ import annotations

import time

import numpy as np


def bench_env(config: str, steps: int = 100, obs: str = "probes", seed: int = 0) -> dict:
    from taichi_cfd.env import CylinderEnv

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
