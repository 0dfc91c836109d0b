"""Closed-loop runs: a policy drives the solver from a developed shedding state, beside the
uncontrolled run from the same start (the reference, cached by content hash).

Files of a run folder: ``episode.h5`` (the episode file, with the controller's columns under
``control/``), ``<name>.csv`` (one row per interval), ``summary.json``, the figures.

Metrics over the last ``window`` intervals (100):

    lift_ratio     = amplitude(C_L) / amplitude(C_L of the reference)      amplitude: half the peak-to-peak
    residual_ratio = mean |r| / mean |r of the reference|                 r: (x, y)-momentum residual
    drag_share     = (mean C_D of the reference - mean C_D) / (mean C_D of the reference - C_D of the base flow)
    u2_mean        = mean u^2 (the control effort); bound_fraction: the share of intervals at |u| = u_max
    verdict        = mpc.config.verdict: "suppresses" only when both ratios are small (lift <= 0.2,
                     residual <= 0.3), "stabilised" when also residual <= 0.05 and drag share >= 95 %;
                     "lift cancelled, wake still sheds" when only the lift ratio is
"""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mpc import DEFAULT_START
from mpc.config import CRITERION, drag_share, verdict
from taichi_cfd.config import Config, ObservationConfig
from taichi_cfd.datafile import DataFileError, atomic_path, open_episode
from taichi_cfd.episode import checkpoint_path, run_episode, simulate_once
from taichi_cfd.policy import Policy
from taichi_cfd.records import set_fields
from taichi_cfd.resources import check_output_folder
from taichi_cfd.signals import amplitude

WINDOW = 100  # intervals the ratios are taken over (the issue: the last 100)


def loop_config(cfg: Config, start: str | Path, steps: int, probes: tuple | None = None) -> Config:
    """The flow config of a closed loop: ``steps`` intervals from ``start``'s final state, no forcing."""
    obs = cfg.observation if probes is None else replace(cfg.observation, probes=tuple(probes))
    return replace(cfg, sim=replace(cfg.sim, snapshots=steps, initial=str(start)),
                   forcing=replace(cfg.forcing, kind="none"), observation=obs)




def ensure_start(cfg: Config, path: Path, progress: bool = True) -> Path:
    """``path``, or - for the default start only (however it is spelt), when it is missing - a developed
    shedding state simulated once with ``cfg`` (warm-up until the lift peaks settle, then 16 snapshots).
    Any other missing path is refused: a mistyped name should not start a simulation."""
    path = Path(path)
    if path.exists():
        return path
    if path.resolve() != DEFAULT_START.resolve():
        raise DataFileError(f"start file {path} not found: give an existing file (koop sim --out {path} writes one), "
                            f"or leave --start out to simulate the default {DEFAULT_START} once")
    start_cfg = replace(cfg, sim=replace(cfg.sim, snapshots=16, initial=""), forcing=replace(cfg.forcing, kind="none"))
    return simulate_once(start_cfg, path, "start state", progress)


def check_start(cfg: Config, path: str | Path, what: str = "start") -> None:
    """Refuse a start or goal file of another grid, extent or channel set, naming the field."""
    with open_episode(path) as ep:
        obs = cfg.observation
        grid = tuple(int(v) for v in ep.attrs["grid_shape"])
        if grid != (obs.ny, obs.nx):
            raise DataFileError(f"{path} ({what}): attribute 'grid_shape' is {grid[0]} x {grid[1]}, the config's "
                                f"observation grid is {obs.ny} x {obs.nx}")
        ext = [float(v) for v in ep.attrs["grid_extent"]]
        if not np.allclose(ext, [obs.x_min, obs.x_max, obs.y_min, obs.y_max]):
            raise DataFileError(f"{path} ({what}): attribute 'grid_extent' is {ext}, the config's is "
                                f"{[obs.x_min, obs.x_max, obs.y_min, obs.y_max]}")
        if list(ep.channels) != list(obs.channels):
            raise DataFileError(f"{path} ({what}): attribute 'channels' is {ep.channels}, the config's is "
                                f"{list(obs.channels)}")
        if what == "start":
            ep.final_state()  # raises if missing
            flow = ep.config.get("flow", {})
            mine = cfg.flow.__dict__
            for k in ("cells_per_d", "x_min", "x_max", "y_half", "case"):
                if k in flow and flow[k] != mine[k]:
                    raise DataFileError(f"{path} ({what}): its flow.{k} = {flow[k]!r} differs from the config's "
                                        f"{mine[k]!r}: simulate the start with this config")


def checked_start(cfg: Config, start: Path, progress: bool = True) -> Path:
    """The start file of closed loops from ``start`` (``--start``): the default one simulated once
    where it is missing (``ensure_start``), then refused unless its grid, extent, channels
    and flow fit ``cfg`` (``check_start``)."""
    start = ensure_start(cfg, start, progress)
    check_start(cfg, start)
    return start


def goal_snapshot(cfg: Config, path: str | Path) -> np.ndarray:
    """The last snapshot (C, H, W) of a goal file (``koop sim --steady`` / ``--base-flow``)."""
    check_start(cfg, path, "goal")
    with open_episode(path) as ep:
        return ep.snapshots[-1]


def reference_run(cfg: Config, cache: Path, progress: bool = True) -> Path:
    """The uncontrolled run of ``cfg`` (a loop config), cached under ``cache`` by a hash of exactly
    what its checkpoint is checked against (the config, with the start file's path) and of the start
    file's content. Its probes are the default ones whatever the loop observes, so that every
    controller from one start shares one reference. A lock on the entry (``filelock``) lets one
    process simulate it while others wait and then reuse the finished file (``simulate_once``)."""
    cfg = replace(cfg, observation=replace(cfg.observation, probes=ObservationConfig().probes))
    with open_episode(cfg.sim.initial) as ep:
        start_hash = str(ep.attrs.get("content_hash", ""))
    key = hashlib.sha256((cfg.to_json() + start_hash).encode()).hexdigest()[:16]
    return simulate_once(cfg, Path(cache) / f"reference_{key}.h5", "uncontrolled reference", progress)


def residual_norm(res: np.ndarray) -> np.ndarray:
    return np.hypot(res[:, 0], res[:, 1])


def base_flow_cd(cfg: Config, path: str | Path | None) -> float | None:
    """C_D of a base-flow file (``koop sim --base-flow``) at ``cfg``'s Reynolds number; None when ``path`` is None
    or holds another state (a steady state, another Re: then it says nothing of this Re's attainable drag)."""
    if path is None:
        return None
    with open_episode(path) as ep:
        kind, re = str(ep.attrs.get("kind", "")), float(ep.attrs.get("re", float("nan")))
        return float(ep.cd[0]) if kind == "base_flow" and abs(re - cfg.flow.re) < 1e-9 else None


def with_base(record: dict, cd_base: float | None) -> dict:
    """A closed loop's summary (``ClosedLoopRun.to_dict``) given the base flow's C_D after it ran (e.g. a P-law run
    beside the SFD that makes the base flow): its ``cd_base``, ``drag_share`` and verdict; unchanged when
    ``cd_base`` is None or the record has one."""
    if cd_base is None or record.get("cd_base") is not None:
        return record
    share = drag_share(record["cd_mean"], record["cd_mean_reference"], cd_base)
    share = float(share) if np.isfinite(share) else None
    return {**record, "cd_base": float(cd_base), "drag_share": share,
            "verdict": verdict(record["lift_ratio"], record["residual_ratio"], share)}


def metrics(run: Path, reference: Path, window: int = WINDOW, u_max: float | None = None,
            cd_base: float | None = None) -> dict:
    """lift_ratio, residual_ratio, max_abs_u over the last ``window`` intervals of both runs, and the
    steady cost over the same intervals (mean u, mean |u|, mean u^2, mean C_L): a controller that calms the
    wake by holding a steady rotation shows there, not in the amplitude ratios. Drag: both mean C_D,
    ``cd_base`` (the base flow's, None: not known) and the share of the attainable reduction;
    ``bound_fraction``: the share of the window's intervals at the input bound ``u_max`` (None: not known, NaN)."""
    with open_episode(run) as ep, open_episode(reference) as ref:
        n = min(len(ep.cl), len(ref.cl))
        w = min(window, n)
        sl = slice(n - w, n)  # the last w intervals of both
        lift, lift_ref = amplitude(ep.cl[sl]), amplitude(ref.cl[sl])
        res, res_ref = residual_norm(ep.residual[sl]).mean(), residual_norm(ref.residual[sl]).mean()
        u = np.asarray(ep.u[sl], dtype=float)
        cd, cd_ref = float(np.mean(ep.cd[sl])), float(np.mean(ref.cd[sl]))
        share = drag_share(cd, cd_ref, cd_base)
        share = None if not np.isfinite(share) else share  # not known: null in the JSON files
        at_bound = float(np.mean(np.abs(u) >= u_max * (1 - 1e-6))) if u_max else None
        return {"lift_ratio": float(lift / lift_ref), "residual_ratio": float(res / res_ref),
                "lift_amplitude": float(lift), "lift_amplitude_reference": float(lift_ref),
                "residual_mean": float(res), "residual_mean_reference": float(res_ref),
                "max_abs_u": float(np.max(np.abs(ep.u[:n]))), "steps": int(n), "window": int(w),
                "cd_mean": cd, "cd_mean_reference": cd_ref,
                "u_mean": float(np.mean(u)), "abs_u_mean": float(np.mean(np.abs(u))),
                "cl_mean": float(np.mean(ep.cl[sl])), "cl_mean_reference": float(np.mean(ref.cl[sl])),
                "verdict": verdict(float(lift / lift_ref), float(res / res_ref), share),
                "cd_base": None if cd_base is None else float(cd_base), "drag_share": share,
                "u2_mean": float(np.mean(u ** 2)), "bound_fraction": at_bound}


def write_loop_csv(episode: Path, path: Path, extra: dict[str, np.ndarray] | None = None) -> Path:
    """The closed loop's time series, one row per interval: t, u, residual_x, residual_y, cd, cl,
    v at every probe, the controller's columns (``episode``: its episode file), then ``extra``."""
    with open_episode(episode) as ep:
        cols = {"t": ep.t, "u": ep.u, "residual_x": ep.residual[:, 0], "residual_y": ep.residual[:, 1],
                "cd": ep.cd, "cl": ep.cl}
        for probe, (x, y) in enumerate(ep.probe_xy):
            cols[f"v_{x:.2f}_{y:.2f}"] = ep.probes[:, probe, 1]
        cols.update(ep.control or {})
    cols.update(extra or {})
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(cols))
        for row in zip(*cols.values()):
            writer.writerow([f"{float(v):.8g}" for v in row])
    return path


@dataclass(frozen=True)
class MPCPart:
    """What ``run_mpc`` adds to a closed loop: the QPs' costs, the model, plug-in, goal and start."""

    controller_ms_per_step: float  # mean over the intervals a QP ran
    qp_ms_median: float
    qp_failures: int
    model: str
    plugin: str
    goal: str
    start: str
    qp_failure_log: list  # [{interval, status}] of the QPs that failed
    setup_ms: float = 0.0  # the controller's one-off setup: a global A's QP condensed at construction


@dataclass(frozen=True)
class PLawPart:
    """What ``run_pcontrol`` adds to a closed loop: the sensor point, gain, update rate and lag."""

    probe_xy: list  # [x, y] in D
    gain: float
    every_step: bool
    lag: int  # intervals


@dataclass(frozen=True)
class ClosedLoopRun:
    """One closed loop beside its reference (``to_dict()``: the run folder's summary.json, flat).

    The first fields are ``metrics``' over the last ``window`` intervals; then the run's files and
    costs; then ``controller``, what the controller adds (``MPCPart``, ``PLawPart``; None: neither,
    as ``run_loop`` returns it), and the figures."""

    lift_ratio: float  # amplitude(C_L) / amplitude(C_L of the reference)
    residual_ratio: float  # mean |momentum residual| / the reference's
    lift_amplitude: float
    lift_amplitude_reference: float
    residual_mean: float
    residual_mean_reference: float
    max_abs_u: float  # over the whole run
    steps: int  # intervals compared (the shorter of the run and its reference)
    window: int
    cd_mean: float
    cd_mean_reference: float
    u_mean: float  # the steady cost: a controller that holds a steady rotation shows here
    abs_u_mean: float
    cl_mean: float
    cl_mean_reference: float
    verdict: str  # mpc.config.verdict of the two ratios (and the drag share): stabilised / suppresses / ...
    cd_base: float | None  # C_D of the Re's base flow (None: not known)
    drag_share: float | None  # (cd_mean_reference - cd_mean) / (cd_mean_reference - cd_base); None without cd_base
    u2_mean: float  # the control effort, mean u^2
    bound_fraction: float | None  # share of the window's intervals at |u| = u_max (None: the policy has no bound)
    out: str
    episode: str
    reference: str
    solver_ms_per_interval: float
    wall_s: float
    policy: dict  # the policy's describe()
    controller: MPCPart | PLawPart | None = None
    figures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """The flat record: the run's fields, the controller's in their place, then the figures."""
        record = set_fields(self)  # the controller's part a nested dict (absent: None)
        part, figures = record.pop("controller", {}), record.pop("figures")
        return {**record, **{k: v for k, v in part.items() if v is not None}, "figures": figures}


def qp_costs(episode: Path) -> dict:
    """controller_ms_per_step (mean), qp_ms_median and qp_failures of an MPC episode, from its
    controller columns over the intervals a QP ran (qp_ms > 0; none: 0.0)."""
    with open_episode(episode) as ep:
        ctrl = ep.control  # MPCPolicy.columns
    active = ctrl["qp_ms"] > 0
    return {"controller_ms_per_step": float(np.mean(ctrl["controller_ms"][active])) if active.any() else 0.0,
            "qp_ms_median": float(np.median(ctrl["qp_ms"][active])) if active.any() else 0.0,
            "qp_failures": int(np.sum(ctrl["qp_ok"] == 0))}


def run_loop(cfg: Config, policy: Policy, out_dir: Path, name: str, resume: bool = False,
             progress: bool = True, cache: Path | None = None, on_snapshot=None,
             base: str | Path | None = None) -> ClosedLoopRun:
    """Run ``policy`` in closed loop (``cfg`` from ``loop_config``) and its reference; the summary
    (the caller adds its controller's part and writes summary.json once). ``base``: the Re's base-flow file, for
    the drag share (``base_flow_cd``; None or another state: NaN)."""
    out_dir = check_output_folder(out_dir)
    episode = out_dir / "episode.h5"
    if resume and not checkpoint_path(episode).is_file():  # before the reference is simulated
        raise DataFileError(f"{checkpoint_path(episode)}: no checkpoint to resume from; start the run without --resume")
    out_dir.mkdir(parents=True, exist_ok=True)
    ref = reference_run(cfg, cache or out_dir.parent / "reference", progress)
    info = run_episode(cfg, episode, resume=resume, progress=progress, policy=policy, label=name,
                       on_snapshot=on_snapshot)
    loop_metrics = metrics(episode, ref, u_max=policy.describe().get("u_max"), cd_base=base_flow_cd(cfg, base))
    write_loop_csv(episode, out_dir / f"{name}.csv")
    return ClosedLoopRun(**loop_metrics, out=str(out_dir), episode=str(episode), reference=str(ref),
                         solver_ms_per_interval=1e3 * info.solver_s / max(info.intervals_run, 1),
                         wall_s=info.wall_s, policy=policy.describe())


def load_run_json(run: Path, name: str = "summary.json",
                  hint: str = "is it a koop mpc / koop pcontrol run folder?") -> dict:
    """A JSON file of a run folder, or a clear error naming it and what to do."""
    path = Path(run) / name
    if not path.is_file():
        raise DataFileError(f"{path} not found: {hint.format(run=run)}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataFileError(f"{path} is not a JSON file ({e}): was the run interrupted? Rerun it") from None


def summary_rows(r: ClosedLoopRun) -> list[tuple]:
    """(quantity, value, reference, note) rows of a closed-loop run (MPC or P-law)."""
    rows = [("verdict", r.verdict, None, CRITERION),
            ("lift ratio", r.lift_ratio, None, f"last {r.window} intervals vs uncontrolled"),
            ("residual ratio", r.residual_ratio, None, "mean |momentum residual|, same intervals"),
            ("lift amplitude", r.lift_amplitude, None, f"uncontrolled {r.lift_amplitude_reference:.4f}"),
            ("mean C_D", r.cd_mean, None, f"uncontrolled {r.cd_mean_reference:.4f}, base flow "
             + ("n/a (--base)" if r.cd_base is None else f"{r.cd_base:.4f}")),
            ("drag share", "n/a" if r.drag_share is None else r.drag_share, None,
             "of the attainable reduction (C_D,unc - C_D) / (C_D,unc - C_D,base)"),
            ("effort mean u^2", r.u2_mean, None, "" if r.bound_fraction is None else
             f"at the bound {r.bound_fraction:.0%} of the intervals"),
            ("max |u|", r.max_abs_u, None, ""), ("intervals", r.steps, None, ""),
            ("solver ms / interval", r.solver_ms_per_interval, None, "")]
    if isinstance(r.controller, MPCPart):
        mpc = r.controller
        rows += [("controller ms / interval", mpc.controller_ms_per_step, None,
                  f"{100 * mpc.controller_ms_per_step / r.solver_ms_per_interval:.1f} % of the solver's"),
                 ("QP ms (median)", mpc.qp_ms_median, None, r.policy["plugin"]),
                 ("controller setup ms", mpc.setup_ms, None, "once: a global A's QP condensed before the loop"),
                 ("QP failures", mpc.qp_failures, None, "u = 0 for those intervals")]
    if "weight" in r.policy:
        policy = r.policy
        rows.append(("input weight R", policy["weight"], None, f"mpc.scale = {policy['scale']}, r = {policy['r']:g}; "
                     f"||B||^2 = {policy['b_norm2']:.4g}"))
    return rows + [("run folder", r.out, None, ""), ("wall time [s]", r.wall_s, None, "")]
