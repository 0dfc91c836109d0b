"""The ``koop`` command line: parse, load the config once, call one library function, print its rows.

Every check on a value lives in the library (or in Typer's own ``min=`` where it is purely an
argument's range), so Python callers get the same refusals; each package builds the rows of its
own results (``summary_rows`` and friends) and this module only draws them.
"""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core
from rich.console import Console
from rich.markup import escape
from rich.table import Table


class _KoopGroup(typer.core.TyperGroup):
    """The one place errors reach the user: a ``KoopError`` (config, data file, model, control,
    divergence) prints its message as one line and exits with its code (2: config, 1: others);
    Ctrl-C says what was kept. Anything else is a bug and keeps its traceback."""

    def invoke(self, ctx):
        from taichi_cfd.errors import ConfigError, KoopError

        try:
            return super().invoke(ctx)
        except KoopError as e:
            prefix = "config error: " if isinstance(e, ConfigError) else ""
            err.print(f"[red]{prefix}{escape(str(e))}[/red]", soft_wrap=True)
            raise typer.Exit(e.exit_code)
        except KeyboardInterrupt:
            err.print("[yellow]interrupted:[/yellow] what was done is kept (episode files marked truncated, "
                      "the last checkpoint); continue with --resume", soft_wrap=True)
            raise typer.Exit(130)


app = typer.Typer(cls=_KoopGroup, add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
                  help="Simulate, learn and control unsteady cylinder flow (Morton et al. 2018).")
bench_app = typer.Typer(no_args_is_help=True, help="Throughput measurements.")
app.add_typer(bench_app, name="bench")
mpc_app = typer.Typer(invoke_without_command=True, help="Model predictive control with a learned model; "
                      "`koop mpc analyze RUN` finds the wake point the inputs follow.")
app.add_typer(mpc_app, name="mpc")
pcontrol_app = typer.Typer(invoke_without_command=True, help="Proportional control u = K v(probe) / U; "
                           "`compare` plots runs together, `sweep` maps sensor position x gain.")
app.add_typer(pcontrol_app, name="pcontrol")
err = Console(stderr=True)  # messages: err.print(..., soft_wrap=True) keeps paths on one line
out = Console()

QUICK = Path("configs/quick.toml")
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML config (default: built-in defaults).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a field: section.field=value (repeatable).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object as the last stdout line.")]
QuietOpt = Annotated[bool, typer.Option(help="No progress bar.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="torch device: cpu, cuda, ...")]
StartOpt = Annotated[Path, typer.Option("--start", help="Episode file whose final state starts the loop "
                                         "(default: a developed Re 50 shedding state, simulated once).")]
StartsOpt = Annotated[int, typer.Option(min=1, help="Run from N phases of the shedding cycle (sim.lead spread over "
                                        "one period), each against its own reference; report median / min / max.")]
WorkersOpt = Annotated[Optional[int], typer.Option(min=1, help="Dask workers (default: cores / solver.threads).")]
SchedulerOpt = Annotated[Optional[str], typer.Option(help="Address of a running Dask scheduler (default: a LocalCluster).")]
DEFAULT_START = Path("runs/start/shedding.h5")


def _load(path: Optional[Path], sets: Optional[list[str]], **fields):
    """The project config (koop_config.KoopConfig) with the options given as ``section_field=value``."""
    from koop_config import load

    extra = tuple(f"{k.replace('_', '.', 1)}={json.dumps(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else v}"
                  for k, v in fields.items() if v is not None)
    return load(path, sets, extra)


def _init(k, device: str | None = None) -> None:
    """Taichi for the solver sections; torch (``device``) with the config's thread count."""
    from taichi_cfd.runtime import init_taichi

    s = k.sim.solver
    init_taichi(s.arch, s.threads, s.precision)
    if device is not None:
        _torch(device, k.learn.train.threads)


def _torch(device: str, threads: int) -> None:
    from learn.runtime import configure_torch

    configure_torch(device, threads)


def _finite(x):
    """JSON has no NaN or Infinity: those become null, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _done(r: dict, json_: bool) -> None:
    if json_:
        clean = {k: v for k, v in r.items() if not k.startswith("_")}
        print(json.dumps(_finite(json.loads(json.dumps(clean, default=float))), allow_nan=False))


def _band(value, ref: tuple[float, float] | None) -> str:
    if ref is None or value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return ""
    return "[green]pass[/green]" if ref[0] <= value <= ref[1] else "[red]outside[/red]"


def _rows(title: str, rows: list[tuple]) -> None:
    """Draw (quantity, value, reference band or None, source) rows."""
    t = Table(title=title)
    for c in ("quantity", "koop", "reference", "source", ""):
        t.add_column(c)
    for name, value, ref, source in rows:
        t.add_row(name, f"{value:.5g}" if isinstance(value, float) else escape(str(value)),
                  f"[{ref[0]:.5g}, {ref[1]:.5g}]" if ref else "", escape(str(source)), _band(value, ref))
    err.print(t)


def _grid(title: str, columns: tuple[str, ...], rows: list[tuple[str, ...]], console: Console | None = None) -> None:
    """Draw a table of strings under ``columns``."""
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for row in rows:
        t.add_row(*(escape(str(v)) for v in row))
    (console or err).print(t)


def _log(message: str) -> None:
    err.print(escape(message), soft_wrap=True)


class Case(str, Enum):
    dfg1 = "dfg1"
    dfg2 = "dfg2"
    shedding = "shedding"


@app.command()
def validate(
    case: Annotated[Case, typer.Argument(help="dfg1 (Re 20), dfg2 (Re 100) or shedding (unconfined Re 45-50).")],
    cells_per_d: Annotated[Optional[int], typer.Option(help="Resolution (default: 40 for DFG, the config's for shedding).")] = None,
    u_lattice: Annotated[float, typer.Option(help="Lattice inflow speed for the DFG cases.")] = 0.05,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the figure.")] = Path("runs/validate"),
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run a validation case against published numbers; print a table, write a figure."""
    from taichi_cfd import validate as v
    from taichi_cfd.resources import check_output_folder

    k = _load(config, set_)
    check_output_folder(out_dir)
    _init(k)
    r = v.run_case(case.value, cells_per_d, u_lattice, k.sim, tuple(set_ or ()), progress=not quiet)
    r["figure"] = str(v.plot(r, out_dir / f"{case.value}.png"))
    _rows(f"koop validate {case.value} ({r['cells_per_d']} cells per D)", v.summary_rows(r))
    err.print(f"figure: {r['figure']}")
    _done(r, json_)


@app.command()
def sim(
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Episode file (HDF5).")] = Path("runs/sim/episode.h5"),
    re: Annotated[Optional[float], typer.Option("--re", help="Reynolds number (flow.re).")] = None,
    snapshots: Annotated[Optional[int], typer.Option(help="Snapshots to record (sim.snapshots).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    steady: Annotated[bool, typer.Option("--steady", help="Run to a steady state (the goal state at Re 45).")] = False,
    base_flow: Annotated[bool, typer.Option("--base-flow", help="The unstable base flow by selective frequency damping.")] = False,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Simulate one episode (or a goal state) and write it as an HDF5 data file."""
    from taichi_cfd.episode import run_episode, run_steady, summary_rows

    k = _load(config, set_, flow_re=re, sim_snapshots=snapshots)
    _init(k)
    if steady or base_flow:
        r = run_steady(k.sim, out_path, sfd=base_flow, progress=not quiet)
    else:
        r = run_episode(k.sim, out_path, resume=resume, progress=not quiet)
    _rows(f"koop sim (Re {k.sim.flow.re:g})", summary_rows(r, k.sim))
    _done(r, json_)


@app.command()
def campaign(
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for the episode files and manifest.json.")] = Path("runs/campaign"),
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run a campaign of episodes as Dask tasks; one episode file each plus manifest.json (resumable)."""
    from taichi_cfd.campaign import COLUMNS, expand, manifest_rows, run_campaign, unfinished

    k = _load(config, set_)
    m = run_campaign(k.raw, expand(k.campaign), out_dir, scheduler=scheduler, workers=workers, progress=not quiet,
                     log=_log)
    _grid(f"koop campaign -> {out_dir}", COLUMNS, manifest_rows(m))
    _done(m, json_)
    failed = unfinished(m)
    if failed:
        err.print(f"[red]{len(failed)} episode(s) not done: {', '.join(failed)}; run the same command again[/red]")
        raise typer.Exit(1)


@app.command()
def show(
    path: Annotated[Path, typer.Argument(help="An episode file written by koop sim.")],
    out_dir: Annotated[Optional[Path], typer.Option("--out", help="Folder for the figures (default: beside the file).")] = None,
    index: Annotated[int, typer.Option(help="Snapshot to draw.")] = 0,
    gif: Annotated[bool, typer.Option(help="Also write the vorticity animation.")] = True,
    xdmf: Annotated[bool, typer.Option("--xdmf", help="Write F.xdmf beside the file for ParaView (no copy of the data).")] = False,
) -> None:
    """Print a data file's summary; draw one snapshot's channels and a vorticity GIF."""
    from taichi_cfd.show import show_file

    r = show_file(path, out_dir, index, gif=gif, xdmf=xdmf)
    _grid(f"koop show {path}", ("field", "value"), r["rows"], out)
    for label, key in (("figure", "figure"), ("residual history", "residual"), ("animation", "animation"),
                       ("ParaView index", "xdmf")):
        if r.get(key):
            out.print(f"{label}: {r[key]}")


class ModelKind(str, Enum):
    koopman = "koopman"
    takeishi = "takeishi"
    vbf = "vbf"
    dmd = "dmd"


@app.command()
def train(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Episode file from koop sim (repeatable).")],
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Optional[Path], typer.Option("--out", "-o", help="Model folder (default: runs/models/<model>).")] = None,
    model: Annotated[ModelKind, typer.Option("--model", help="Dynamics model (model.kind).")] = ModelKind.koopman,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the folder's checkpoint.pt.")] = False,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start from this model folder's weights.")] = None,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train a dynamics model on episode files; writes the model folder and a loss curve."""
    from learn.pipeline import MODELS_DIR, train_files, train_rows

    k = _load(config, set_, model_kind=model.value)
    _torch(device, k.learn.train.threads)
    r = train_files(k.sim, k.learn, list(data), out_dir or MODELS_DIR / model.value, resume=resume, device=device,
                    progress=not quiet, init=init)
    _rows(f"koop train ({k.learn.model.kind})", train_rows(r))
    for w in r["warnings"]:
        err.print(f"[yellow]warning:[/yellow] {escape(w)}", soft_wrap=True)
    _done(r, json_)


@app.command()
def evaluate(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Test episode file (repeatable).")],
    models: Annotated[Optional[str], typer.Option(
        "--models", help="Comma-separated model folders, or names of folders in runs/models "
                         "(e.g. koopman,takeishi,vbf,dmd).")] = None,
    model_dirs: Annotated[Optional[list[Path]], typer.Option("--model", "-m", help="A model folder (repeatable).")] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Results folder.")] = Path("runs/evaluate"),
    device: DeviceOpt = "cpu",
    animation: Annotated[bool, typer.Option(help="Write the predicted vs true vorticity GIF.")] = True,
    max_radius: Annotated[Optional[float], typer.Option(
        help="Clip eigenvalues of the fitted A to this modulus (default: the model's; 0: as fitted).")] = None,
    limits: Annotated[bool, typer.Option(
        "--limits", help="Also score what limits each linear model: one A fitted on its training data, the best A "
                         "in hindsight, the reconstruction alone (learn.limits).")] = False,
    train_data: Annotated[Optional[list[Path]], typer.Option(
        "--train-data", help="Training files for --limits' global A (default: the files in model.json).")] = None,
    json_: JsonOpt = False,
) -> None:
    """The paper's protocol: predict test sequences, errors per step over 32, 64, 128 steps."""
    from learn.pipeline import evaluate_files, evaluate_tables, model_folders

    k = _load(config, set_)
    folders = model_folders(models, model_dirs)
    _torch(device, k.learn.train.threads)
    r = evaluate_files(folders, list(data), out_dir, k.learn.eval if (config or set_) else None, device=device,
                       animation=animation, max_radius=max_radius, limits=limits, train_data=train_data)
    for title, columns, rows in evaluate_tables(r):
        _grid(title, columns, rows)
    err.print(f"results: {out_dir} (errors.csv, table.md, {', '.join(Path(f).name for f in r['files']['figures'])})",
              soft_wrap=True)
    for w in r["warnings"]:
        err.print(f"[yellow]warning:[/yellow] {escape(w)}", soft_wrap=True)
    _done(r, json_)


@mpc_app.callback()
def mpc(
    ctx: typer.Context,
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder (koopman, takeishi or dmd).")] = None,
    goal: Annotated[Optional[Path], typer.Option("--goal", help="Goal state file (koop sim --steady --re 45, or --base-flow).")] = None,
    start: StartOpt = DEFAULT_START,
    steps: Annotated[Optional[int], typer.Option(help="Control intervals (mpc.steps).")] = None,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/mpc/run"),
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Close the loop: every interval encode, refit A, solve the QP, apply u_0 to the running solver."""
    if ctx.invoked_subcommand is not None:
        return
    from mpc.loop import summary_rows
    from mpc.run import run_mpc
    from mpc.spread import run_spread, spread_rows
    from taichi_cfd.config import ConfigError

    if model is None or goal is None:
        raise ConfigError("koop mpc needs --model DIR and --goal FILE (e.g. koop sim --steady --re 45 --out "
                          "runs/goal/steady_re45.h5)")
    k = _load(config, set_, mpc_steps=steps)
    _init(k)
    _torch("cpu", 1)
    if starts > 1:
        r = run_spread("mpc", k.sim, starts, start, out_dir, workers=workers, scheduler=scheduler, progress=not quiet,
                       resume=resume, mc=k.control.mpc, model_dir=model, goal=goal)
        _rows(f"koop mpc --starts {starts}", spread_rows(r))
    else:
        r = run_mpc(k.sim, k.control.mpc, model, goal, start, out_dir, resume=resume, progress=not quiet)
        p = r["policy"]
        weight = "||B||^2" if p.get("scale", "step") == "step" else "B'QB"
        _rows(f"koop mpc ({p['model']}, R = {p['r']:g} {weight}, u_max {p['u_max']:g})", summary_rows(r))
    _done(r, json_)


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

    k = None
    if validate:
        k = _load(config, set_)
        _init(k)
    if law:
        _torch("cpu", 1)
    r = analyze(run, max_lag=max_lag, region=region, tie=tie, law=law, validate=validate, cfg=k and k.sim,
                pc=k and k.control.pcontrol, progress=not quiet)
    _rows(f"koop mpc analyze {run}", summary_rows(r))
    _done(r, json_)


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
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/pcontrol/run"),
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run u = clip(K v(probe) / U, +-u_max) in closed loop beside the uncontrolled run."""
    if ctx.invoked_subcommand is not None:
        return
    from mpc.config import parse_probe
    from mpc.pcontrol import law_from_mpc, pcontrol_rows, run_pcontrol
    from mpc.spread import run_spread, spread_rows

    xy = parse_probe(probe) if probe is not None else None
    if from_mpc is not None:
        law_xy, gain, lag = law_from_mpc(from_mpc, gain, lag)
        xy = xy or law_xy
    k = _load(config, set_, pcontrol_steps=steps, pcontrol_every_step=every_step or None, pcontrol_lag=lag)
    _init(k)
    pc = k.control.pcontrol
    if starts > 1:
        r = run_spread("pcontrol", k.sim, starts, start, out_dir, workers=workers, scheduler=scheduler,
                       progress=not quiet, resume=resume, pc=pc, gain=gain, probe=xy if xy is not None else pc.probe)
        _rows(f"koop pcontrol --starts {starts}", spread_rows(r))
    else:
        r = run_pcontrol(k.sim, pc, start, out_dir, gain=gain, probe=xy, resume=resume, progress=not quiet)
        _rows("koop pcontrol", pcontrol_rows(r))
    _done(r, json_)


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

    k = _load(config, set_, flow_re=re, pcontrol_steps=steps)
    _init(k)
    r = run_sweep(k.sim, k.raw, k.control.pcontrol, start, parse_range(x, "x"), parse_range(gain, "gain"), out_dir,
                  scheduler=scheduler, workers=workers, progress=not quiet, log=_log)
    _rows("koop pcontrol sweep", summary_rows(r))
    _done(r, json_)


@app.command()
def demo(
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Run folder.")] = Path("runs/demo"),
    validate_cells: Annotated[int, typer.Option(help="Resolution of the quick DFG 2D-1 check.")] = 20,
    windows: Annotated[int, typer.Option(help="Independent (frame-disjoint) test windows per horizon and signal "
                                                "kind; sizes the test episodes.")] = 10,
    campaign_scale: Annotated[float, typer.Option(help="Fraction of the config's campaign snapshots the demo simulates.")] = 0.5,
    control_steps: Annotated[int, typer.Option(help="Intervals of each MPC and P-control run.")] = 400,
    dmd_r: Annotated[float, typer.Option(help="MPC input weight r for the DMD model (Deep Koopman: the config's mpc.r).")] = 300.0,
    starts: Annotated[int, typer.Option(min=1, help="Start phases of both MPCs and the P-law at d*.")] = 2,
    unforced_epochs: Annotated[Optional[int], typer.Option(help="Epochs of the unforced Deep Koopman model (the "
                                                                 "forced one: train.epochs) [default: 3].")] = None,
    baseline_updates: Annotated[Optional[int], typer.Option(help="Optimizer updates of Takeishi and the Deep VBF, "
                                                                  "each [default: 10].")] = None,
    baselines: Annotated[bool, typer.Option(help="Train and evaluate the paper's baselines (Takeishi, Deep VBF).")] = True,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bars.")] = False,
) -> None:
    """The whole loop: validation, data and a control campaign, training, prediction, MPC and P-control.

    Each stage is skipped when its inputs and code are unchanged; an interrupted demo resumes.
    report.md, report.html and summary.json in the run folder; the report opens with the answer.
    """
    from demo import check_options, run_demo, summary_rows

    options = {"validate_cells": validate_cells, "windows": windows, "baselines": baselines,
               "campaign_scale": campaign_scale, "control_steps": control_steps, "dmd_r": dmd_r, "starts": starts,
               **{n: v for n, v in (("unforced_epochs", unforced_epochs), ("baseline_updates", baseline_updates))
                  if v is not None}}
    check_options(**options)
    k = _load(config, set_)
    _init(k, device)
    s = run_demo(k.sim, k.learn, out_dir, control=k.control, raw=k.raw, device=device, progress=not quiet, log=_log,
                 **options)
    for line in s["answer"]:
        err.print(escape(line.replace("**", "")), soft_wrap=True)
    _rows(f"koop demo -> {out_dir}", summary_rows(s))
    err.print(f"report: {out_dir / 'report.md'} and report.html", soft_wrap=True)
    _done(s, json_)


@bench_app.command("solver")
def bench_solver(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    steps: Annotated[int, typer.Option(min=2, help="Steps per repeat of the Taichi kernels and numba on the config's "
                                       "grid (a grid with s^2 times the cells runs s^2 times fewer).")] = 400,
    numpy_steps: Annotated[int, typer.Option(min=1, help="Steps per repeat of the numpy oracle, likewise.")] = 10,
    threads: Annotated[Optional[list[int]], typer.Option("--threads", min=1, help="CPU thread counts (repeatable; default 1 and 2).")] = None,
    scale: Annotated[Optional[list[int]], typer.Option("--scale", min=1, help="Grids: cells per D times this (repeatable; default 1 and 4: the config's grid and one 16x larger).")] = None,
    repeats: Annotated[int, typer.Option(min=1, help="Repeats per implementation (best is reported).")] = 5,
    reference: Annotated[bool, typer.Option("--reference/--no-reference", help="Also time the earlier scalar-layout kernel.")] = True,
    json_: JsonOpt = False,
) -> None:
    """Time the full cylinder step beside the earlier kernel, a numba loop nest, numpy and a memory copy."""
    from benchmarks import solver as b

    r = b.bench_solver(_load(config, set_).sim, threads=tuple(threads or (1, 2)), scales=tuple(scale or (1, 4)),
                       steps=steps, numpy_steps=numpy_steps, repeats=repeats, reference=reference)
    _grid(b.title(r), b.COLUMNS, b.rows(r))
    _done(r, json_)


@bench_app.command("train")
def bench_train_cmd(
    configs: Annotated[Optional[list[Path]], typer.Option("--config", "-c", help="Configs to time (repeatable).")] = None,
    batches: Annotated[int, typer.Option(min=1, help="Timed training batches per setting (after one warm-up).")] = 2,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
) -> None:
    """Training throughput (frames/s, windows/s) for the quick and paper configs, fp32 vs bf16."""
    from benchmarks.train import bench_train, table

    _torch(device, 2)
    results = {}
    for path in configs or [QUICK, Path("configs/paper.toml")]:
        k = _load(path, None)
        results[path.stem] = bench_train(k.sim, k.learn, n_batches=batches, device=device)
    _grid("koop bench train (one training step = encode, fit A, roll out, decode, backward)", *table(results))
    _done(results, json_)


@bench_app.command("mpc")
def bench_mpc_cmd(
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder; without one, a random stable "
                                                  "32-state system.")] = None,
    run: Annotated[Optional[Path], typer.Option("--run", help="A koop mpc run folder whose QPs are replayed.")] = None,
    solves: Annotated[int, typer.Option(min=1, help="QPs in the sequence.")] = 200,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Every QP plugin on the same recorded sequence of QPs: ms per solve, iterations, deviation."""
    from benchmarks.mpc import bench_mpc, table

    k = _load(config, set_)
    _torch("cpu", 1)
    r = bench_mpc(k.control.mpc, model=model, run=run, solves=solves)
    _grid(f"koop bench mpc: {r['solves']} QPs of {r['horizon']} inputs ({r['source']})", *table(r))
    _done(r, json_)


@bench_app.command("campaign")
def bench_campaign_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = QUICK,
    episodes: Annotated[int, typer.Option(min=1, help="N, the episodes of the timed campaigns.")] = 4,
    snapshots: Annotated[int, typer.Option(min=1, help="Snapshots per episode.")] = 40,
    workers: Annotated[int, typer.Option(min=1, help="Dask workers of the parallel run (1 solver thread each).")] = 2,
    initial: Annotated[Optional[Path], typer.Option(help="Start every episode from this file's final state "
                                                    "(default: the config's warm-up).")] = None,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Wall time of N episodes as one Dask campaign (serial and parallel) against N x one episode."""
    from benchmarks.campaign import bench_campaign, table

    k = _load(config, set_)
    r = bench_campaign(str(config), episodes, snapshots, k.sim.solver.threads, workers,
                       None if initial is None else str(initial), tuple(set_ or ()))
    _grid(f"koop bench campaign: {episodes} episodes of {snapshots} snapshots ({config})",
          *table(r, episodes, snapshots, workers))
    _done(r, json_)


@bench_app.command("env")
def bench_env_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = QUICK,
    steps: Annotated[int, typer.Option(min=1, help="Environment steps timed (after reset).")] = 100,
    obs: Annotated[str, typer.Option(help="Observation: probes, forces or snapshot.")] = "probes",
    json_: JsonOpt = False,
) -> None:
    """Gymnasium environment steps per second, and the fraction of the time spent in the solver."""
    from taichi_cfd.config import ConfigError

    try:
        from benchmarks.env import bench_env, table
    except ImportError:
        raise ConfigError('the environment needs gymnasium: pip install -e ".[rl]"') from None
    r = bench_env(str(config), steps=steps, obs=obs)
    _grid(f"koop bench env ({config}, obs = {obs})", *table(r))
    _done(r, json_)


if __name__ == "__main__":
    app()
