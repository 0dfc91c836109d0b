"""Frozen, validated configuration of the controllers: ``[mpc]`` and ``[pcontrol]``.

Inputs are u = Omega D / U (Morton et al. 2018; u = Omega D / U); the original code's bound 0.1 in its units is
u_max ~ 0.42 here, and its P-law omega = 0.4 v keeps its gain as u = 0.4 v / U.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from taichi_cfd.config import D_STAR, NAMED_PROBES, REAR, ConfigError, build_section  # noqa: F401 (the probes, re-exported)

# HPIPM is left out: it needs the stage-wise (sparse) form, and CasADi 3.8.2's interface
# crashes (SIGSEGV) when given the condensed dense QP.
PLUGINS = ("qpoases", "osqp", "daqp", "proxqp", "highs")

SCALES = ("step", "field")  # mpc.scale: how the relative input weight r becomes R
REFITS = ("model", "window")  # mpc.refit: the model's A, or the online ridge fit on the latest transitions
SUPPRESSED = 0.2  # lift ratio at or below which the vortex lift is cancelled
CALMED = 0.3  # residual ratio at or below which the wake itself has stopped shedding
STEADY = 0.005  # |mean u| at or below which it does so without holding a steady rotation
STABLE = 0.05  # residual ratio at or below which a suppressing run has reached the base flow ...
DRAG_SHARE = 0.95  # ... when its mean drag has also come down by this share of the attainable reduction
VERDICTS = ("suppresses", "lift cancelled, wake still sheds", "does not suppress")
STABILISED = "stabilised"  # a suppressing run that reached the base flow: residual <= STABLE, drag share >= DRAG_SHARE


def verdict(lift_ratio: float, residual_ratio: float, drag_share: float | None = None) -> str:
    """What a closed loop did to the shedding, from its two ratios against the uncontrolled run:
    "suppresses" only when the lift is cancelled (lift ratio <= SUPPRESSED) and the wake is calm
    (residual ratio <= CALMED); a run that cancels the lift while the field keeps oscillating is
    "lift cancelled, wake still sheds"; anything else "does not suppress". A suppressing run is
    "stabilised" when it has reached the base flow: residual ratio <= STABLE and its drag down by
    at least DRAG_SHARE of the attainable reduction (``drag_share``, see ``drag_share``; None or
    NaN, no base flow known: never "stabilised")."""
    if not lift_ratio <= SUPPRESSED:  # NaN included
        return VERDICTS[2]
    if not residual_ratio <= CALMED:
        return VERDICTS[1]
    stable = drag_share is not None and residual_ratio <= STABLE and drag_share >= DRAG_SHARE  # NaN: False
    return STABILISED if stable else VERDICTS[0]


def drag_share(cd: float, cd_uncontrolled: float, cd_base: float | None) -> float:
    """The share of the attainable drag reduction a controller reached:
    (C_D,unc - C_D) / (C_D,unc - C_D,base), C_D,base the base flow's (the steady, unstable branch at
    the same Re). 1: the base flow's drag; 0: the uncontrolled drag; NaN where no base flow is known
    or the two drags coincide (nothing to attain)."""
    if cd_base is None or not np.isfinite(cd_base):
        return float("nan")
    attainable = cd_uncontrolled - cd_base
    return float((cd_uncontrolled - cd) / attainable) if abs(attainable) > 1e-12 else float("nan")


def margin(lift_ratio, residual_ratio):
    """max(lift / SUPPRESSED, residual / CALMED): <= 1 exactly when a run suppresses (floats or arrays)."""
    return np.maximum(np.asarray(lift_ratio) / SUPPRESSED, np.asarray(residual_ratio) / CALMED)


def suppresses(lift_ratio: float, residual_ratio: float, drag_share: float | None = None) -> bool:
    """True for "suppresses" and for the stronger "stabilised"."""
    return verdict(lift_ratio, residual_ratio, drag_share) in (VERDICTS[0], STABILISED)


CRITERION = (f"suppresses: lift ratio <= {SUPPRESSED:g} and residual ratio <= {CALMED:g}; stabilised: also residual "
             f"ratio <= {STABLE:g} and drag share >= {DRAG_SHARE:.0%}")


def _finite(section: str, obj) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{section}.{f.name} = {v} must be a finite number")


def _check_dither(section: str, c) -> None:
    """The dither's refusals, alike for mpc and probe_mpc: 0 <= dither <= u_max, dither_seed an integer >= 0."""
    if not 0 <= c.dither <= c.u_max:
        raise ConfigError(f"{section}.dither = {c.dither} must lie in [0, {section}.u_max = {c.u_max}]")
    if not isinstance(c.dither_seed, int) or isinstance(c.dither_seed, bool) or c.dither_seed < 0:
        raise ConfigError(f"{section}.dither_seed = {c.dither_seed!r} must be an integer >= 0")


def dithered(u: float, k: int, dither: float, seed: int, u_max: float) -> float:
    """u + e_k clipped to |u| <= u_max, e_k ~ U(-dither, dither) a function of (seed, interval k) alone, so that a
    run repeats and resumes (mpc.dither, probe_mpc.dither); dither 0: u unchanged."""
    if dither <= 0:
        return u
    e = np.random.default_rng([seed, int(k)]).uniform(-dither, dither)
    return float(np.clip(u + e, -u_max, u_max))


@dataclass(frozen=True)
class MPCConfig:
    """Model predictive control over the learned latent dynamics (Morton et al. 2018 and their published code, sisl/deep_flow_control; docs/control.md)."""

    horizon: int = 16
    """T: predicted states c_1..c_T under inputs u_0..u_{T-1} (the paper: 16)."""
    history: int = 16
    """Transitions of the latest snapshots A is refitted on each interval (the code: 17 snapshots, 16 inputs);
    the first ``history`` intervals run with u = 0."""
    r: float = 300.0
    """Input weight, relative (``scale``): R = r ||B||^2, so r = 1 prices one unit of input like the latent
    displacement it causes in one step (the paper's R = 2e5 was in its own latent and input units).
    Measured on the quick config (docs/control.md): r = 1 and 30 saturate the inputs and raise
    the lift; 300 and 3000 suppress the shedding with the 12-min model, only 3000 with the quick
    demo's 6-min one; with the POD path and a learned global A (``model.pod``, ``model.global_a``,
    the quick config's model) 300 does (lift ratio 0.0046) and 3000 is too gentle (0.80):
    configs/quick.toml sets 300."""
    scale: str = "step"
    """How r becomes R (``mpc.qp.input_weight``): "step", Q = I and R = r ||B||^2 (the paper's Q);
    "field", Q = J'J (the decoder's metric at the goal) and R = r B'QB: state and input priced by
    the normalised field they decode to, whatever the latent coordinates (the same as "step" for
    DMD's orthonormal POD coefficients; docs/control.md, "The input weight")."""
    rate: float = 0.0
    """Weight of the wake's unsteadiness in the cost, rate sum_t |c_{t+1} - c_t|_Q^2 over the horizon
    (0: the paper's cost): zero at any fixed point of the flow, so it damps the shedding without a
    goal state; relative to the goal term (``mpc.qp.qp_matrices``)."""
    track: float = 1.0
    """Weight of the goal term sum_t |c_t - c_goal|_Q^2 (1: the paper's; 0 with ``rate`` > 0: no goal,
    the goal file then only sets the point of the field scale's Q)."""
    metric_x_min: float = -1e10
    """With ``scale = "field"``: the decoder's metric counts only the observation columns at x >= this (D),
    e.g. 2 for the wake behind d*, so that the state is priced by the wake it decodes to and not by the
    near field a rotation changes at once (default: the whole window)."""
    symmetric_weight: float = 1.0
    """With ``scale = "field"``: the weight of the field deviation's mirror-symmetric part (about y = 0) in the
    metric, against 1 for its antisymmetric part (``learn.symmetry.parity_metric``; 1: no distinction). A
    rotation moves the symmetric part (the mean-flow deformation) only at second order; w < 1 keeps the MPC
    from spending input on it."""
    u_max: float = 0.42
    """|u_t| <= u_max (the code's 0.1 in its units)."""
    ridge: float = 10.0
    """Ridge lambda of the online refit of A (the code: 10)."""
    max_radius: float = 0.0
    """Eigenvalue clip of the refitted A (0: A as fitted, the paper); set it explicitly."""
    disturbance: bool = False
    """Offset-free MPC: estimate a constant disturbance d in c_{t+1} = A c_t + B u_t + d, the mean one-step
    residual of the model over the last ``history`` transitions, and predict with it, so that a model
    that places the goal slightly off the controlled flow does not buy the difference with a steady
    rotation (False: the paper's prediction)."""
    refit: str = "model"
    """Where A comes from each interval: "model", the model's own fit (its learned global A when it has one,
    else ridge LS on the history); "window", always ridge LS of (c_{t+1} - B u_t) on c_t over the last
    ``history`` transitions with the global B (the paper's online refit, even for a global-A model)."""
    plugin: str = "qpoases"
    """CasADi QP plugin: qpoases, osqp, daqp, proxqp or highs."""
    tol: float = 1e-9
    """Solver tolerance (OSQP eps_abs / eps_rel, ...) - tight enough for the plugins to agree to 1e-6."""
    steps: int = 750
    """Control intervals of ``koop mpc`` (the paper's figure: 754)."""
    terminal: bool = False
    """Close the horizon with the infinite horizon's cost-to-go x_T'Px_T, P the Riccati solution of the model's
    (A, B, track Q, R) (``mpc.qp.riccati_terminal``): unconstrained (and with ``rate`` = 0), the MPC is then the
    model's LQR whatever the horizon, and its plan keeps the closed loop stable on the model past the horizon.
    Needs a model with a global A (DMD, DMD on time delays, Deep Koopman with its learned A) and ``refit =
    "model"`` (False: the paper's finite horizon)."""
    dither: float = 0.0
    """Exploration: a uniform random input in [-dither, dither] added to the QP's at every interval (clipped to
    u_max), a function of (``dither_seed``, interval) alone, so that the run repeats and resumes; for runs that
    gather data for a refit (closed-loop data with no excitation of their own leave the input's gain
    unidentifiable), never for a run that is scored (0: none)."""
    dither_seed: int = 0
    """Seed of the dither's draws."""

    def __post_init__(self) -> None:
        _finite("mpc", self)
        if self.plugin not in PLUGINS:
            hint = " (hpipm needs the stage-wise QP, not the condensed one)" if self.plugin == "hpipm" else ""
            raise ConfigError(f"mpc.plugin = {self.plugin!r} is not one of {', '.join(PLUGINS)}{hint}")
        for name in ("horizon", "history", "steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"mpc.{name} = {getattr(self, name)!r} must be an integer >= 1")
        if self.symmetric_weight != 1.0 and self.scale != "field":
            raise ConfigError(f"mpc.symmetric_weight = {self.symmetric_weight} weighs the decoder's metric: it "
                              "needs mpc.scale = \"field\"")
        if not 0 <= self.symmetric_weight <= 1e6:
            raise ConfigError(f"mpc.symmetric_weight = {self.symmetric_weight} must lie in [0, 1e6]")
        if self.metric_x_min > -1e9 and self.scale != "field":
            raise ConfigError(f"mpc.metric_x_min = {self.metric_x_min} weighs the decoder's metric: it needs "
                              "mpc.scale = \"field\"")
        if self.refit not in REFITS:
            raise ConfigError(f"mpc.refit = {self.refit!r} is not one of {', '.join(REFITS)}")
        if self.scale not in SCALES:
            raise ConfigError(f"mpc.scale = {self.scale!r} is not one of {', '.join(SCALES)}")
        if self.r < 0 or self.ridge < 0 or self.max_radius < 0 or self.rate < 0 or self.track < 0:
            raise ConfigError("mpc.r, mpc.rate, mpc.track, mpc.ridge and mpc.max_radius must be >= 0")
        if self.rate == 0 and self.track == 0:
            raise ConfigError("mpc.track = 0 and mpc.rate = 0 leave the MPC nothing to minimise but the input: "
                              "set mpc.track = 1 (the goal) or mpc.rate > 0 (the wake's unsteadiness)")
        if not 0 < self.u_max <= 3:
            raise ConfigError(f"mpc.u_max = {self.u_max} must lie in (0, 3] (the paper: ~0.42)")
        if not 0 < self.tol < 1e-2:
            raise ConfigError(f"mpc.tol = {self.tol} must lie in (0, 1e-2)")
        _check_dither("mpc", self)


@dataclass(frozen=True)
class PControlConfig:
    """The proportional law u = clip(K v(probe) / U, +-u_max) (the paper's section 5.2)."""

    gain: float = 0.4
    """K (the paper: 0.4)."""
    probe: str = "d*"
    """d*, d*/2, 2d* (Morton et al. 2018) or 'X,Y' in D."""
    u_max: float = 0.42
    """|u| <= u_max, the MPC's bound."""
    steps: int = 600
    """Control intervals (the paper's figure: 601)."""
    every_step: bool = False
    """Update u at every solver step instead of once per snapshot interval (the paper's rate)."""
    lag: int = 0
    """A delayed sensor: u_k = K v_{k-lag} (intervals; ``koop mpc analyze`` reports the MPC's)."""

    def __post_init__(self) -> None:
        _finite("pcontrol", self)
        parse_probe(self.probe)
        if not 0 < self.u_max <= 3:
            raise ConfigError(f"pcontrol.u_max = {self.u_max} must lie in (0, 3]")
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"pcontrol.steps = {self.steps!r} must be an integer >= 1")
        if not isinstance(self.lag, int) or self.lag < 0:
            raise ConfigError(f"pcontrol.lag = {self.lag!r} must be an integer >= 0 (intervals)")
        if self.lag and self.every_step:
            raise ConfigError(f"pcontrol.lag = {self.lag} needs pcontrol.every_step = false: the lag counts "
                              "snapshot intervals, and every_step updates u within them")


def parse_probe(text: str) -> tuple[float, float]:
    """'d*' | 'd*/2' | '2d*' | 'X,Y' -> (x, y) in D."""
    if text in NAMED_PROBES:
        return NAMED_PROBES[text]
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"probe {text!r}: give d*, d*/2, 2d* or X,Y in D (e.g. 2.14,0.02)") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ConfigError(f"probe {text!r}: coordinates must be finite")
    return (x, y)


SENSORS = ("field", "probes")


def _integers(section: str, obj, **least: int) -> None:
    """Each named field an integer (not a bool) at or above its least value, else one line naming it."""
    for name, low in least.items():
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ConfigError(f"{section}.{name} = {v!r} must be an integer >= {low}")


def _positive(section: str, obj, *names: str) -> None:
    """Each named field a finite number > 0 (not a bool), else one line naming it."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{section}.{name} = {v!r} must be a finite number > 0")


@dataclass(frozen=True)
class LQGConfig:
    """The LQG baseline's settings (``[lqg]``); checked on construction."""

    modes: int = 8
    """POD modes n of the identified model (the state dimension)."""
    r: float = 1.0
    """Input weight R of the LQR cost sum a'a + R u^2."""
    sensor: str = "field"
    """What the Kalman filter measures: field (the snapshot's POD coefficients) or probes (the loop's probe velocities)."""
    u_max: float = 0.42
    """Input bound |u| <= u_max (u = Omega D / U; the paper's bound)."""
    noise_floor: float = 1e-6
    """Smallest measurement-noise variance V (relative to the measurement's variance), keeps V invertible."""
    steps: int = 400
    """Control intervals of a closed loop."""

    def __post_init__(self):
        if not (isinstance(self.modes, int) and not isinstance(self.modes, bool) and 1 <= self.modes <= 200):
            raise ConfigError(f"lqg.modes = {self.modes!r} must be an integer in 1..200 (POD modes of the model)")
        _integers("lqg", self, steps=1)
        _positive("lqg", self, "r", "u_max", "noise_floor")
        if self.sensor not in SENSORS:
            raise ConfigError(f"lqg.sensor = {self.sensor!r} is not one of {', '.join(SENSORS)}")


PROBE_CHANNELS = ("v", "uv")


@dataclass(frozen=True)
class ProbeMPCConfig:
    """MPC from probes alone (``[probe_mpc]``, ``mpc.probe_mpc``): a delay model of the probe vector, the box QP."""

    delays: int = 8
    """Delays d of the probe vector (and d - 1 of the input) in the model's state."""
    horizon: int = 20
    """Prediction horizon T, intervals."""
    r: float = 1.0
    """Input weight, relative: R = r trace(G'G) / T, G the inputs' gain on the predicted probes."""
    ridge: float = 1e-6
    """Ridge of the least-squares fit on standardised regressors (times the number of rows)."""
    channel: str = "v"
    """What each probe gives the model: v (the cross-stream velocity) or uv (both components)."""
    centre: bool = False
    """Fit the model about the base flow's probe values (needs --base): deviations from them, no free offset, so
    that the goal is the model's fixed point under u = 0 (false: the affine fit, whose fixed point lies elsewhere)."""
    u_max: float = 0.42
    """Input bound |u| <= u_max (u = Omega D / U; the paper's bound)."""
    plugin: str = "qpoases"
    """CasADi QP solver plug-in (as mpc.plugin)."""
    steps: int = 400
    """Control intervals of a closed loop."""
    dither: float = 0.0
    """Exploration, as mpc.dither: U(-dither, dither) added to the QP's input every interval (clipped to u_max), a
    function of (``dither_seed``, interval) alone; for runs that gather data for a refit, never for a scored run."""
    dither_seed: int = 0
    """Seed of the dither's draws."""
    kalman_sigma: float = 0.0
    """The sensors' noise standard deviation (in U; 1 / observation.noise_snr) a steady Kalman filter on the delay
    model assumes: the MPC acts on the filtered delay vector, not the raw probes (0: no filter)."""

    def __post_init__(self):
        _integers("probe_mpc", self, delays=1, horizon=1, steps=1)
        if not (math.isfinite(self.kalman_sigma) and self.kalman_sigma >= 0):
            raise ConfigError(f"probe_mpc.kalman_sigma = {self.kalman_sigma} must be a finite number >= 0 (0: no "
                              "filter; the sensors' noise, e.g. 0.1 for observation.noise_snr = 10)")
        _positive("probe_mpc", self, "r", "ridge", "u_max")
        _check_dither("probe_mpc", self)
        if self.channel not in PROBE_CHANNELS:
            raise ConfigError(f"probe_mpc.channel = {self.channel!r} is not one of {', '.join(PROBE_CHANNELS)}")
        if self.plugin not in PLUGINS:
            raise ConfigError(f"probe_mpc.plugin = {self.plugin!r} is not one of {', '.join(PLUGINS)}")


SECTIONS = {"mpc": MPCConfig, "pcontrol": PControlConfig, "lqg": LQGConfig, "probe_mpc": ProbeMPCConfig}


@dataclass(frozen=True)
class ControlConfig:
    mpc: MPCConfig = MPCConfig()
    pcontrol: PControlConfig = PControlConfig()
    lqg: LQGConfig = LQGConfig()
    probe_mpc: ProbeMPCConfig = ProbeMPCConfig()

    @classmethod
    def from_dict(cls, data: dict) -> "ControlConfig":
        return cls(**{name: build_section(SECTIONS[name], data.get(name, {}), name) for name in SECTIONS})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
