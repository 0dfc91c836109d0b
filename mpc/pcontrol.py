"""``koop pcontrol``: u = clip(K v(probe) / U, +-u_max) from one wake sensor (the paper's section 5.2)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

from mpc.analyze import load_analysis
from mpc.config import PControlConfig, parse_probe
from mpc.loop import ClosedLoopRun, PLawPart, checked_start, loop_config, run_loop, summary_rows
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import write_json_atomic
from taichi_cfd.errors import ControlError, config_arg, path_arg
from taichi_cfd.policy import PPolicy
from taichi_cfd.resources import check_output_folder

# mpc.figures (matplotlib) is imported in run_pcontrol: the sweep, the spread and the law's checks start without it


def check_probe(cfg: Config, xy: tuple[float, float]) -> None:
    """Refuse a probe outside the observation grid (hence the domain) or inside the cylinder."""
    obs = cfg.observation
    x, y = xy
    if not (obs.x_min <= x <= obs.x_max and obs.y_min <= y <= obs.y_max):
        raise ControlError(f"probe ({x:g}, {y:g}) D is off the observation grid: x must lie in [{obs.x_min:g}, "
                           f"{obs.x_max:g}] and y in [{obs.y_min:g}, {obs.y_max:g}] D")
    if math.hypot(x, y) <= 0.5:
        raise ControlError(f"probe ({x:g}, {y:g}) D lies inside the cylinder (radius 0.5 D at the origin): "
                           "use a point in the wake, e.g. d* = 2.14,0.02")


def pcontrol_policy(cfg: Config, pc: PControlConfig, gain: float | None = None,
                    probe: str | tuple[float, float] | None = None) -> tuple[PPolicy, tuple]:
    """The P-law policy (``pc.lag``: a delayed sensor) and the probes to observe (the config's, plus the sensor)."""
    xy = parse_probe(probe or pc.probe) if not isinstance(probe, tuple) else probe
    check_probe(cfg, xy)
    if gain is not None and not math.isfinite(gain):
        raise ConfigError(f"gain {gain} must be a finite number (the paper's K = 0.4)")
    probes = list(cfg.observation.probes)
    if xy not in probes:
        probes.append(xy)
    substeps = cfg.flow.units.steps(cfg.sim.snapshot_interval) if pc.every_step else 1
    policy = PPolicy(probes.index(xy), xy, pc.gain if gain is None else gain, pc.u_max, substeps=substeps, lag=pc.lag)
    return policy, tuple(probes)


def run_pcontrol(cfg: Config, pc: PControlConfig, start: Path, out_dir: Path, gain: float | None = None,
                 probe: str | tuple[float, float] | None = None, resume: bool = False, progress: bool = True,
                 cache: Path | None = None, figures: bool = True, base: Path | None = None) -> ClosedLoopRun:
    """The P-law u = K v(probe) in closed loop from ``start`` for ``pc.steps`` intervals; the run
    folder gets episode.h5, pcontrol.csv, summary.json and (``figures``) the run's figures. ``base``: the Re's
    base-flow file (``koop sim --base-flow``), for the drag share."""
    config_arg(cfg, Config, "run_pcontrol: cfg")
    config_arg(pc, PControlConfig, "run_pcontrol: pc")
    path_arg(start, "run_pcontrol: start", "a start file (.h5, an episode whose final state starts the loop)")
    check_output_folder(path_arg(out_dir, "run_pcontrol: out_dir", "a run folder"))
    policy, probes = pcontrol_policy(cfg, pc, gain, probe)  # a bad gain or probe: refused before any simulation
    start = checked_start(cfg, start, progress)
    run = run_loop(loop_config(cfg, start, pc.steps, probes), policy, out_dir, "pcontrol", resume=resume,
                   progress=progress, cache=cache, base=base)
    run = replace(run, controller=PLawPart(list(policy.probe_xy), policy.gain, pc.every_step, pc.lag))
    if figures:
        from mpc.figures import loop_figures

        run = replace(run, figures=loop_figures(Path(out_dir), "pcontrol", run))
    write_json_atomic(Path(out_dir) / "summary.json", run.to_dict())
    return run


def law_from_mpc(run: Path, gain: float | None = None, lag: int | None = None) -> tuple[tuple[float, float], float, int]:
    """The point, gain and lag ``koop mpc analyze RUN`` derived (``gain`` / ``lag`` given: they win)."""
    law = load_analysis(run)
    return ((float(law["x_over_d"]), float(law["y_over_d"])), float(law["gain"]) if gain is None else gain,
            int(law["lag"]) if lag is None else lag)


def resolve_law(probe: str | None, gain: float | None, lag: int | None,
                from_mpc: Path | None) -> tuple[tuple[float, float] | None, float | None, int | None]:
    """The sensor point, gain and lag of ``koop pcontrol``: those given win over the ones
    ``koop mpc analyze FROM_MPC`` derived; None: the config's."""
    xy = parse_probe(probe) if probe is not None else None
    if from_mpc is not None:
        law_xy, gain, lag = law_from_mpc(from_mpc, gain, lag)
        xy = xy or law_xy
    return xy, gain, lag


def pcontrol_rows(r: ClosedLoopRun) -> list[tuple]:
    """(quantity, value, reference, note) rows of a ``run_pcontrol`` run."""
    law = r.controller
    return [("probe (x, y) [D]", f"{law.probe_xy[0]:.3f}, {law.probe_xy[1]:.3f}", None, ""),
            ("gain K", law.gain, None, "every step" if law.every_step else "once per interval"),
            ("sensor lag [intervals]", law.lag, None, ""), *summary_rows(r)]
