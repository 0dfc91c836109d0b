"""Policies: what chooses the input u = Omega D / U after each snapshot interval.

An episode hands its policy an ``Observation`` after every snapshot and holds the u it returns
over the next interval. Open-loop forcing signals are policies (``SignalPolicy``); so are the
closed-loop laws that need no model: the proportional law u = clip(K v(probe) / U, +-u_max)
(optionally from a delayed sensor)
(``PPolicy``, the paper's section 5.2) and its switched, randomised form for data campaigns
(``FeedbackPolicy``). Model-based controllers (MPC) live in ``mpc`` and build on ``Policy``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taichi_cfd.config import ForcingConfig
from taichi_cfd.forcing import inputs


@dataclass(frozen=True)
class Observation:
    """What a policy sees after each snapshot interval (physical units, see ``observation``).

    ``snapshot`` (C, H, W) on the observation grid, or None at the substeps of a policy
    that acts more often than once per interval; ``probes`` (P, 2) velocities (u, v) / U;
    ``pressure`` (M,) surface C_p at the ``[observation] pressure`` angles, None when none are set.
    With ``[observation] noise_snr`` > 0 ``probes`` and ``pressure`` are what the sensors report,
    clean + noise (``observation.MeasurementNoise``), and ``probes_clean`` / ``pressure_clean`` the
    noiseless values; without noise those two are None (``probes`` / ``pressure`` are clean).
    """

    k: int
    t: float
    snapshot: np.ndarray | None
    probes: np.ndarray
    cd: float
    cl: float
    residual: np.ndarray | None
    pressure: np.ndarray | None = None
    probes_clean: np.ndarray | None = None
    pressure_clean: np.ndarray | None = None

    @property
    def true_probes(self) -> np.ndarray:
        """(P, 2) the noiseless probe velocities."""
        return self.probes if self.probes_clean is None else self.probes_clean

    @property
    def true_pressure(self) -> np.ndarray | None:
        """(M,) the noiseless C_p, or None."""
        return self.pressure if self.pressure_clean is None else self.pressure_clean


class Policy:
    """u_k = act(observation k), held over the next interval (or ``substeps`` shorter ones).

    ``columns`` names the per-interval values ``act`` reports beside u (controller columns
    of the episode file); ``state`` / ``set_state`` carry what the policy remembers across a
    checkpoint, as arrays, so a resumed closed loop continues bit for bit.
    """

    columns: tuple[str, ...] = ()
    substeps: int = 1
    """Actions per snapshot interval: 1 = once per interval; n > 1 = also at n - 1 equally
    spaced solver steps inside it, from the probes alone (``Observation.snapshot`` None)."""

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        raise NotImplementedError

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        pass

    def describe(self) -> dict:
        """The policy's settings, stored in the episode file."""
        return {"kind": type(self).__name__}


class SignalPolicy(Policy):
    """An open-loop forcing signal as a policy: u_k = inputs(forcing, t_k)."""

    def __init__(self, forcing, times: np.ndarray):
        self.forcing = forcing
        self.us = inputs(forcing, times)

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        return float(self.us[obs.k]), {}

    def describe(self) -> dict:
        return {"kind": "signal", "signal": self.forcing.kind}


class PPolicy(Policy):
    """u_k = clip(K v_{k-l}(probe) / U, +-u_max) from probe ``index`` of the observation.

    ``lag`` l > 0 is a delayed sensor: the law acts on the v seen l intervals earlier (u = 0
    until l intervals have passed). ``substeps`` > 1 updates u that many times per snapshot
    interval (``every_step``: at every solver step) instead of once; it takes no lag.
    """

    def __init__(self, index: int, probe_xy: tuple[float, float], gain: float, u_max: float, substeps: int = 1,
                 lag: int = 0):
        if lag < 0 or (lag and substeps > 1):
            raise ValueError(f"lag {lag}: must be >= 0, and 0 when u is updated within the interval (substeps {substeps})")
        self.index, self.probe_xy, self.gain, self.u_max = index, tuple(probe_xy), gain, u_max
        self.substeps, self.lag = substeps, lag
        self.columns = ("v_probe",) if lag == 0 else ("v_probe", "v_delayed")
        self.seen = np.zeros(0)  # the last lag + 1 probe values, oldest first

    def law(self, v: float) -> float:
        return float(np.clip(self.gain * v, -self.u_max, self.u_max))

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        v = float(obs.probes[self.index, 1])  # v / U at the probe
        if self.lag == 0:
            return self.law(v), {"v_probe": v}
        self.seen = np.append(self.seen, v)[-(self.lag + 1):]
        if len(self.seen) <= self.lag:
            return 0.0, {"v_probe": v, "v_delayed": float("nan")}
        return self.law(float(self.seen[0])), {"v_probe": v, "v_delayed": float(self.seen[0])}

    def state(self) -> dict[str, np.ndarray]:
        return {"seen": self.seen} if self.lag else {}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        if state and "seen" in state:
            self.seen = np.asarray(state["seen"], float)

    def describe(self) -> dict:
        return {"kind": "pcontrol", "probe": list(self.probe_xy), "gain": self.gain, "u_max": self.u_max,
                "substeps": self.substeps, "lag": self.lag}


class FeedbackPolicy(Policy):
    """Switched proportional feedback for data campaigns: segments held for a random time in
    [hold_min, hold_max] D/U, each either off (u = 0) or the P-law with K uniform in
    [gain_lo, gain_hi] at a random one of the observed probes; plus a uniform dither in
    [-dither, dither] per interval. Every draw is made up front from ``seed``, so that a
    resumed episode sees the same law (the policy keeps no other state)."""

    columns = ("gain", "probe_index")

    def __init__(self, c: ForcingConfig, times: np.ndarray, probes: int):
        rng = np.random.default_rng(c.seed)
        t_end = float(times[-1]) if len(times) else 0.0
        edges, gains, index = [0.0], [], []
        while edges[-1] <= t_end:
            edges.append(edges[-1] + rng.uniform(c.hold_min, c.hold_max))
            on = rng.uniform() < 0.7
            gains.append(rng.uniform(c.gain_lo, c.gain_hi) if on else 0.0)
            index.append(int(rng.integers(probes)))
        seg = np.searchsorted(edges, times, side="right") - 1
        self.gain, self.index = np.asarray(gains)[seg], np.asarray(index)[seg]  # (N,) each
        self.dither = rng.uniform(-c.dither, c.dither, len(times))
        self.u_max, self.c = c.u_max, c

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        k = obs.k
        v = float(obs.probes[self.index[k], 1])
        u = float(np.clip(self.gain[k] * v + self.dither[k], -self.u_max, self.u_max))
        return u, {"gain": float(self.gain[k]), "probe_index": float(self.index[k])}

    def describe(self) -> dict:
        return {"kind": "feedback", "seed": self.c.seed, "gain": [self.c.gain_lo, self.c.gain_hi],
                "dither": self.c.dither, "hold": [self.c.hold_min, self.c.hold_max]}


def policy_for(c: ForcingConfig, times: np.ndarray, probes: int = 3) -> Policy:
    """The config's ``[forcing]`` as a policy: a signal, or (kind 'feedback') switched P-feedback."""
    if c.kind == "feedback":
        return FeedbackPolicy(c, times, probes)
    return SignalPolicy(c, times)
