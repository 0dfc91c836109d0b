"""The ``koop`` command line: parse, load the config once, call one library function, print its rows.

Every check on a value lives in the library (or in Typer's own ``min=`` where it is purely an
argument's range), so Python callers get the same refusals; each package builds the rows of its
own results (``summary_rows`` and friends) and ``koop.console`` only draws them. ``koop mpc`` and
``koop pcontrol`` live in ``koop/control_cli.py``, ``koop bench`` in ``koop/benchmarks/cli.py``.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from koop.benchmarks.cli import bench_app
from koop.control_cli import mpc_app, pcontrol_app
from koop.console import (QUICK, ConfigOpt, DeviceOpt, JsonOpt, KoopGroup, QuietOpt, RecipeOpt, ResumeOpt,
                          SchedulerOpt, SetOpt, WorkersOpt, done, err, grid, init, init_torch, load, log, out,
                          recipe_params, rows, warn)

# Each command imports its library inside its body: `koop --help` and a refused option start
# without Taichi, torch or matplotlib.

app = typer.Typer(cls=KoopGroup, add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
                  help="Simulate, learn and control unsteady cylinder flow (Morton et al. 2018).")
app.add_typer(bench_app, name="bench")
app.add_typer(mpc_app, name="mpc")
app.add_typer(pcontrol_app, name="pcontrol")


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

    project = load(config, set_)
    check_output_folder(out_dir)
    init(project)
    r = v.run_case(case.value, cells_per_d, u_lattice, project.sim, tuple(set_ or ()), progress=not quiet)
    r["figure"] = str(v.plot(r, out_dir / f"{case.value}.png"))
    rows(f"koop validate {case.value} ({r['cells_per_d']} cells per D)", v.summary_rows(r))
    err.print(f"figure: {r['figure']}")
    done(r, json_)


@app.command()
def sim(
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Episode file (HDF5).")] = Path("runs/sim/episode.h5"),
    re: Annotated[Optional[float], typer.Option("--re", help="Reynolds number (flow.re).")] = None,
    snapshots: Annotated[Optional[int], typer.Option(help="Snapshots to record (sim.snapshots).")] = None,
    resume: ResumeOpt = False,
    steady: Annotated[bool, typer.Option("--steady", help="Run to a steady state (the goal state at Re 45).")] = False,
    base_flow: Annotated[bool, typer.Option("--base-flow", help="The unstable base flow by selective frequency damping.")] = False,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Simulate one episode (or a goal state) and write it as an HDF5 data file."""
    from taichi_cfd.episode import run_episode, run_steady, summary_rows

    project = load(config, set_, flow_re=re, sim_snapshots=snapshots)
    init(project)
    if steady or base_flow:
        r = run_steady(project.sim, out_path, sfd=base_flow, progress=not quiet)
    else:
        r = run_episode(project.sim, out_path, resume=resume, progress=not quiet)
    rows(f"koop sim (Re {project.sim.flow.re:g})", summary_rows(r, project.sim))
    done(r, json_)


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
    from taichi_cfd.campaign import COLUMNS, expand, run_campaign

    project = load(config, set_)
    m = run_campaign(project.sim, expand(project.campaign), out_dir, scheduler=scheduler, workers=workers, progress=not quiet,
                     log=log)
    grid(f"koop campaign -> {out_dir}", COLUMNS, m.rows())
    done(m, json_)
    failed = m.unfinished()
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
    grid(f"koop show {path}", ("field", "value"), r["rows"], out)
    for label, key in (("figure", "figure"), ("residual history", "residual"), ("animation", "animation"),
                       ("ParaView index", "xdmf")):
        if r.get(key):
            out.print(f"{label}: {r[key]}")


class ModelKind(str, Enum):
    koopman = "koopman"
    takeishi = "takeishi"
    vbf = "vbf"
    dmd = "dmd"
    hdmd = "hdmd"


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

    project = load(config, set_, model_kind=model.value)
    init_torch(device, project.learn.train.threads)
    r = train_files(project.sim, project.learn, list(data), out_dir or MODELS_DIR / model.value, resume=resume, device=device,
                    progress=not quiet, init=init)
    rows(f"koop train ({project.learn.model.kind})", train_rows(r))
    warn(r.warnings)
    done(r, json_)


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

    project = load(config, set_)
    folders = model_folders(models, model_dirs)
    init_torch(device, project.learn.train.threads)
    r = evaluate_files(folders, list(data), out_dir, project.learn.eval if (config or set_) else None, device=device,
                       animation=animation, max_radius=max_radius, limits=limits, train_data=train_data)
    for title, columns, table in evaluate_tables(r):
        grid(title, columns, table)
    err.print(f"results: {out_dir} (errors.csv, table.md, {', '.join(Path(f).name for f in r.files['figures'])})",
              soft_wrap=True)
    warn(r.warnings)
    done(r, json_)




@app.command()
def demo(
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Run folder.")] = Path("runs/demo"),
    validate_cells: Annotated[int, typer.Option(help="Resolution of the quick DFG 2D-1 check.")] = 20,
    windows: Annotated[int, typer.Option(help="Independent (frame-disjoint) test windows per horizon and signal "
                                                "kind; sizes the test episodes.")] = 10,
    campaign_scale: Annotated[float, typer.Option(help="Fraction of the config's campaign snapshots the demo simulates.")] = 1.0,
    control_steps: Annotated[int, typer.Option(help="Intervals of each MPC and P-control run.")] = 400,
    dmd_r: Annotated[Optional[float], typer.Option(help="MPC input weight r for the DMD model [default: the config's mpc.r].")] = None,
    starts: Annotated[int, typer.Option(min=1, help="Start phases of both MPCs and the P-law at d* (spread over half a period).")] = 3,
    unforced_epochs: Annotated[Optional[int], typer.Option(help="Epochs of the unforced Deep Koopman model (the "
                                                                 "forced one: train.epochs) [default: 3].")] = None,
    baselines: Annotated[bool, typer.Option(help="Also train and evaluate the paper's baselines (Takeishi, Deep VBF), "
                                                 "each to Deep Koopman's count of optimizer updates on the same data "
                                                 "(each about as long as Deep Koopman's own training).")] = False,
    goal: Annotated[str, typer.Option(help="The MPC's goal: re45 (the Re 45 steady state, the paper's) or base (the "
                                           "unstable base flow at the config's Re, by selective frequency damping).")] = "re45",
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bars.")] = False,
) -> None:
    """The whole loop: validation, data and a control campaign, training, prediction, MPC and P-control.

    Each stage is skipped when its inputs and code are unchanged; an interrupted demo resumes.
    report.md, report.html and summary.json in the run folder; the report opens with the answer.
    """
    from koop.demo import run_demo
    from koop.report import summary_rows

    project = load(config, set_)
    init(project, device)
    s = run_demo(project.sim, project.learn, out_dir, control=project.control, campaign=project.campaign, device=device, progress=not quiet, log=log,
                 validate_cells=validate_cells, windows=windows, baselines=baselines, campaign_scale=campaign_scale,
                 control_steps=control_steps, dmd_r=dmd_r, starts=starts, goal=goal,
                 **({"unforced_epochs": unforced_epochs} if unforced_epochs is not None else {}))
    for line in s["answer"]:
        log(line.replace("**", ""))
    rows(f"koop demo -> {out_dir}", summary_rows(s))
    err.print(f"report: {out_dir / 'report.md'} and report.html", soft_wrap=True)
    done(s, json_)


def _floats(text: str, name: str) -> tuple[float, ...]:
    from mpc.sweep import parse_range

    return tuple(float(v) for v in parse_range(text, name))


@app.command()
def study(
    ctx: typer.Context,
    recipe: RecipeOpt = None,
    configs: Annotated[str, typer.Option(help="Comma list of config files, one per Reynolds number.")] =
        "configs/re60.toml,configs/re80.toml,configs/re100.toml",
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Study folder (one demo folder per Re inside).")] = Path("runs/study"),
    goal: Annotated[str, typer.Option(help="The MPC's goal at each Re: re45 or base (the base flow at that Re).")] = "base",
    starts: Annotated[int, typer.Option(min=1, help="Start phases of every controller.")] = 3,
    control_steps: Annotated[int, typer.Option(min=1, help="Intervals of each closed loop.")] = 400,
    sweep_x: Annotated[str, typer.Option(help="Sensor x / D of the P-law map (a:b:step or a list).")] = "1.32,2.14,3,3.78",
    sweep_gain: Annotated[str, typer.Option(help="Gains K of the P-law map.")] = "0.2,0.4,0.8,1.6",
    sweep_steps: Annotated[int, typer.Option(min=1, help="Intervals of each map case.")] = 300,
    seeds: Annotated[int, typer.Option(min=1, help="Training seeds of the forced Deep Koopman model at --seed-re.")] = 1,
    seed_re: Annotated[str, typer.Option(help="Reynolds numbers that get the extra seeds.")] = "60,100",
    lever_re: Annotated[str, typer.Option(help="Reynolds numbers that get the levers' rows (--expert-epochs, "
                                               "--aggregate-rounds); '' : every Re.")] = "",
    resolution: Annotated[str, typer.Option(help="Cells per D of the resolution check at the highest Re ('' for none).")] = "30",
    resolution_t: Annotated[float, typer.Option(help="D/U of each resolution run.")] = 200.0,
    expert_epochs: Annotated[int, typer.Option(min=0, help="Epochs of fine-tuning the forced Deep Koopman model with "
                                                           "the best P-law's runs in its data (0: no such row).")] = 0,
    aggregate_rounds: Annotated[int, typer.Option(min=0, help="Rounds of data aggregation in closed loop (MPC, add its "
                                                              "episode, fine-tune one epoch); 0: no such row.")] = 0,
    aggregate_lr: Annotated[str, typer.Option(help="Learning rates of the aggregation's fine-tune, each a branch of "
                                                   "rounds, the best picked per seed ('' : train.lr).")] = "",
    aggregate_model: Annotated[str, typer.Option(help="The model the aggregation's rounds start from: koopman (each "
                                                      "seed's, fine-tuned) or hdmd (DMD on time delays, refitted).")] = "koopman",
    aggregate_goals: Annotated[str, typer.Option(help="Goals of the aggregation rounds' MPC runs, each a branch of rounds "
                                                      "(re45, base; '' : --goal); the picked round runs with --goal.")] = "",
    aggregate_mpc: Annotated[str, typer.Option(help="The MPC the aggregation's picked round runs with from every "
                                                    "phase: config (the config's) or rounds (the plain MPC of its "
                                                    "rounds).")] = "config",
    aggregate_expert: Annotated[bool, typer.Option(help="The aggregation rounds' data also hold the best P-law's "
                                                        "runs (a row of its own).")] = False,
    aggregate_weight: Annotated[int, typer.Option(min=1, max=100, help="Times each round's MPC episode stands in "
                                                                     "the rounds' data (1: once).")] = 1,
    bound: Annotated[Optional[float], typer.Option(help="A second, labelled table with every controller within "
                                                         "|u| <= BOUND (the map again, the MPC rows' models); "
                                                         "the first keeps the config's bound.")] = None,
    validate_cells: Annotated[int, typer.Option(help="Resolution of each demo's DFG 2D-1 check.")] = 20,
    windows: Annotated[int, typer.Option(help="Independent test windows of each demo.")] = 10,
    campaign_scale: Annotated[float, typer.Option(help="Fraction of the campaign each demo simulates.")] = 1.0,
    unforced_epochs: Annotated[int, typer.Option(min=1, help="Epochs of each demo's unforced Deep Koopman model.")] = 3,
    baselines: Annotated[bool, typer.Option(help="Each demo also trains and evaluates the paper's baselines "
                                                 "(Takeishi, Deep VBF), each to Deep Koopman's update count.")] = False,
    baselines_re: Annotated[str, typer.Option(help="With --baselines, the Reynolds numbers whose demo trains them; "
                                                   "'' : every Re.")] = "",
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bars.")] = False,
) -> None:
    """Control past the paper: the demo at each config's Reynolds number, the best P-law of a sensor x gain
    map, extra training seeds, one table and a figure of residual ratio against Re (study.md, summary.json).
    The recipe of docs/control.md's study at Re 60, 80 and 100: koop study --recipe configs/study.toml."""
    if recipe is not None:  # the file's options, then this command line's
        return study(ctx, **recipe_params(ctx, recipe, "study"))
    from koop.study import run_study, summary_rows

    named = [(p.strip(), load(Path(p.strip()), set_)) for p in configs.split(",") if p.strip()]
    if named:
        init(named[0][1])
    s = run_study(named, out_dir, log=log, progress=not quiet, sweep_x=_floats(sweep_x, "sweep-x"),
                  sweep_gain=_floats(sweep_gain, "sweep-gain"), sweep_steps=sweep_steps, seeds=seeds,
                  seed_re=_floats(seed_re, "seed-re"), resolution_t=resolution_t,
                  lever_re=_floats(lever_re, "lever-re") if lever_re.strip() else (),
                  baselines_re=_floats(baselines_re, "baselines-re") if baselines_re.strip() else (),
                  expert_epochs=expert_epochs, aggregate_rounds=aggregate_rounds,
                  aggregate_lr=_floats(aggregate_lr, "aggregate-lr") if aggregate_lr.strip() else (),
                  aggregate_model=aggregate_model,
                  aggregate_goals=tuple(g.strip() for g in aggregate_goals.split(",") if g.strip()), bound=bound,
                  aggregate_expert=aggregate_expert, aggregate_mpc=aggregate_mpc, aggregate_weight=aggregate_weight,
                  resolution=tuple(int(c) for c in _floats(resolution, "resolution")) if resolution.strip() else (),
                  demo={"goal": goal, "starts": starts, "control_steps": control_steps, "validate_cells": validate_cells,
                        "windows": windows, "campaign_scale": campaign_scale, "unforced_epochs": unforced_epochs,
                        "baselines": baselines})
    rows(f"koop study -> {out_dir}", summary_rows(s))
    done(s, json_)


if __name__ == "__main__":
    app()
