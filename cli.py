"""The ``koop`` command line: parse, load the config once, call one library function, print its rows.

Every check on a value lives in the library (or in Typer's own ``min=`` where it is purely an
argument's range), so Python callers get the same refusals; each package builds the rows of its
own results (``summary_rows`` and friends) and ``koop.console`` only draws them. ``koop mpc`` and
``koop pcontrol`` live in ``koop/control_cli.py``, ``koop bench`` in ``koop/benchmarks/cli.py``.
"""

from __future__ import annotations

from dataclasses import replace
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from koop.benchmarks.cli import bench_app
from koop.control_cli import lqg, mpc_app, pcontrol_app
from koop.console import (QUICK, ConfigOpt, DeviceOpt, JsonOpt, KoopGroup, QuietOpt, ResumeOpt,
                          SchedulerOpt, SetOpt, WorkersOpt, done, err, grid, init, init_torch, load, log, out,
                          rows, warn)

# Each command imports its library inside its body: `koop --help` and a refused option start
# without Taichi, torch or matplotlib.

app = typer.Typer(cls=KoopGroup, add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
                  help="Simulate, learn and control unsteady cylinder flow (Morton et al. 2018).")
app.add_typer(bench_app, name="bench")
app.add_typer(mpc_app, name="mpc")
app.add_typer(pcontrol_app, name="pcontrol")
app.command("lqg")(lqg)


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
    near_base: Annotated[Optional[Path], typer.Option("--near-base", help="An identification episode from this base "
                                                      "flow file, small inputs (a chirp of |u| 0.02 unless --set).")] = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Simulate one episode (or a goal state) and write it as an HDF5 data file."""
    from taichi_cfd.episode import near_base as near_base_config, run_episode, run_steady, summary_rows

    project = load(config, set_, flow_re=re, sim_snapshots=snapshots)
    init(project)
    if near_base is not None:
        given = {x.split("=")[0].strip() for x in set_ or ()}
        amp = None if "forcing.amplitude" in given else 0.02
        project = replace(project, sim=near_base_config(project.sim, near_base, project.sim.forcing.amplitude
                                                        if amp is None else amp))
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


@app.command()
def study(
    recipe: Annotated[Optional[Path], typer.Option(help="TOML file with one \\[study] table: the options and every "
                                                        "lever.")] = None,
    configs: Annotated[Optional[str], typer.Option(help="Config files, one per Re, comma-separated.")] = None,
    set_: SetOpt = None,
    out_dir: Annotated[Optional[Path], typer.Option("--out", help="The study's folder.")] = None,
    starts: Annotated[Optional[int], typer.Option(min=1, help="Start phases of every controller.")] = None,
    control_steps: Annotated[Optional[int], typer.Option(min=1, help="Intervals of each closed loop (or "
                                                                      "--steps).")] = None,
    steps: Annotated[Optional[int], typer.Option(min=1, hidden=True, help="--control-steps.")] = None,
    seeds: Annotated[Optional[int], typer.Option(min=1, help="Training seeds at seed_re.")] = None,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bars.")] = False,
) -> None:
    r"""Control past the paper: the demo at each config's Reynolds number, the best P-law of a sensor x gain map,
    extra training seeds, one table and a figure of residual ratio against Re (study.md, summary.json).

    Every lever is a field of the recipe file's \[study] section: the P-law
    map, the seeds' Re, data aggregation, the LQG baseline, the input bound, the resolution
    check, each demo's budget (docs/control.md; each field's line in
    koop/study_config.py). An option given here wins over the recipe's value;
    --set entries come after the recipe's set. Given in neither: the configs
    re60, re80 and re100 in configs/, --out runs/study, 3 starts, 400 steps,
    1 seed.

    Re 60, 80 and 100 as in the docs: koop study --recipe configs/study.toml
    """
    from koop.study import run_study, summary_rows
    from koop.study_config import StudyConfig, read_recipe

    c = StudyConfig.from_table(read_recipe(recipe) if recipe is not None else {}, recipe, set=set_,
                               out=out_dir and str(out_dir),
                               configs=configs and [p.strip() for p in configs.split(",") if p.strip()],
                               starts=starts, control_steps=control_steps or steps, seeds=seeds)
    named = [(p, load(Path(p), list(c.set))) for p in c.configs]
    init(named[0][1])
    s = run_study(named, Path(c.out), log=log, progress=not quiet, **c.study_options())
    rows(f"koop study -> {c.out}", summary_rows(s))
    done(s, json_)


if __name__ == "__main__":
    app()
