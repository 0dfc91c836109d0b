"""Closed loops as Dask tasks, and ``--starts N``: one controller from N phases of the limit cycle.

Phase j of N (j = 0..N-1) starts the loop lead_j = j T / (2 N) D/U after the start file's final
state (``sim.lead``: the unforced flow advanced first), T the shedding period (1 / St of the
start file's lift when it holds two periods, else Williamson's fit at the config's Re). The
phases span half a period, not one: half a period on, the shedding flow is the mirror image of
itself (y -> -y, v -> -v, C_L -> -C_L), so a phase T/2 later repeats the first one's ratios (to
1e-4 at Re 60) and is no independent sample. Each
phase is one task on a ``Pool`` (a Dask LocalCluster of one-thread workers, or a running
scheduler) and runs against its own uncontrolled reference from the same phase; the spread is
the median, min and max of each ratio over the phases.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from mpc.config import CRITERION, PControlConfig, verdict
from mpc.loop import ClosedLoopRun, checked_start, summary_rows
from mpc.pcontrol import pcontrol_policy, pcontrol_rows, run_pcontrol
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import open_episode, write_json_atomic
from taichi_cfd.pool import Pool, check_workers
from taichi_cfd.resources import check_output_folder
from taichi_cfd.runtime import ensure_taichi
from taichi_cfd.signals import strouhal, williamson_st

# mpc.run, learn.runtime (torch) and mpc.figures (matplotlib) are imported where used: P-law runs start without torch

SPREAD_KEYS = ("lift_ratio", "residual_ratio", "max_abs_u", "u_mean", "abs_u_mean", "cl_mean", "cd_mean",
               "cd_mean_reference", "drag_share", "u2_mean", "bound_fraction")


@dataclass(frozen=True)
class Spread:
    """One controller from N start phases (``to_dict()``: spread.json): each phase's ratios and
    steady cost, and their median / min / max."""

    kind: str  # "mpc" or "pcontrol"
    starts: int
    period: float  # T in D/U
    period_from: str  # the start file's lift, or Williamson's fit
    leads: list[float]  # D/U after the start file's final state, per phase
    phases: list[dict]  # {phase, lead, SPREAD_KEYS..., out}
    spread: dict  # key -> {median, min, max}
    steps: int
    window: int
    out: str
    policy: dict
    figure: str  # the phases' residuals on one figure
    verdict: str = ""  # mpc.config.verdict of the worst phase (the largest lift and residual ratios)

    def to_dict(self) -> dict:
        return asdict(self)


def spread_of(runs: list[dict], keys: tuple[str, ...] = SPREAD_KEYS) -> dict:
    """{key: {median, min, max}} of each closed-loop summary value over ``runs`` (the phases)."""
    def of(v):  # a value not known in any run (None, e.g. no base flow): each statistic None
        if any(x is None or x != x for x in v):
            return {"median": None, "min": None, "max": None}
        return {"median": float(np.median(v)), "min": float(min(v)), "max": float(max(v))}

    return {k: of([r.get(k) for r in runs]) for k in keys}


def spread_verdict(sp: dict) -> str:
    """The verdict of a spread: ``mpc.config.verdict`` of the worst phase's lift and residual ratios (the largest)
    and the median drag share."""
    share = sp.get("drag_share", {}).get("median")
    return verdict(sp["lift_ratio"]["max"], sp["residual_ratio"]["max"], share)


def run_one_loop(kind: str, cfg: Config, **kwargs) -> "ClosedLoopRun":
    """``run_mpc`` (kind 'mpc') or ``run_pcontrol`` (kind 'pcontrol') with ``kwargs``."""
    if kind == "mpc":
        from mpc.run import run_mpc

        return run_mpc(cfg, **kwargs)
    if kind == "lqg":
        from mpc.lqg import run_lqg

        return run_lqg(cfg, **kwargs)
    if kind == "probe_mpc":
        from mpc.probe_mpc import run_probe_mpc

        return run_probe_mpc(cfg, **kwargs)
    return run_pcontrol(cfg, **kwargs)


def loop_task(kind: str, cfg: Config, **kwargs) -> "ClosedLoopRun":
    """One closed loop (``kind`` 'mpc' or 'pcontrol') on a worker: one solver thread, one torch thread."""
    from learn.runtime import configure_torch

    cfg = replace(cfg, solver=replace(cfg.solver, threads=1))
    ensure_taichi(cfg.solver.arch, 1, cfg.solver.precision)
    configure_torch("cpu", 1)
    return run_one_loop(kind, cfg, progress=False, **kwargs)


def shedding_period(cfg: Config, start: Path) -> tuple[float, str]:
    """T = 1 / St in D/U and where it came from: the start file's lift, or Williamson's fit."""
    with open_episode(start) as ep:
        st = strouhal(ep.t, ep.cl) if len(ep.t) > 2 else float("nan")
    if np.isfinite(st) and st > 0:
        return 1.0 / st, "the start file's lift"
    return 1.0 / williamson_st(cfg.flow.re), f"Williamson's St(Re = {cfg.flow.re:g}) fit (the start file holds < 2 periods)"


def phase_leads(cfg: Config, start: Path, starts: int, period: float | None = None) -> tuple[list[float], float, str]:
    """The leads j T / (2 N), j = 0..N-1 (half a period: the other half is the mirror image),
    rounded to whole solver steps; T and its source."""
    if not isinstance(starts, int) or starts < 1:
        raise ConfigError(f"starts = {starts!r} must be an integer >= 1")
    if period is not None and not (np.isfinite(period) and period > 0):
        raise ConfigError(f"period = {period} must be a finite time > 0 (D/U)")
    t, source = (period, "given") if period is not None else shedding_period(cfg, start)
    return [whole_steps(cfg, j * t / (2 * starts)) for j in range(starts)], t, source


def whole_steps(cfg: Config, lead: float) -> float:
    """``lead`` (D/U) rounded to a whole number of solver steps (1 / steps_per_tc D/U each)."""
    dt = 1.0 / cfg.flow.units.steps_per_tc
    return round(round(lead / dt) * dt, 9)


def held_out_lead(cfg: Config, start: Path, starts: int, j: int = 0, period: float | None = None) -> float:
    """(2 j + 1) T / (4 N), rounded to a whole solver step: a start between the reported phases j T / (2 N)
    (``phase_leads``), so that a choice made on runs from it (the aggregation's round) is made on none of them;
    j = 0..N - 1 gives N such starts, each between two reported phases, and j = N..2 N - 1 N more in the second
    half of the period (between the reported phases' mirror images)."""
    if not (isinstance(j, int) and 0 <= j < 2 * max(starts, 1)):
        raise ConfigError(f"held-out start {j!r} must be a whole number in 0..{2 * starts - 1} (one between each two "
                          "reported phases or their mirror images)")
    t = period if period is not None else shedding_period(cfg, start)[0]
    return whole_steps(cfg, (2 * j + 1) * t / (4 * starts))


def run_spread(kind: str, cfg: Config, starts: int, start: Path, out_dir: Path, workers: int | None = None,
               scheduler: str | None = None, period: float | None = None, progress: bool = True,
               resume: bool = False, cache: Path | None = None, **kwargs) -> Spread:
    """``kind`` ('mpc' or 'pcontrol', with its ``kwargs`` for run_mpc / run_pcontrol) from ``starts``
    phases: OUT/phase_j run folders (the first with its run figures), OUT/reference (or ``cache``: a
    folder of uncontrolled references shared with other runs from the same start), OUT/spread.json,
    OUT/spread_residuals.png (every phase's residuals)."""
    from mpc.figures import compare_figure

    if resume:
        raise ConfigError("--resume runs one phase; with --starts N rerun the command (finished references are reused)")
    check_workers(workers)
    out = check_output_folder(out_dir)
    if kind == "pcontrol":  # a bad gain or probe: refused before any simulation
        pcontrol_policy(cfg, kwargs.get("pc") or PControlConfig(), kwargs.get("gain"), kwargs.get("probe"))
    start = checked_start(cfg, start, progress)
    leads, t, source = phase_leads(cfg, start, starts, period)
    out.mkdir(parents=True, exist_ok=True)
    pool = Pool(workers or min(starts, max(cfg.solver.threads, 1)), scheduler)
    try:
        futs = []
        for j, lead in enumerate(leads):
            c = replace(cfg, sim=replace(cfg.sim, initial=str(start), lead=lead))
            # the first phase's run draws its figures; the spread's figure shows every phase's residuals
            futs.append(pool.submit(_phase_task(kind, c, start, out / f"phase_{j}", cache or out / "reference",
                                                {**kwargs, "figures": j == 0}),
                                    key=f"{kind}-phase-{j}-{out.name}"))
        cols = (TextColumn(f"[bold]{kind} x {starts} phases"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TimeRemainingColumn())
        runs = []
        with Progress(*cols, disable=not progress) as bar:
            task = bar.add_task("phases", total=starts)
            for f in futs:
                runs.append(f.result())
                bar.advance(task)
    finally:
        pool.close()
    phases = [{"phase": j, "lead": lead, **{k: getattr(r, k) for k in SPREAD_KEYS}, "out": r.out}
              for j, (lead, r) in enumerate(zip(leads, runs))]
    figure = compare_figure([Path(p["out"]) for p in phases], out / "spread_residuals.png",
                            labels=[f"phase {p['phase']}: lead {p['lead']:.2f} D/U" for p in phases],
                            title=f"{ {'mpc': 'MPC', 'lqg': 'LQG', 'probe_mpc': 'MPC from probes'}.get(kind, 'P-law')} from "
                                  f"{starts} start phases")
    sp = spread_of(phases)
    s = Spread(kind, starts, t, source, leads, phases, sp, runs[0].steps, runs[0].window, str(out),
               runs[0].policy, str(figure), spread_verdict(sp))
    write_json_atomic(out / "spread.json", s.to_dict())
    return s


def _phase_task(kind: str, cfg: Config, start: Path, out_dir: Path, cache: Path, kwargs: dict):
    return partial(loop_task, kind, cfg, start=start, out_dir=out_dir, cache=cache, **kwargs)


def spread_rows(s: Spread) -> list[tuple[str, object, None, str]]:
    """(quantity, value, reference, source) rows of a spread for the CLI's table."""
    rows = [("verdict (worst phase)", s.verdict, None, CRITERION),
            ("start phases", s.starts, None, f"leads {', '.join(f'{x:.2f}' for x in s.leads)} D/U; "
                                             f"T = {s.period:.2f} D/U from {s.period_from}")]
    for k in SPREAD_KEYS:
        v = s.spread[k]
        if v["median"] is None:
            rows.append((f"{k.replace('_', ' ')}: median", "n/a", None, "not known (drag share: give --base)"))
            continue
        rows.append((f"{k.replace('_', ' ')}: median", v["median"], None, f"min {v['min']:.4g}, max {v['max']:.4g}"))
    return rows + [("intervals", s.steps, None, f"ratios over the last {s.window}"),
                   ("run folder", s.out, None, ""), ("figure", s.figure, None, "")]


def run_closed_loop(kind: str, cfg: Config, start: Path, out_dir: Path, starts: int = 1, workers: int | None = None,
                    scheduler: str | None = None, resume: bool = False, progress: bool = True,
                    **kwargs) -> "ClosedLoopRun | Spread":
    """``koop mpc`` / ``koop pcontrol``: one run (``starts`` 1: run_mpc / run_pcontrol with ``kwargs``)
    or the spread over ``starts`` phases (run_spread)."""
    if kind not in ("mpc", "pcontrol", "lqg", "probe_mpc"):
        raise ConfigError(f"kind = {kind!r}: 'mpc', 'pcontrol', 'lqg' or 'probe_mpc'")
    if kind == "mpc" and (kwargs.get("model_dir") is None or kwargs.get("goal") is None):
        raise ConfigError("koop mpc needs --model DIR and --goal FILE (e.g. koop sim --steady --re 45 --out "
                          "runs/goal/steady_re45.h5)")
    if not isinstance(starts, int) or starts < 1:
        raise ConfigError(f"starts = {starts!r} must be an integer >= 1")
    if starts > 1:
        return run_spread(kind, cfg, starts, start, out_dir, workers=workers, scheduler=scheduler, progress=progress,
                          resume=resume, **kwargs)
    return run_one_loop(kind, cfg, start=start, out_dir=out_dir, resume=resume, progress=progress, **kwargs)


def closed_loop_rows(kind: str, r: "ClosedLoopRun | Spread") -> tuple[str, list[tuple]]:
    """The title and rows of run_closed_loop's result."""
    if isinstance(r, Spread):
        return f"koop {kind} --starts {r.starts}", spread_rows(r)
    if kind in ("lqg", "probe_mpc"):
        return f"koop {'lqg' if kind == 'lqg' else 'mpc probes'}", summary_rows(r)
    if kind == "mpc":
        p = r.policy
        weight = "||B||^2" if p.get("scale", "step") == "step" else "B'QB"
        return f"koop mpc ({p['model']}, R = {p['r']:g} {weight}, u_max {p['u_max']:g})", summary_rows(r)
    return "koop pcontrol", pcontrol_rows(r)
