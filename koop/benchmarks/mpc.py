"""``koop bench mpc``: every QP plugin on the same recorded sequence of condensed MPC QPs.

The sequence comes from a koop mpc run (its episode's snapshots encoded, A refitted as the
controller did, interval by interval) or, without one, from a random stable 32-state system
driven by its own MPC. The reference solution of each QP is qpOASES's (active set: exact up to
round-off); each plugin is warm-started from its own previous solution shifted by one.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mpc.config import PLUGINS, MPCConfig
from mpc.qp import BoxQP, condense, input_weight
from taichi_cfd.config import ConfigError
from taichi_cfd.datafile import open_episode
from taichi_cfd.policy import Observation

# learn.registry and mpc.controller (torch) are imported in recorded_sequence: the synthetic sequence runs without torch


def synthetic_sequence(cfg: MPCConfig, solves: int, k: int = 32, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(H, g) of ``solves`` QPs: a slowly rotating, lightly unstable system, A perturbed each step."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(k, k)))
    lam = 1.01 * np.exp(1j * rng.uniform(0, np.pi, k // 2))
    blocks = np.zeros((k, k))
    for i, l in enumerate(lam):
        blocks[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[l.real, -l.imag], [l.imag, l.real]]
    a0 = q @ blocks @ q.T
    b = rng.normal(size=k) * 0.1
    c = rng.normal(size=k)
    out, qp = [], BoxQP(cfg.horizon, cfg.u_max, "qpoases", cfg.tol)
    r = input_weight(b, cfg.r, cfg.scale, np.eye(k))  # no decoder here: Q = I
    for _ in range(solves):
        a = a0 + 1e-3 * rng.normal(size=(k, k))
        h, g = condense(a, b, c, np.zeros(k), cfg.horizon, r)
        out.append((h, g))
        c = a @ c + b * qp.solve(h, g).u[0]
    return out


def recorded_sequence(cfg: MPCConfig, model_dir: Path, run: Path, solves: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(H, g) of the QPs a koop mpc run solved, rebuilt from its episode file and the model."""
    from learn.registry import load_model
    from mpc.controller import MPCPolicy

    summary = json.loads((Path(run) / "summary.json").read_text())
    with open_episode(summary["goal"]) as g:
        goal = g.snapshots[-1]
    out = []
    with open_episode(Path(run) / "episode.h5") as ep:
        x0, x1 = (float(v) for v in ep.attrs["grid_extent"][:2])
        pol = MPCPolicy(load_model(model_dir), goal, cfg, extent=(x0, x1))
        n = cfg.history
        for k in range(min(len(ep.u), solves + n)):
            pol.act(Observation(k, float(ep.t[k]), ep.snapshots[k], ep.probes[k], 0.0, 0.0, None))
            pol.inputs[-1] = ep.u[k]  # what was applied in the run
            if len(pol.latents) == n + 1 and k < len(ep.u) - 1:
                if pol.nonlinear:  # a nonlinear model's QP: its linearisation at the newest state
                    out.append(pol.linearised())
                    continue
                a = pol.refit(pol.latents, pol.inputs[-n:])
                out.append(pol.problem(a))  # the QP the policy solves: its state, cost and disturbance
    return out[:solves]


def bench_mpc(cfg: MPCConfig, model: Path | None = None, run: Path | None = None, solves: int = 200) -> dict:
    if (model is None) != (run is None):
        raise ConfigError("give both --model and --run (a koop mpc run with that model), or neither")
    if solves < 1:
        raise ConfigError(f"solves = {solves} must be >= 1")
    seq = recorded_sequence(cfg, model, run, solves) if run else synthetic_sequence(cfg, solves)
    ref_qp = BoxQP(cfg.horizon, cfg.u_max, "qpoases", cfg.tol)
    ref = [ref_qp.solve(h, g).u for h, g in seq]
    plugins = {}
    for name in PLUGINS:
        qp = BoxQP(cfg.horizon, cfg.u_max, name, cfg.tol)
        ms, iters, dev, fails, prev = [], [], 0.0, 0, None
        for (h, g), u_ref in zip(seq, ref):
            s = qp.solve(h, g, None if prev is None else np.append(prev[1:], prev[-1]))
            prev = s.u
            ms.append(s.ms)
            iters.append(s.iterations)
            fails += not s.ok
            if s.ok:
                dev = max(dev, float(np.max(np.abs(s.u - u_ref))))
        plugins[name] = {"ms_median": float(np.median(ms[1:] or ms)), "ms_p95": float(np.percentile(ms[1:] or ms, 95)),
                         "iterations_median": float(np.median(iters)), "max_deviation": dev, "failures": fails}
    active = float(np.mean([np.any(np.abs(u) >= cfg.u_max * (1 - 1e-9)) for u in ref]))
    return {"solves": len(seq), "horizon": cfg.horizon, "u_max": cfg.u_max, "tol": cfg.tol,
            "source": f"run {run}" if run else "synthetic 32-state system", "bound_active_fraction": active,
            "plugins": plugins}


def table(r: dict) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """(columns, rows) of a ``bench_mpc`` result."""
    return (("plugin", "ms median", "ms p95", "iterations (median)", "max |u - u_ref|", "failures"),
            [(name, f"{p['ms_median']:.3f}", f"{p['ms_p95']:.3f}", f"{p['iterations_median']:g}",
              f"{p['max_deviation']:.2e}", str(p["failures"])) for name, p in r["plugins"].items()])
