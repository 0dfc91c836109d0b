"""The MPC's exact feedback map, and the derived P-law checked in closed loop.

For a fixed A (a model with one global A, or A as refitted at one interval) the condensed QP
(``mpc.qp``) without its bound has the minimiser U* = -H^-1 g, with g = L c_0 + l affine in the
latent (``mpc.qp.qp_matrices``; with Q = I and no rate term H = 2 (G'G + R I), L = 2 G'F and
l = -2 G'(1 (x) c_goal)), so its first input is affine in the latent:

    u_0 = k' c_0 + k_0,     k' = -e_0' H^-1 L  (k,),     k_0 = -e_0' H^-1 l

- the MPC's input whenever no bound is active over the horizon. Through the encoder c = g(x),

    du_0 / dx = J_g(x)' k      (C, H, W)

is the sensitivity map: where, and on which channel, the MPC looks. It is averaged over the
controlled intervals (a nonlinear encoder's Jacobian moves with x; a refitted A moves k), and
weighed by each pixel's fluctuation over the run, sigma_c(x, y) du_0 / dx_c: the response of
u_0 to a typical fluctuation there (in physical units a channel that hardly moves, rho, would
otherwise dominate by its tiny scale).

``validate_law`` runs the P-law ``koop mpc analyze`` derived (point, gain, lag) from the MPC's
own start for as many intervals, against the same uncontrolled reference.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from learn.registry import load_model
from mpc.analyze import TIE, analyze_run, law_scores, load_analysis, v_field
from mpc.config import D_STAR, REAR, STEADY, MPCConfig, PControlConfig, suppresses
from mpc.controller import MPCPolicy, disturbance_estimate
from mpc.loop import load_run_json
from mpc.pcontrol import run_pcontrol
from mpc.qp import qp_matrices
from taichi_cfd.datafile import DataFileError, atomic_path, open_episode, write_json_atomic
from taichi_cfd.errors import ControlError

# mpc.figures (matplotlib) is imported in draw_law: the law's numbers need no figure


def affine_law(a: np.ndarray, b: np.ndarray, c_goal: np.ndarray, horizon: int, r: float,
               q: np.ndarray | None = None, rate: float = 0.0, track: float = 1.0,
               d: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(k (k,), k_0) of the unconstrained first input u_0 = -e_0' H^-1 (L c_0 + l) = k' c_0 + k_0
    (``mpc.qp.qp_matrices``, the disturbance d in l); a (k, k), b (k,), R = r, q the state weight (None: I)."""
    h, lin, off = qp_matrices(a, b, c_goal, horizon, r, q, rate, track, d)
    row = np.linalg.solve(h, np.eye(horizon)[0])  # e_0' H^-1 (H symmetric)
    return -row @ lin, float(-row @ off)


def sensitivity(model, snapshots: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """mean over n of d(k_n' g(x_n)) / dx_n: snapshots (n, C, H, W), ks (n, k) -> (C, H, W)."""
    x = torch.from_numpy(np.asarray(snapshots, np.float32)).requires_grad_(True)
    with torch.enable_grad():
        c = model.encode(x, grad=True)  # (n, k)
        (c * torch.from_numpy(ks).to(c.dtype)).sum().backward()
    return x.grad.double().mean(0).numpy()


def _mpc_config(policy: dict) -> MPCConfig:
    names = {f.name for f in dataclasses.fields(MPCConfig)}
    return MPCConfig(**{k: v for k, v in policy.items() if k in names})


def velocity_channel(channels: list[str]) -> int:
    """The index of the channel ``taichi_cfd.observation.velocity`` reads v / U from (uy, else my, its
    numerator): the channel whose sensitivity the map shows. Channels with neither are refused, as
    ``mpc.analyze.v_field`` refuses them."""
    for name in ("uy", "my"):
        if name in channels:
            return channels.index(name)
    raise DataFileError(f"the run's channels {channels} hold no y-velocity (need uy or my)")


@dataclass(frozen=True, eq=False)
class RecordedMPCRun:
    """A koop mpc run folder as the exact law re-reads it: the MPC's config, model and goal (as
    its summary names them) and what the episode recorded."""

    mc: MPCConfig
    model: object  # learn.registry.load_model's
    goal: np.ndarray  # (C, H, W), the goal file's last snapshot
    snapshots: np.ndarray  # (N, C, H, W) float32
    u: np.ndarray  # (N,) float64
    channels: list[str]
    extent: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max of the observation grid [D]

    @property
    def v_channel(self) -> int:
        """The velocity channel's index (``velocity_channel``)."""
        return velocity_channel(self.channels)

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(xs (W,), ys (H,)) in D of the observation grid."""
        x0, x1, y0, y1 = self.extent
        h, w = self.snapshots.shape[2:]
        return np.linspace(x0, x1, w), np.linspace(y0, y1, h)


def load_mpc_run(run: Path) -> RecordedMPCRun:
    """The run folder's summary, model, goal and episode, refused clearly when any is missing, the
    channels hold no y-velocity, or the MPC ran fewer than mpc.history + 2 intervals."""
    summary = load_run_json(run)
    if summary.get("policy", {}).get("kind") != "mpc" or "model" not in summary or "goal" not in summary:
        raise DataFileError(f"{run}: the exact law needs a koop mpc run folder (its summary names the model and goal)")
    for key in ("model", "goal"):
        if not Path(summary[key]).exists():
            raise DataFileError(f"{run}: its {key} {summary[key]} is gone; the exact law re-encodes the run with it")
    mc = _mpc_config(summary["policy"])
    model = load_model(Path(summary["model"]))
    with open_episode(summary["goal"]) as goal_ep:
        goal = goal_ep.snapshots[-1]
    with open_episode(run / "episode.h5") as ep:
        snapshots = np.asarray(ep.snapshots[...], np.float32)  # (N, C, H, W)
        u = np.asarray(ep.u[...], np.float64)
        channels = list(ep.channels)
        extent = tuple(float(v) for v in ep.attrs["grid_extent"])
    velocity_channel(channels)
    if len(u) <= mc.history + 1:
        raise DataFileError(f"{run}: {len(u)} intervals, fewer than mpc.history + 2 = {mc.history + 2}; run MPC longer")
    return RecordedMPCRun(mc, model, goal, snapshots, u, channels, extent)


def feedback_gains(rec: RecordedMPCRun, latents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps (n,), k (n, k), k_0 (n,)): the affine law at each interval the MPC planned, with A as
    the MPC refitted it there (a global A: the same each time) from latents (N, k)."""
    mc, u = rec.mc, rec.u
    policy = MPCPolicy(rec.model, rec.goal, mc, extent=rec.extent[:2])
    if policy.nonlinear:
        raise ControlError(f"the {rec.model.name} model's map is not linear (model.landau): the exact law is read off "
                           "an MPC run with a linear model (koopman, dmd or hdmd without mean-field terms)")
    hist = mc.history
    steps = np.arange(hist, len(u))  # intervals where the MPC planned
    ks, k0s = np.zeros((len(steps), latents.shape[1])), np.zeros(len(steps))
    for row, interval in enumerate(steps):
        past, inputs = latents[interval - hist: interval + 1], u[interval - hist: interval]
        a = policy.refit(past, inputs)
        d = disturbance_estimate(past, inputs, a, policy.b) if mc.disturbance else None
        ks[row], k0s[row] = affine_law(a, policy.b, policy.c_goal, mc.horizon, policy.weight, policy.q, mc.rate,
                                   mc.track, d)
    return steps, ks, k0s


def off_bound(u: np.ndarray, u_max: float) -> np.ndarray:
    """(n,) bool: the intervals whose input is off the bound |u| = u_max (the affine law holds there)."""
    return np.abs(u) < u_max * (1 - 1e-6)


def weighted_sensitivity(rec: RecordedMPCRun, steps: np.ndarray, ks: np.ndarray,
                         sample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pick (m,), grad (C, H, W), contribution (C, H, W)): the sensitivity du_0 / dx averaged over
    m <= ``sample`` evenly spread planned intervals (indices into ``steps``), and weighed by each
    pixel's fluctuation over the run."""
    pick = np.linspace(0, len(steps) - 1, min(sample, len(steps))).round().astype(int)
    grad = sensitivity(rec.model, rec.snapshots[steps[pick]], ks[pick])  # (C, H, W)
    # in physical units a channel with small fluctuations (rho) gets a large gradient: weigh each
    # pixel by its fluctuation over the run, sigma_c(x, y), so the map is the input's response to a
    # typical fluctuation there (and its square, summed, each channel's share of that response)
    contrib = grad * rec.snapshots[steps].astype(np.float64).std(0)  # (C, H, W)
    return pick, grad, contrib


def map_peak(field: np.ndarray, xs: np.ndarray) -> tuple[int, int]:
    """(i, j): the row and column of the largest |field| (H, W) behind the rear surface (x > REAR)."""
    behind = xs[None, :] > REAR
    vmap = np.where(behind, np.abs(field), -1.0)
    i, j = np.unravel_index(int(np.argmax(vmap)), vmap.shape)
    return i, j


def value_at(field: np.ndarray, xs: np.ndarray, ys: np.ndarray, x: float, y: float) -> float:
    """field (H, W) at the grid point nearest (x, y) [D]."""
    return float(field[int(np.argmin(np.abs(ys - y))), int(np.argmin(np.abs(xs - x)))])


def law_record(rec: RecordedMPCRun, steps: np.ndarray, ks: np.ndarray, k0s: np.ndarray, latents: np.ndarray,
               contrib: np.ndarray, sampled: int, analysis: dict) -> dict:
    """exact_law's result: where the map of the velocity channel peaks, its value at d* (and at the
    analysis' point), each channel's share, the gains' spread, and how exactly u_k = k'c_k + k_0
    reproduces the recorded inputs off the bound."""
    u, channels = rec.u[steps], rec.channels
    law_u = np.einsum("nk,nk->n", ks, latents[steps]) + k0s
    free = off_bound(u, rec.mc.u_max)
    dev = np.abs(law_u - u)[free]
    vch, (xs, ys) = rec.v_channel, rec.axes
    i, j = map_peak(contrib[vch], xs)
    energy = (contrib**2).sum(axis=(1, 2))
    out = {"channel": channels[vch], "peak_x_over_d": float(xs[j]), "peak_y_over_d": float(ys[i]),
           "peak": float(contrib[vch, i, j]), "at_d_star": value_at(contrib[vch], xs, ys, *D_STAR),
           "channel_share": {name: float(e / energy.sum()) for name, e in zip(channels, energy)},
           "k0_mean": float(k0s.mean()), "k_spread": float(np.std(ks, 0).sum() / max(np.abs(ks).mean(0).sum(), 1e-30)),
           "free_intervals": int(free.sum()), "max_abs_deviation": float(dev.max()) if len(dev) else float("nan"),
           "rms_u": float(np.sqrt(np.mean(u ** 2))), "sampled": int(sampled)}
    if analysis:
        out["at_pick"] = value_at(contrib[vch], xs, ys, analysis["x_over_d"], analysis["y_over_d"])
    return out


def draw_law(run: Path, rec: RecordedMPCRun, contrib: np.ndarray, analysis: dict) -> str:
    """mpc_law.png: the P-law's score at the analysis' lag (0 without an analysis) over the
    controlled intervals beside the velocity channel's weighted sensitivity."""
    from mpc.figures import law_figure

    hist, channels = rec.mc.history, rec.channels
    u = rec.u[hist:]
    scores = law_scores(u, v_field(rec.snapshots[hist:].astype(np.float64), channels),
                        int(analysis.get("lag", 0)), off_bound(u, rec.mc.u_max))["score"][-1]
    vch, (xs, ys) = rec.v_channel, rec.axes
    return law_figure(run / "mpc_law.png", xs, ys, scores, contrib[vch], channels[vch], analysis)


def exact_law(run: Path, sample: int = 64) -> dict:
    """The sensitivity map of a koop mpc run folder (its model and goal as the summary names them):
    law.npz (map, k per sampled interval) and mpc_law.png; returns where the map peaks, its
    value at d* and at the analysis' point, and how exactly u_k = k'c_k + k_0 reproduces the
    recorded inputs where the bound is inactive (``law_record``)."""
    run = Path(run)
    rec = load_mpc_run(run)
    with torch.inference_mode():
        latents = rec.model.encode(torch.from_numpy(rec.snapshots)).double().numpy()  # (N, k)
    steps, ks, k0s = feedback_gains(rec, latents)
    pick, grad, contrib = weighted_sensitivity(rec, steps, ks, sample)
    analysis = {}
    if (run / "analysis.json").is_file():
        analysis = load_analysis(run)
    record = law_record(rec, steps, ks, k0s, latents, contrib, len(pick), analysis)
    xs, ys = rec.axes
    with atomic_path(run / "law.npz") as tmp:
        np.savez(tmp, sensitivity=grad, contribution=contrib, k=ks, k0=k0s, steps=steps, x=xs, y=ys,
                 channels=np.array(rec.channels))
    record["figure"] = draw_law(run, rec, contrib, analysis)
    return record


def validate_law(cfg, pc: PControlConfig, run: Path, analysis: dict, progress: bool = True) -> dict:
    """The derived P-law run in closed loop from the MPC run's start for as many intervals (folder
    RUN/validation, the MPC's reference cache): its ratios and steady cost beside the MPC's."""
    run = Path(run)
    summary = load_run_json(run)
    if "start" not in summary or not Path(summary["start"]).is_file():
        raise DataFileError(f"{run}: its start file {summary.get('start')!r} is gone; the validation starts where "
                            "the MPC did")
    pc = replace(pc, steps=int(summary["steps"]), lag=int(analysis["lag"]), every_step=False)
    law = run_pcontrol(cfg, pc, Path(summary["start"]), run / "validation", gain=float(analysis["gain"]),
                       probe=(float(analysis["x_over_d"]), float(analysis["y_over_d"])), progress=progress,
                       cache=Path(summary["reference"]).parent).to_dict()
    keys = ("lift_ratio", "residual_ratio", "u_mean", "abs_u_mean", "cl_mean", "max_abs_u")
    out = {"probe_xy": law["probe_xy"], "gain": law["gain"], "lag": law["lag"], "steps": law["steps"],
           **{k: law[k] for k in keys}, "mpc": {k: summary[k] for k in keys if k in summary}, "out": law["out"],
           "verdict": law["verdict"], "suppresses": suppresses(law["lift_ratio"], law["residual_ratio"]),
           "steady": bool(abs(law["u_mean"]) <= STEADY)}
    analysis = {**analysis, "validation": out}
    write_json_atomic(run / "analysis.json", analysis)
    return out


def analyze(run: Path, max_lag: int = 8, region: str = "centreline", tie: float | None = None, law: bool = False,
            validate: bool = False, cfg=None, pc: PControlConfig | None = None, progress: bool = True) -> dict:
    """``koop mpc analyze``: the law (``mpc.analyze``), with ``law`` its exact feedback map, with
    ``validate`` the law in closed loop (needs the flow config ``cfg``); analysis.json holds all."""
    if validate and cfg is None:
        raise DataFileError("validating the law runs the solver: give the flow config (cfg)")
    r = analyze_run(run, max_lag=max_lag, region=region, tie=TIE if tie is None else tie)
    if law:
        r["law"] = exact_law(run)
        write_json_atomic(Path(run) / "analysis.json", r)
    if validate:
        r["validation"] = validate_law(cfg, pc or PControlConfig(), run, r, progress)
    return r
