"""``koop mpc`` (and ``mpc analyze``) and ``koop pcontrol`` (and ``compare``, ``sweep``): the closed
loops of this package, each command one call of ``mpc.spread.run_closed_loop`` or its sibling."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from koop.console import (QUICK, ConfigOpt, JsonOpt, QuietOpt, ResumeOpt, SchedulerOpt, SetOpt,
                          StartOpt, StartsOpt, WorkersOpt, done, err, init, init_torch, load, log, rows)
from mpc import DEFAULT_START
from taichi_cfd.errors import ConfigError

BaseOpt = Annotated[Optional[Path], typer.Option("--base", help="The Re's base flow (koop sim --base-flow), for the drag "
                                                "share and the 'stabilised' verdict [koop mpc: the goal, if it is one].")]

# each command imports its mpc module (Taichi, torch, matplotlib) when it runs: `koop --help` starts without them

mpc_app = typer.Typer(invoke_without_command=True, help="Model predictive control with a learned model; "
                      "`koop mpc analyze RUN` finds the wake point the inputs follow.")
pcontrol_app = typer.Typer(invoke_without_command=True, help="Proportional control u = K v(probe) / U; "
                           "`compare` plots runs together, `sweep` maps sensor position x gain.")


@mpc_app.callback()
def mpc(
    ctx: typer.Context,
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder (koopman, takeishi or dmd).")] = None,
    goal: Annotated[Optional[Path], typer.Option("--goal", help="Goal state file (koop sim --steady --re 45, or --base-flow).")] = None,
    start: StartOpt = DEFAULT_START,
    base: BaseOpt = None,
    steps: Annotated[Optional[int], typer.Option(help="Control intervals (mpc.steps).")] = None,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/mpc/run"),
    resume: ResumeOpt = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Close the loop: every interval encode, refit A, solve the QP, apply u_0 to the running solver."""
    if ctx.invoked_subcommand is not None:
        return
    from mpc.spread import closed_loop_rows, run_closed_loop

    project = load(config, set_, mpc_steps=steps)
    init(project)
    init_torch("cpu", 1)
    r = run_closed_loop("mpc", project.sim, start, out_dir, starts, workers=workers, scheduler=scheduler, resume=resume,
                        progress=not quiet, mc=project.control.mpc, model_dir=model, goal=goal, base=base)
    rows(*closed_loop_rows("mpc", r))
    done(r, json_)


@mpc_app.command("analyze")
def mpc_analyze(
    run: Annotated[Path, typer.Argument(help="A koop mpc run folder.")],
    max_lag: Annotated[int, typer.Option(min=0, help="Largest lag (intervals) between v and u searched.")] = 8,
    region: Annotated[str, typer.Option(help="Sensor candidates: centreline (y = 0, the paper's) or wake (every point).")] = "centreline",
    tie: Annotated[float, typer.Option(min=0.0, max=0.999, help="Near-ties: local maxima of R^2 within this of the best.")] = 0.02,
    law: Annotated[bool, typer.Option("--law", help="The MPC's exact feedback map: du_0/dx through the encoder.")] = False,
    validate: Annotated[bool, typer.Option("--validate", help="Run the derived P-law in closed loop from the MPC's start.")] = False,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """The P-law u = K v(x, t - lag) / U that explains the MPC's inputs; optionally its exact law and a closed-loop check."""
    from mpc.analyze import summary_rows
    from mpc.law import analyze

    project = None
    if validate:
        project = load(config, set_)
        init(project)
    if law:
        init_torch("cpu", 1)
    r = analyze(run, max_lag=max_lag, region=region, tie=tie, law=law, validate=validate, cfg=project and project.sim,
                pc=project and project.control.pcontrol, progress=not quiet)
    rows(f"koop mpc analyze {run}", summary_rows(r))
    done(r, json_)


@mpc_app.command("probes")
def mpc_probes(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Episode file the probe model is fitted on "
                                             "(it must have recorded the probes; repeatable).")],
    probe: Annotated[Optional[list[str]], typer.Option("--probe", help="A probe the MPC sees: d*, d*/2, 2d* or X,Y "
                                                       "in D (repeatable; default: the config's probes).")] = None,
    qr: Annotated[Optional[int], typer.Option("--qr", min=1, help="Place N probes by QR pivoting on the first N "
                                              "POD modes of v in the --data episodes (points of their observation "
                                              "grid; learn.placement), in place of --probe.")] = None,
    base: BaseOpt = None,
    start: StartOpt = DEFAULT_START,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/mpc/probes"),
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """MPC from probes alone: a delay model of the probe vector, the box QP (config section probe_mpc)."""
    from mpc.config import parse_probe
    from mpc.spread import closed_loop_rows, run_closed_loop

    project = load(config, set_)
    init(project)
    if qr and probe:
        raise ConfigError("koop mpc probes: give --probe or --qr, not both")
    xy = [parse_probe(p) for p in probe] if probe else None
    if qr:
        from learn.placement import qr_sensors

        try:
            xy = qr_sensors(list(data), r=qr, channel="v", count=qr).tolist()
        except ValueError as e:  # a grid that differs between files, r above the data's rank
            raise ConfigError(f"--qr {qr}: {e}") from None
    r = run_closed_loop("probe_mpc", project.sim, start, out_dir, starts, workers=workers, progress=not quiet,
                        pc=project.control.probe_mpc, files=list(data), base=base, probes=xy)
    rows(*closed_loop_rows("probe_mpc", r))
    done(r, json_)


def lqg(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Identification episode near the base flow "
                                             "(koop sim --near-base; repeatable).")],
    base: Annotated[Path, typer.Option("--base", help="The Re's base flow (koop sim --base-flow): the state "
                                       "the LQR drives the flow to.")],
    start: StartOpt = DEFAULT_START,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/lqg/run"),
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """The field's linear baseline: LQR + Kalman filter on a model identified near the base flow (config section lqg)."""
    from mpc.spread import closed_loop_rows, run_closed_loop

    project = load(config, set_)
    init(project)
    lc = project.control.lqg
    r = run_closed_loop("lqg", project.sim, start, out_dir, starts, workers=workers, progress=not quiet, lc=lc,
                        files=list(data), base=base)
    title, table = closed_loop_rows("lqg", r)
    rows(title if starts > 1 else f"koop lqg (n = {lc.modes}, r = {lc.r:g}, {lc.sensor} sensor)", table)
    done(r, json_)


@pcontrol_app.callback()
def pcontrol(
    ctx: typer.Context,
    probe: Annotated[Optional[str], typer.Option(help="Sensor: d*, d*/2, 2d* or X,Y in D (pcontrol.probe).")] = None,
    gain: Annotated[Optional[float], typer.Option(help="K in u = K v / U (pcontrol.gain).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Control intervals (pcontrol.steps).")] = None,
    every_step: Annotated[bool, typer.Option("--every-step", help="Update u at every solver step.")] = False,
    lag: Annotated[Optional[int], typer.Option(min=0, help="Delayed sensor: u_k = K v_{k-lag} (pcontrol.lag).")] = None,
    from_mpc: Annotated[Optional[Path], typer.Option("--from-mpc", help="Take the point, K and the lag from "
                                                     "`koop mpc analyze RUN`.")] = None,
    start: StartOpt = DEFAULT_START,
    base: BaseOpt = None,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/pcontrol/run"),
    resume: ResumeOpt = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run u = clip(K v(probe) / U, +-u_max) in closed loop beside the uncontrolled run."""
    if ctx.invoked_subcommand is not None:
        return
    from mpc.pcontrol import resolve_law
    from mpc.spread import closed_loop_rows, run_closed_loop

    xy, gain, lag = resolve_law(probe, gain, lag, from_mpc)
    project = load(config, set_, pcontrol_steps=steps, pcontrol_every_step=every_step or None, pcontrol_lag=lag)
    init(project)
    r = run_closed_loop("pcontrol", project.sim, start, out_dir, starts, workers=workers, scheduler=scheduler,
                        resume=resume, progress=not quiet, pc=project.control.pcontrol, gain=gain, probe=xy,
                        base=base)
    rows(*closed_loop_rows("pcontrol", r))
    done(r, json_)


@pcontrol_app.command("compare")
def pcontrol_compare(
    runs: Annotated[list[Path], typer.Argument(help="Run folders of koop pcontrol (or koop mpc).")],
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Figure (PNG).")] = Path("runs/pcontrol/compare.png"),
) -> None:
    """Residuals against t of several runs on one plot (the paper's figure 6)."""
    from mpc.figures import compare_figure

    err.print(f"figure: {compare_figure(runs, out_path)}", soft_wrap=True)


@pcontrol_app.command("sweep")
def pcontrol_sweep(
    x: Annotated[str, typer.Option("--x", help="Sensor x / D: start:stop:step or a comma list.")] = "1:5:0.25",
    gain: Annotated[str, typer.Option("--gain", help="Gains K: start:stop:step or a comma list.")] = "-1.5:1.5:0.1",
    re: Annotated[Optional[float], typer.Option("--re", help="Reynolds number (the start state must be at it).")] = None,
    start: StartOpt = DEFAULT_START,
    steps: Annotated[Optional[int], typer.Option(help="Control intervals per case (pcontrol.steps).")] = None,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Sweep folder.")] = Path("runs/pcontrol/sweep"),
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Every (sensor x, gain) pair as an episode on Dask; a heatmap of the lift ratio (resumable)."""
    from mpc.sweep import parse_range, run_sweep, summary_rows

    project = load(config, set_, flow_re=re, pcontrol_steps=steps)
    init(project)
    r = run_sweep(project.sim, project.control.pcontrol, start, parse_range(x, "x"), parse_range(gain, "gain"), out_dir,
                  scheduler=scheduler, workers=workers, progress=not quiet, log=log)
    rows("koop pcontrol sweep", summary_rows(r))
    done(r, json_)
