"""A Gymnasium environment of the rotary cylinder (HydroGym's ``FlowEnv`` conventions).

    env = gymnasium.make("taichi_cfd.env:koop/Cylinder-v0", config="configs/quick.toml")

- action: Box(-u_max, u_max, (1,), float32), u = Omega D / U (counter-clockwise positive),
  held over one snapshot interval / ``substeps``; ``action_scale="unit"``: Box(-1, 1) and
  u = a u_max (the normalised, symmetric box RL libraries expect). An action outside the box is
  clipped (gymnasium's convention), with one warning per environment; a non-finite one is refused;
- observation (``obs``): "probes" - (u, v) / U at the probe points, (2 P,); "forces" -
  (C_D, C_L); "snapshot" - the observation grid's channels (C, H, W); "sensors" - the probes then
  the surface C_p of ``[observation] pressure``, (2 P + M,); all float32. ``probes``: the points
  (default DEFAULT_PROBES), or "config" for the config's ``[observation] probes``. With
  ``[observation] noise_snr`` > 0 (e.g. ``sets=("observation.noise_snr=10",)``) "probes" and
  "sensors" carry the same seeded measurement noise as an episode's controller sees
  (``observation.MeasurementNoise``; its key drawn from ``reset(seed)``), and ``info`` the clean
  values ("probes", "pressure") beside the noisy ones ("probes_noisy", "pressure_noisy");
- reward (``reward``), averaged over the step: "lift" -C_L^2, "drag" -C_D (HydroGym's), or
  "residual" -|momentum residual| (PyFR's definition, at the end of the step);
- ``reset(seed)`` starts from a developed Re shedding state (simulated once per flow config and
  cached by content hash under ``cache``), advanced by a seeded random phase of 0..15 intervals
  (one shedding period); ``options={"phase": 0}`` for none, ``start=FILE`` for another state;
- truncation after ``max_episode_steps``; a diverging flow ends the episode with
  ``terminated`` and ``info["diverged"]`` (the cause), and the last finite observation.

It steps the flow through the same ``FlowRunner`` as ``koop sim`` / ``koop pcontrol``, so the
P-law run through it gives the same lift history as ``koop pcontrol`` (a test checks that).
"""

from __future__ import annotations

import hashlib
import time
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np

from taichi_cfd.config import ObservationConfig, load_config
from taichi_cfd.datafile import open_episode
from taichi_cfd.episode import FlowRunner, simulate_once
from taichi_cfd.runtime import ensure_taichi
from taichi_cfd.solver import SimulationDiverged

OBSERVATIONS = ("probes", "forces", "snapshot", "sensors")
ACTION_SCALES = ("physical", "unit")
REWARDS = ("lift", "drag", "residual")
# the three paper probes (d*/2, d*, 2 d*) plus a small wake grid, x in {1, 2, 3, 4}, y in {-1, 1}
DEFAULT_PROBES = ObservationConfig().probes + tuple(
    (float(x), float(y)) for x in (1, 2, 3, 4) for y in (-1, 1))


def developed_state(cfg, cache: Path) -> Path:
    """A developed shedding state for ``cfg``'s flow, simulated once and cached by a hash of the flow config."""
    key = hashlib.sha256(str((cfg.flow, cfg.solver.precision, cfg.solver.collision, cfg.solver.equilibrium,
                              cfg.sim.warmup_min, cfg.sim.warmup_max, cfg.sim.kick)).encode()).hexdigest()[:16]
    c = replace(cfg, sim=replace(cfg.sim, snapshots=2, initial=""), forcing=replace(cfg.forcing, kind="none"))
    return simulate_once(c, Path(cache) / f"developed_{key}.h5", "developed state", progress=False)


class CylinderEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: str = "configs/quick.toml", obs: str = "probes", reward: str = "lift",
                 substeps: int = 1, probes=DEFAULT_PROBES, start: str | None = None, u_max: float = 0.42,
                 cache: str = "runs/env", sets: tuple[str, ...] = (), action_scale: str = "physical"):
        if obs not in OBSERVATIONS or reward not in REWARDS:
            raise ValueError(f"obs must be one of {OBSERVATIONS} and reward one of {REWARDS}, got {obs!r}, {reward!r}")
        if action_scale not in ACTION_SCALES:
            raise ValueError(f"action_scale must be one of {ACTION_SCALES}, got {action_scale!r}")
        if not (np.isfinite(u_max) and 0 < u_max <= 3):
            raise ValueError(f"u_max = {u_max} must lie in (0, 3] (the paper: ~0.42)")
        cfg = load_config(config, list(sets))
        if isinstance(probes, str):
            if probes != "config":
                raise ValueError(f"probes = {probes!r}: give a list of (x, y) points in D, or 'config'")
        else:
            cfg = replace(cfg, observation=replace(cfg.observation, probes=tuple(tuple(p) for p in probes)))
        n = cfg.flow.units.steps(cfg.sim.snapshot_interval)
        if not isinstance(substeps, int) or substeps < 1 or n % substeps:
            raise ValueError(f"substeps = {substeps!r} must divide the {n} solver steps of a snapshot interval")
        ensure_taichi(cfg.solver.arch, cfg.solver.threads, cfg.solver.precision)
        self.cfg, self.obs_kind, self.reward_kind, self.u_max = cfg, obs, reward, float(u_max)
        self.steps_per_action = n // substeps
        self.start = Path(start) if start else developed_state(cfg, Path(cache))
        with open_episode(self.start) as ep:
            self._state = ep.final_state()
        self.runner = FlowRunner(cfg)
        self.scale = self.u_max if action_scale == "unit" else 1.0  # u = scale * action
        bound = 1.0 if action_scale == "unit" else self.u_max
        self.action_space = gym.spaces.Box(-bound, bound, (1,), np.float32)
        self._warned = False
        o = cfg.observation
        shape = {"probes": (2 * len(o.probes),), "forces": (2,), "snapshot": (len(o.channels), o.ny, o.nx),
                 "sensors": (2 * len(o.probes) + len(o.pressure),)}[obs]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape, np.float32)
        self.k, self._last = 0, None
        self.solver_s = 0.0  # wall time inside the solver's steps (koop bench env)

    def _observe(self):
        ob = self.runner.observe(self.k)  # the residual too, for info
        x = {"probes": lambda: ob.probes.reshape(-1), "forces": lambda: np.array([ob.cd, ob.cl]),
             "snapshot": lambda: ob.snapshot,
             "sensors": lambda: np.concatenate([ob.probes.reshape(-1), np.zeros(0) if ob.pressure is None
                                                else ob.pressure])}[self.obs_kind]()
        return np.asarray(x, np.float32), ob

    def _info(self, ob) -> dict:
        info = {"t": ob.t, "cd": ob.cd, "cl": ob.cl, "residual": ob.residual, "probes": ob.true_probes}
        if ob.pressure is not None:
            info["pressure"] = ob.true_pressure
        if ob.probes_clean is not None:  # measurement noise: what the observation carried
            info["probes_noisy"] = ob.probes
            if ob.pressure is not None:
                info["pressure_noisy"] = ob.pressure
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.runner.start(self._state)
        phase = (options or {}).get("phase")
        phase = int(self.np_random.integers(16)) if phase is None else int(phase)
        for _ in range(phase):  # a random point of the shedding cycle
            self.runner.step(0.0)
        if self.runner.observer.noise.active:  # drawn after the phase, so that the phase of a seed is unchanged
            self.runner.noise_key = int(self.np_random.integers(2**31))
        self.runner.t0 = self.runner.solver.t
        self.k = 0
        x, ob = self._observe()
        self._last = x
        return x, self._info(ob)

    def step(self, action):
        a = np.asarray(action, float).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise ValueError(f"action {action!r}: give one finite number in [{self.action_space.low[0]:g}, "
                             f"{self.action_space.high[0]:g}]")
        u = float(np.clip(self.scale * a[0], -self.u_max, self.u_max))
        if u != self.scale * a[0] and not self._warned:
            warnings.warn(f"action {a[0]:g} lies outside the action space [{self.action_space.low[0]:g}, "
                          f"{self.action_space.high[0]:g}]: clipped (warned once per environment)", stacklevel=2)
            self._warned = True
        s = self.runner.solver
        s.set_input(u)
        cd, cl = [], []
        try:
            left = self.steps_per_action
            while left > 0:  # the forces are averaged over the step, sampled every 10 solver steps
                n = min(10, left)
                t0 = time.perf_counter()
                s.step(n)
                self.solver_s += time.perf_counter() - t0
                left -= n
                f = s.forces()
                cd.append(f[0])
                cl.append(f[1])
            self.k += 1
            x, ob = self._observe()
            if not np.isfinite(x).all():
                raise SimulationDiverged(f"non-finite observation at t = {ob.t:.2f} D/U")
        except SimulationDiverged as e:
            return self._last, -1e3, True, False, {"diverged": str(e)}
        self._last = x
        if self.reward_kind == "lift":
            r = -float(np.mean(np.square(cl)))
        elif self.reward_kind == "drag":
            r = -float(np.mean(cd))
        else:
            r = -float(np.hypot(*ob.residual))
        return x, r, False, False, self._info(ob)


def register() -> None:
    """Register koop/Cylinder-v0 (importing this module does it; also the gymnasium.envs entry point)."""
    if "koop/Cylinder-v0" not in gym.registry:
        gym.register(id="koop/Cylinder-v0", entry_point="taichi_cfd.env:CylinderEnv", max_episode_steps=400)


register()
