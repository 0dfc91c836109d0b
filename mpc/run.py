"""``koop mpc``: the trained model, the QP and the solver in one process, from a shedding start."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from learn.dynamics import check_data
from learn.registry import load_model
from mpc.config import MPCConfig
from mpc.controller import MPCPolicy
from mpc.figures import loop_figures
from mpc.loop import ClosedLoopRun, MPCPart, checked_start, goal_snapshot, loop_config, qp_costs, run_loop
from taichi_cfd.config import Config
from taichi_cfd.datafile import write_json_atomic
from taichi_cfd.errors import config_arg, path_arg
from taichi_cfd.resources import check_output_folder


def run_mpc(cfg: Config, mc: MPCConfig, model_dir: Path, goal: Path, start: Path, out_dir: Path,
            resume: bool = False, progress: bool = True, cache: Path | None = None, on_snapshot=None,
            figures: bool = True, base: Path | None = None) -> ClosedLoopRun:
    """Run MPC for ``mc.steps`` intervals; the run folder gets episode.h5, mpc.csv, summary.json and (``figures``)
    the run's figures (a spread draws them for its first phase only, beside its figure of every phase).
    ``base``: the Re's base-flow file for the drag share (default: the goal, when it is this Re's base flow)."""
    config_arg(cfg, Config, "run_mpc: cfg")
    config_arg(mc, MPCConfig, "run_mpc: mc")
    path_arg(model_dir, "run_mpc: model_dir", "a model folder")
    path_arg(goal, "run_mpc: goal", "a goal file (.h5, from steady())")
    path_arg(start, "run_mpc: start", "a start file (.h5, an episode whose final state starts the loop)")
    check_output_folder(path_arg(out_dir, "run_mpc: out_dir", "a run folder"))
    model = load_model(model_dir)
    obs = cfg.observation
    check_data(model, list(obs.channels), (obs.ny, obs.nx), str(model_dir))
    x_goal = goal_snapshot(cfg, goal)
    start = checked_start(cfg, start, progress)
    policy = MPCPolicy(model, x_goal, mc, extent=(obs.x_min, obs.x_max))
    run = run_loop(loop_config(cfg, start, mc.steps), policy, out_dir, "mpc", resume=resume, progress=progress,
                   cache=cache, on_snapshot=on_snapshot, base=goal if base is None else base)
    part = MPCPart(**qp_costs(Path(run.episode)), model=str(model_dir), plugin=mc.plugin, goal=str(goal),
                   start=str(start), qp_failure_log=[{"interval": k, "status": status} for k, status in policy.failures],
                   setup_ms=policy.setup_ms)
    run = replace(run, controller=part)
    if figures:
        run = replace(run, figures=loop_figures(Path(out_dir), "mpc", run))
    write_json_atomic(Path(out_dir) / "summary.json", run.to_dict())
    return run
