"""The ``koop`` command line: parse, load the config, call one function per command."""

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
        from taichi_cfd.errors import KoopError

        try:
            return super().invoke(ctx)
        except KoopError as e:
            from taichi_cfd.config import ConfigError

            prefix = "config error: " if isinstance(e, ConfigError) else ""
            err.print(f"[red]{prefix}{escape(str(e))}[/red]", soft_wrap=True)
            raise typer.Exit(e.exit_code)
        except KeyboardInterrupt:
            err.print("[yellow]interrupted:[/yellow] what was done is kept (episode files marked truncated, "
                      "the last checkpoint); continue with --resume", soft_wrap=True)
            raise typer.Exit(130)


def _refuse(message: str, code: int = 2):
    """Refuse a command-line argument (exit 2) before any work starts."""
    from taichi_cfd.config import ConfigError

    e = ConfigError(message)
    e.exit_code = code
    raise e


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

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML config (default: built-in defaults).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a field: section.field=value (repeatable).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object as the last stdout line.")]


class Case(str, Enum):
    dfg1 = "dfg1"
    dfg2 = "dfg2"
    shedding = "shedding"


def _config(path: Optional[Path], sets: Optional[list[str]], extra: tuple[str, ...] = ()):
    return _configs(path, sets, extra)[0]


def _configs(path: Optional[Path], sets: Optional[list[str]], extra: tuple[str, ...] = ()):
    """The flow config and the learning config from one TOML file (each section validated)."""
    from learn.config import SECTIONS as LEARN_SECTIONS
    from learn.config import LearnConfig
    from taichi_cfd.config import OTHER_SECTIONS, SECTIONS, Config, ConfigError, load_raw

    raw = load_raw(path, [*extra, *(sets or [])])
    unknown = set(raw) - set(SECTIONS) - set(OTHER_SECTIONS)
    if unknown:
        raise ConfigError(f"unknown config section(s) {sorted(unknown)}; known: "
                          f"{sorted(set(SECTIONS) | set(LEARN_SECTIONS))}")
    sim_cfg = Config.from_dict({k: v for k, v in raw.items() if k in SECTIONS})
    learn_cfg = LearnConfig.from_dict({k: v for k, v in raw.items() if k in LEARN_SECTIONS})
    return sim_cfg, learn_cfg


def _control_config(path: Optional[Path], sets: Optional[list[str]], extra: tuple[str, ...] = ()):
    """The [mpc] and [pcontrol] sections of the same TOML file."""
    from mpc.config import SECTIONS as CONTROL_SECTIONS
    from mpc.config import ControlConfig
    from taichi_cfd.config import load_raw

    raw = load_raw(path, [*extra, *(sets or [])])
    return ControlConfig.from_dict({k: v for k, v in raw.items() if k in CONTROL_SECTIONS})


def _init(cfg) -> None:
    from taichi_cfd.runtime import init_taichi

    init_taichi(cfg.solver.arch, cfg.solver.threads, cfg.solver.precision)


def _finite(x):
    """JSON has no NaN or Infinity: those become null, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _emit_json(obj: dict) -> None:
    clean = {k: v for k, v in obj.items() if not k.startswith("_")}
    print(json.dumps(_finite(json.loads(json.dumps(clean, default=float))), allow_nan=False))


def _band(value: float, ref: tuple[float, float] | None) -> str:
    if ref is None or value is None or not math.isfinite(value):
        return ""
    return "[green]pass[/green]" if ref[0] <= value <= ref[1] else "[red]outside[/red]"


def _table(title: str, rows: list[tuple[str, float, tuple[float, float] | None, str]]) -> Table:
    t = Table(title=title)
    for c in ("quantity", "koop", "reference", "source", ""):
        t.add_column(c)
    for name, value, ref, source in rows:
        t.add_row(name, f"{value:.5g}" if isinstance(value, float) else str(value),
                  f"[{ref[0]:.5g}, {ref[1]:.5g}]" if ref else "", source, _band(value, ref))
    return t


@app.command()
def validate(
    case: Annotated[Case, typer.Argument(help="dfg1 (Re 20), dfg2 (Re 100) or shedding (unconfined Re 45-50).")],
    cells_per_d: Annotated[Optional[int], typer.Option(help="Resolution (default: 40 for DFG, the config's for shedding).")] = None,
    u_lattice: Annotated[float, typer.Option(help="Lattice inflow speed for the DFG cases.")] = 0.05,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the figure.")] = Path("runs/validate"),
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Run a validation case against published numbers; print a table, write a figure."""
    from taichi_cfd import validate as v
    from taichi_cfd.resources import check_output_folder

    cfg = _config(config, set_)
    if not (math.isfinite(u_lattice) and 0 < u_lattice <= 0.2):
        _refuse(f"--u-lattice {u_lattice}: the lattice inflow speed must lie in (0, 0.2]; 0.05 is usual for DFG")
    if cells_per_d is not None and cells_per_d < 8:
        _refuse(f"--cells-per-d {cells_per_d} is too coarse to resolve the cylinder: use at least 8 "
                "(a multiple of 10 for the DFG channel, 20 or more for quantitative results)")
    check_output_folder(out_dir)
    _init(cfg)
    if case == Case.dfg1:
        r = v.dfg1(cells_per_d or 40, u_lattice, progress=not quiet, extra=tuple(set_ or ()))
        rows = [("C_D", r["cd"], v.DFG1_REF["cd"], "Schafer & Turek 1996"),
                ("C_L", r["cl"], v.DFG1_REF["cl"], "Schafer & Turek 1996"),
                ("dp [Pa]", r["dp"], v.DFG1_REF["dp"], "Schafer & Turek 1996"),
                ("steady by t [D/U]", r["t_end"], None, "converged" if r["converged"] else "NOT converged")]
    elif case == Case.dfg2:
        r = v.dfg2(cells_per_d or 40, u_lattice, progress=not quiet, extra=tuple(set_ or ()))
        rows = [("St", r["st"], v.DFG2_REF["st"], "Schafer & Turek 1996"),
                ("C_D,max", r["cd_max"], v.DFG2_REF["cd_max"], "Schafer & Turek 1996"),
                ("C_L,max", r["cl_max"], v.DFG2_REF["cl_max"], "Schafer & Turek 1996"),
                ("C_D,max raw", r["cd_max_raw"], None, "with acoustic noise"),
                ("C_L,max raw", r["cl_max_raw"], None, "with acoustic noise")]
    else:
        r = v.shedding(cells_per_d=cells_per_d, config=cfg, progress=not quiet)
        rows = [("St (Re 50)", r["st"], None, "measured"),
                ("St blockage-corrected", r["st_corrected"], v.SHEDDING_REF["st"], "Williamson 1996 +-5 %"),
                ("St Williamson at Re_eff", r["st_williamson"], None, f"Re_eff = {r['re_effective']:.2f}"),
                ("C_D mean", r["cd"], None, f"corrected {r['cd_corrected']:.3f}"),
                ("C_L amplitude", r["cl_amplitude"], None, ""),
                ("Re_c", r["re_c"], None, f"effective {r['re_c_effective']:.2f}"),
                ("Re_c effective", r["re_c_effective"], v.SHEDDING_REF["re_c"], "Jackson 1987; Provansal 1987")]
        rows += [(f"sigma (Re {re})", run["sigma"], None, "growth rate U/D") for re, run in r["runs"].items()]
    fig = v.plot(r, out_dir / f"{case.value}.png")
    rows.append(("wall time [s]", r["wall_s"], None, ""))
    err.print(_table(f"koop validate {case.value} ({r['cells_per_d']} cells per D)", rows))
    err.print(f"figure: {fig}")
    r["figure"] = str(fig)
    if json_:
        _emit_json(r)


@bench_app.command("solver")
def bench_solver(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    steps: Annotated[int, typer.Option(help="Steps per repeat of the Taichi kernels and numba on the config's grid "
                                       "(a grid with s^2 times the cells runs s^2 times fewer).")] = 400,
    numpy_steps: Annotated[int, typer.Option(help="Steps per repeat of the numpy oracle, likewise.")] = 10,
    threads: Annotated[Optional[list[int]], typer.Option("--threads", min=1, help="CPU thread counts (repeatable; default 1 and 2).")] = None,
    scale: Annotated[Optional[list[int]], typer.Option("--scale", min=1, help="Grids: cells per D times this (repeatable; default 1 and 4: the config's grid and one 16x larger).")] = None,
    repeats: Annotated[int, typer.Option(min=1, help="Repeats per implementation (best is reported).")] = 5,
    reference: Annotated[bool, typer.Option("--reference/--no-reference", help="Also time the earlier scalar-layout kernel.")] = True,
    json_: JsonOpt = False,
) -> None:
    """Time the full cylinder step beside the earlier kernel, a numba loop nest, numpy and a memory copy."""
    from benchmarks.solver import bench_solver as run
    from benchmarks.solver import rows

    if steps < 2 or numpy_steps < 1:
        _refuse(f"--steps {steps} and --numpy-steps {numpy_steps}: need --steps >= 2 and --numpy-steps >= 1")
    cfg = _config(config, set_)
    r = run(cfg, threads=tuple(threads or (1, 2)), scales=tuple(scale or (1, 4)), steps=steps,
            numpy_steps=numpy_steps, repeats=repeats, reference=reference)
    t = Table(title=f"koop bench solver: {r['precision']}, {r['collision']}, {r['arch']}, lanes {r['lanes']}, "
                    f"best of {r['repeats']}")
    for c in ("grid", "threads", "implementation", "throughput", "Taichi against it"):
        t.add_column(c)
    for row in rows(r):
        t.add_row(*row)
    err.print(t)
    if json_:
        _emit_json(r)


@app.command()
def sim(
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Episode file (HDF5).")] = Path("runs/sim/episode.h5"),
    re: Annotated[Optional[float], typer.Option("--re", help="Reynolds number (flow.re).")] = None,
    snapshots: Annotated[Optional[int], typer.Option(help="Snapshots to record (sim.snapshots).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    steady: Annotated[bool, typer.Option("--steady", help="Run to a steady state (the goal state at Re 45).")] = False,
    base_flow: Annotated[bool, typer.Option("--base-flow", help="The unstable base flow by selective frequency damping.")] = False,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Simulate one episode (or a goal state) and write it as an HDF5 data file."""
    from taichi_cfd.episode import run_episode, run_steady

    extra = tuple(x for x in (f"flow.re={re}" if re is not None else "",
                              f"sim.snapshots={snapshots}" if snapshots is not None else "") if x)
    cfg = _config(config, set_, extra)
    _init(cfg)
    if steady or base_flow:
        r = run_steady(cfg, out_path, sfd=base_flow, progress=not quiet)
        rows = [("file", r["path"], None, f"{r['file_mb']:.2f} MB"), ("kind", r["kind"], None, ""),
                ("converged", str(r["converged"]), None, f"tol {cfg.sim.steady_tol:g} at t = {r['t']:.0f} D/U"),
                ("residual x", r["residual_last"][0], None, ""), ("residual y", r["residual_last"][1], None, ""),
                ("C_D", r["cd"], None, ""), ("C_L", r["cl"], None, ""),
                ("asymmetry", r["asymmetry"], None, "max |u(y) - u(-y)|, |v(y) + v(-y)| / U")]
    else:
        r = run_episode(cfg, out_path, resume=resume, progress=not quiet)
        rows = [("file", r["path"], None, f"{r['file_mb']:.1f} MB"), ("snapshots", r["snapshots"], None, ""),
                ("warm-up", r["warmup_t"], None, "developed" if r["developed"] else "NOT developed (warmup_max)"),
                ("St (recorded)", r["st"], None, f"forcing {cfg.forcing.kind}"),
                ("C_D mean", r["cd_mean"], None, ""), ("C_L amplitude", r["cl_amplitude"], None, ""),
                ("input range", f"{r['u_min']:+.2f} .. {r['u_max']:+.2f}", None, f"|u| <= {cfg.forcing.u_max}"),
                ("residual (last)", max(r["residual_last"]), None, "")]
    rows.append(("wall time [s]", r["wall_s"], None, ""))
    err.print(_table(f"koop sim (Re {cfg.flow.re:g})", rows))
    if json_:
        _emit_json(r)


@app.command()
def campaign(
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for the episode files and manifest.json.")] = Path("runs/campaign"),
    scheduler: Annotated[Optional[str], typer.Option(help="Address of a running Dask scheduler (default: a LocalCluster).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="LocalCluster workers (default: cores / solver.threads).")] = None,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Run a campaign of episodes as Dask tasks; one episode file each plus manifest.json (resumable)."""
    from taichi_cfd.campaign import expand, run_campaign
    from taichi_cfd.config import load_raw

    if workers is not None and workers < 1:
        _refuse(f"--workers {workers} must be >= 1")

    raw = load_raw(config, set_ or [])
    specs = expand(raw.get("campaign", {}))
    m = run_campaign(raw, specs, out_dir, scheduler=scheduler, workers=workers, progress=not quiet,
                     log=lambda msg: err.print(escape(msg), soft_wrap=True))
    t = Table(title=f"koop campaign -> {out_dir}")
    for c in ("episode", "status", "snapshots", "wall s", "resumed"):
        t.add_column(c)
    for e in m["episodes"].values():
        t.add_row(e["name"], e["status"], str(e.get("snapshots", "")), f"{e.get('wall_s', 0):.0f}",
                  str(e.get("resumed", "")))
    err.print(t)
    failed = [e["name"] for e in m["episodes"].values() if e["status"] != "done"]
    if json_:
        _emit_json(m)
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
    from taichi_cfd.datafile import open_episode
    from taichi_cfd.resources import check_output_folder
    from taichi_cfd.show import channels_figure, residual_figure, summary_rows, vorticity_gif

    ep = open_episode(path)
    with ep:
        t = Table(title=f"koop show {path}")
        t.add_column("field")
        t.add_column("value")
        for k, v in summary_rows(ep):
            t.add_row(k, escape(v))
        out.print(t)
        folder = check_output_folder(out_dir or path.parent)
        n = ep.snapshots.shape[0]
        if not 0 <= index < n:
            _refuse(f"--index {index} is outside 0..{n - 1} (the file has {n} snapshots)")
        folder.mkdir(parents=True, exist_ok=True)
        fig = channels_figure(ep, index, folder / f"{path.stem}_channels.png")
        out.print(f"figure: {fig}")
        res = residual_figure(ep, folder / f"{path.stem}_residual.png")
        if res is not None:
            out.print(f"residual history: {res}")
        if gif and n > 1:
            out.print(f"animation: {vorticity_gif(ep, folder / f'{path.stem}_vorticity.gif')}")
    if xdmf:
        from taichi_cfd.xdmf import write_xdmf

        out.print(f"ParaView index: {write_xdmf(path)}")


class ModelKind(str, Enum):
    koopman = "koopman"
    takeishi = "takeishi"
    vbf = "vbf"
    dmd = "dmd"


MODELS_DIR = Path("runs/models")  # koop train's default parent folder: runs/models/<kind>


DeviceOpt = Annotated[str, typer.Option("--device", help="torch device: cpu, cuda, ...")]


def _torch_setup(device: str, threads: int) -> None:
    from learn.runtime import configure_torch

    configure_torch(device, threads)


@app.command()
def train(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Episode file from koop sim (repeatable).")],
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Optional[Path], typer.Option("--out", "-o", help="Model folder (default: runs/models/<model>).")] = None,
    model: Annotated[ModelKind, typer.Option("--model", help="Dynamics model (model.kind).")] = ModelKind.koopman,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the folder's checkpoint.pt.")] = False,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start from this model folder's weights.")] = None,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Train a dynamics model on episode files; writes the model folder and a loss curve."""
    from learn.pipeline import train_files

    sim_cfg, learn_cfg = _configs(config, set_, (f"model.kind='{model.value}'",))
    out_dir = out_dir or MODELS_DIR / model.value
    _torch_setup(device, learn_cfg.train.threads)
    r = train_files(sim_cfg, learn_cfg, list(data), out_dir, resume=resume, device=device, progress=not quiet,
                    init=init)
    w = r["windows"]
    rows = [("model", r["model"], None, r["out"]), ("epochs", r["epochs"], None, f"best {r['best_epoch']}"),
            ("windows train / val / test", f"{w['train']} / {w['val']} / {w['test']}", None, ""),
            ("training loss", r["train_loss"], None, "last epoch"), ("validation loss", r["val_loss"], None, "best"),
            ("loss curve", r["figure"], None, ""), ("wall time [s]", r["wall_s"], None, "")]
    err.print(_table(f"koop train ({learn_cfg.model.kind})", rows))
    for w in r["warnings"]:
        err.print(f"[yellow]warning:[/yellow] {escape(w)}", soft_wrap=True)
    if json_:
        _emit_json(r)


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
    from learn.evaluate import ci_text
    from learn.pipeline import evaluate_files

    if max_radius is not None and not (math.isfinite(max_radius) and max_radius >= 0):
        _refuse(f"--max-radius {max_radius}: give a finite eigenvalue modulus >= 0 (0: A as fitted, 1: clip to the "
                "unit circle)")
    learn_cfg = _configs(config, set_)[1]
    eval_cfg = learn_cfg.eval if (config or set_) else None
    folders = list(model_dirs or [])
    for entry in filter(None, (m.strip() for m in (models or "").split(","))):
        folders.append(Path(entry) if Path(entry).is_dir() or "/" in entry else MODELS_DIR / entry)
    if not folders:
        _refuse("no model: give --models koopman,dmd (folders in runs/models or paths) or --model DIR")
    _torch_setup(device, learn_cfg.train.threads)
    r = evaluate_files(folders, list(data), out_dir, eval_cfg, device=device, animation=animation,
                       max_radius=max_radius, limits=limits, train_data=train_data)
    fits = ", ".join(f"{k} {n}" for k, n in r["history"].items())
    from learn.evaluate import clip_text

    clip = clip_text(r["max_radius"])
    t = Table(title=f"koop evaluate: {r['sequences']} sequences, steps fitted: {fits}; eigenvalue clip: {clip}")
    for c in ("model", "horizon", "rel. error mean [%]", "rel. error max [%]",
              "fluct. error mean [90 % CI] (independent) [%]", "fluct. error max [%]", "probe v error mean"):
        t.add_column(c)
    for name, hs in r["models"].items():
        for h, e in hs.items():
            t.add_row(name, h, f"{100 * e['rel_err_mean']:.3f}", f"{100 * e['rel_err_max']:.3f}",
                      ci_text(e), f"{100 * e['fluct_err_max']:.1f}", f"{e['probe_err_mean']:.3f}")
    err.print(t)
    tab = Table(title="mean error at single steps [%]: relative / fluctuation")
    steps = list(next(iter(r["table"].values())))
    for c in ["model", *(f"step {k}" for k in steps)]:
        tab.add_column(c)
    for name, row in r["table"].items():
        tab.add_row(name, *(f"{100 * row[k]['rel_err']:.3f} / {100 * row[k]['fluct_err']:.1f}" for k in steps))
    err.print(tab)
    if r["control"]:
        proto = r["control_protocol"]
        ct = Table(title=f"the MPC's view: {proto['horizon']} steps from the newest frame after {proto['history']} "
                         "fitted (error / rms of the truth)")
        for c in ("model", "probe v error", "lift proxy error"):
            ct.add_column(c)
        fmt = lambda v: "-" if v is None else f"{v:.3f}"
        for name, c in r["control"].items():
            ct.add_row(name, fmt(c["probe_err_mean"]), fmt(c["lift_err_mean"]))
        err.print(ct)
    err.print(f"results: {out_dir} (errors.csv, table.md, {', '.join(Path(f).name for f in r['files']['figures'])})", soft_wrap=True)
    for w in r["warnings"]:
        err.print(f"[yellow]warning:[/yellow] {escape(w)}", soft_wrap=True)
    if json_:
        _emit_json(r)


@bench_app.command("train")
def bench_train_cmd(
    configs: Annotated[Optional[list[Path]], typer.Option("--config", "-c", help="Configs to time (repeatable).")] = None,
    batches: Annotated[int, typer.Option(help="Timed training batches per setting (after one warm-up).")] = 2,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
) -> None:
    """Training throughput (frames/s, windows/s) for the quick and paper configs, fp32 vs bf16."""
    from benchmarks.train import bench_train

    if batches < 1:
        _refuse(f"--batches {batches} must be >= 1 (timed batches per setting)")
    _torch_setup(device, 2)
    results = {}
    for path in configs or [Path("configs/quick.toml"), Path("configs/paper.toml")]:
        sim_cfg, learn_cfg = _configs(path, None)
        results[path.stem] = bench_train(sim_cfg, learn_cfg, n_batches=batches, device=device)
    t = Table(title="koop bench train (one training step = encode, fit A, roll out, decode, backward)")
    for c in ("config", "input", "precision", "frames/s", "windows/s", "s per epoch"):
        t.add_column(c)
    for name, r in results.items():
        for prec in ("fp32", "bf16", "bf16_unshared"):
            p = r[prec]
            t.add_row(name, r["input"], prec, f"{p['frames_per_s']:.1f}", f"{p['windows_per_s']:.2f}",
                      f"{r['train_windows'] / p['windows_per_s']:.0f} ({r['train_windows']} windows)")
    err.print(t)
    if json_:
        _emit_json(results)


StartOpt = Annotated[Path, typer.Option("--start", help="Episode file whose final state starts the loop "
                                         "(default: a developed Re 50 shedding state, simulated once).")]


def _loop_rows(r: dict) -> list:
    rows = [("lift ratio", r["lift_ratio"], None, f"last {r['window']} intervals vs uncontrolled"),
            ("residual ratio", r["residual_ratio"], None, "mean |momentum residual|, same intervals"),
            ("lift amplitude", r["lift_amplitude"], None, f"uncontrolled {r['lift_amplitude_reference']:.4f}"),
            ("max |u|", r["max_abs_u"], None, ""), ("intervals", r["steps"], None, ""),
            ("solver ms / interval", r["solver_ms_per_interval"], None, "")]
    if "controller_ms_per_step" in r:
        rows += [("controller ms / interval", r["controller_ms_per_step"], None,
                  f"{100 * r['controller_ms_per_step'] / r['solver_ms_per_interval']:.1f} % of the solver's"),
                 ("QP ms (median)", r["qp_ms_median"], None, r["policy"]["plugin"]),
                 ("QP failures", r["qp_failures"], None, "u = 0 for those intervals")]
    return rows + [("run folder", r["out"], None, ""), ("wall time [s]", r["wall_s"], None, "")]


StartsOpt = Annotated[int, typer.Option(min=1, help="Run from N phases of the shedding cycle (sim.lead spread over "
                                        "one period), each against its own reference; report median / min / max.")]
WorkersOpt = Annotated[Optional[int], typer.Option(min=1, help="Dask workers for --starts (default: solver.threads).")]
SchedulerOpt = Annotated[Optional[str], typer.Option(help="A running Dask scheduler's address for --starts.")]


def _spread(kind: str, cfg, starts: int, start: Path, out_dir: Path, workers, scheduler, resume: bool, quiet: bool,
            json_: bool, **kwargs) -> None:
    """--starts N: the loop from N phases on the Dask runner, one table of spreads."""
    from mpc.loop import check_start
    from mpc.spread import run_spread, spread_rows

    if resume:
        _refuse("--resume runs one phase; with --starts N rerun the command (finished references are reused)")
    check_start(cfg, start)
    r = run_spread(kind, cfg, starts, start, out_dir, workers=workers, scheduler=scheduler, progress=not quiet, **kwargs)
    err.print(_table(f"koop {kind} --starts {starts}", spread_rows(r)))
    if json_:
        _emit_json(r)


@mpc_app.callback()
def mpc(
    ctx: typer.Context,
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder (koopman, takeishi or dmd).")] = None,
    goal: Annotated[Optional[Path], typer.Option("--goal", help="Goal state file (koop sim --steady --re 45, or --base-flow).")] = None,
    start: StartOpt = Path("runs/start/shedding.h5"),
    steps: Annotated[Optional[int], typer.Option(help="Control intervals (mpc.steps).")] = None,
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/mpc/run"),
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Close the loop: every interval encode, refit A, solve the QP, apply u_0 to the running solver."""
    if ctx.invoked_subcommand is not None:
        return
    if model is None or goal is None:
        _refuse("koop mpc needs --model DIR and --goal FILE (e.g. koop sim --steady --re 45 --out "
                "runs/goal/steady_re45.h5)")
    from mpc.run import run_mpc

    cfg = _config(config, set_)
    cc = _control_config(config, set_, (f"mpc.steps={steps}",) if steps is not None else ())
    _init(cfg)
    _torch_setup("cpu", 1)
    if starts > 1:
        from mpc.loop import ensure_start

        start = ensure_start(cfg, start, progress=not quiet)
        return _spread("mpc", cfg, starts, start, out_dir, workers, scheduler, resume, quiet, json_, mc=cc.mpc,
                       model_dir=model, goal=goal)
    r = run_mpc(cfg, cc.mpc, model, goal, start, out_dir, resume=resume, progress=not quiet)
    err.print(_table(f"koop mpc ({r['policy']['model']}, R = {r['policy']['r']:g} ||B||^2, "
                     f"u_max {r['policy']['u_max']:g})", _loop_rows(r)))
    if json_:
        _emit_json(r)


@mpc_app.command("analyze")
def mpc_analyze(
    run: Annotated[Path, typer.Argument(help="A koop mpc run folder.")],
    max_lag: Annotated[int, typer.Option(min=0, help="Largest lag (intervals) between v and u searched.")] = 8,
    region: Annotated[str, typer.Option(help="Sensor candidates: centreline (y = 0, the paper's) or wake (every point).")] = "centreline",
    tie: Annotated[float, typer.Option(min=0.0, max=0.999, help="Near-ties: local maxima of R^2 within this of the best.")] = 0.02,
    law: Annotated[bool, typer.Option("--law", help="The MPC's exact feedback map: du_0/dx through the encoder.")] = False,
    validate: Annotated[bool, typer.Option("--validate", help="Run the derived P-law in closed loop from the MPC's start.")] = False,
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """The P-law u = K v(x, t - lag) / U that explains the MPC's inputs; optionally its exact law and a closed-loop check."""
    from mpc.analyze import summary_rows
    from mpc.law import analyze

    cfg = cc = None
    if validate:
        cfg, cc = _config(config, set_), _control_config(config, set_)
        _init(cfg)
    if law:
        _torch_setup("cpu", 1)
    r = analyze(run, max_lag=max_lag, region=region, tie=tie, law=law, validate=validate, cfg=cfg,
                pc=cc.pcontrol if cc else None, progress=not quiet)
    err.print(_table(f"koop mpc analyze {run}", summary_rows(r)))
    if json_:
        _emit_json(r)


@bench_app.command("mpc")
def bench_mpc_cmd(
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder; without one, a random stable "
                                                  "32-state system.")] = None,
    run: Annotated[Optional[Path], typer.Option("--run", help="A koop mpc run folder whose QPs are replayed.")] = None,
    solves: Annotated[int, typer.Option(help="QPs in the sequence.")] = 200,
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Every QP plugin on the same recorded sequence of QPs: ms per solve, iterations, deviation."""
    from benchmarks.mpc import bench_mpc

    if solves < 1:
        _refuse(f"--solves {solves} must be >= 1")
    cc = _control_config(config, set_)
    _torch_setup("cpu", 1)
    r = bench_mpc(cc.mpc, model=model, run=run, solves=solves)
    t = Table(title=f"koop bench mpc: {r['solves']} QPs of {r['horizon']} inputs ({r['source']})")
    for c in ("plugin", "ms median", "ms p95", "iterations (median)", "max |u - u_ref|", "failures"):
        t.add_column(c)
    for name, p in r["plugins"].items():
        t.add_row(name, f"{p['ms_median']:.3f}", f"{p['ms_p95']:.3f}", f"{p['iterations_median']:g}",
                  f"{p['max_deviation']:.2e}", str(p["failures"]))
    err.print(t)
    if json_:
        _emit_json(r)


@bench_app.command("campaign")
def bench_campaign_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = Path("configs/quick.toml"),
    episodes: Annotated[int, typer.Option(help="N, the episodes of the timed campaigns.")] = 4,
    snapshots: Annotated[int, typer.Option(help="Snapshots per episode.")] = 40,
    workers: Annotated[int, typer.Option(help="Dask workers of the parallel run (1 solver thread each).")] = 2,
    initial: Annotated[Optional[Path], typer.Option(help="Start every episode from this file's final state "
                                                    "(default: the config's warm-up).")] = None,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Wall time of N episodes as one Dask campaign (serial and parallel) against N x one episode."""
    from benchmarks.campaign import bench_campaign

    if episodes < 1 or snapshots < 1 or workers < 1:
        _refuse("--episodes, --snapshots and --workers must be >= 1")
    if initial is not None and not initial.is_file():
        _refuse(f"--initial {initial}: no such file (koop sim writes one)")
    cfg = _configs(config, set_)[0]
    r = bench_campaign(str(config), episodes, snapshots, cfg.solver.threads, workers,
                       None if initial is None else str(initial), tuple(set_ or ()))
    t = Table(title=f"koop bench campaign: {episodes} episodes of {snapshots} snapshots ({config})")
    for c in ("run", "workers x threads", "wall [s]", f"{episodes} x one episode / wall"):
        t.add_column(c)
    t.add_row("one episode", f"1 x {r['threads']}", f"{r['one_episode_s']:.1f}", "-")
    t.add_row(f"{episodes} episodes, serial", f"1 x {r['threads']}", f"{r['serial_s']:.1f}", f"{r['speedup_serial']:.2f}")
    t.add_row(f"{episodes} episodes, parallel", f"{workers} x 1", f"{r['parallel_s']:.1f}", f"{r['speedup_parallel']:.2f}")
    err.print(t)
    if json_:
        _emit_json(r)


@bench_app.command("env")
def bench_env_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = Path("configs/quick.toml"),
    steps: Annotated[int, typer.Option(help="Environment steps timed (after reset).")] = 100,
    obs: Annotated[str, typer.Option(help="Observation: probes, forces or snapshot.")] = "probes",
    json_: JsonOpt = False,
) -> None:
    """Gymnasium environment steps per second, and the fraction of the time spent in the solver."""
    if steps < 1:
        _refuse(f"--steps {steps} must be >= 1")
    try:
        from benchmarks.env import bench_env
    except ImportError:
        _refuse('the environment needs gymnasium: pip install -e ".[rl]"')
    r = bench_env(str(config), steps=steps, obs=obs)
    t = Table(title=f"koop bench env ({config}, obs = {obs})")
    for c in ("steps", "env steps/s", "ms per step", "solver share"):
        t.add_column(c)
    t.add_row(str(r["steps"]), f"{r['steps_per_s']:.2f}", f"{r['ms_per_step']:.1f}", f"{100 * r['solver_fraction']:.1f} %")
    err.print(t)
    if json_:
        _emit_json(r)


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
    start: StartOpt = Path("runs/start/shedding.h5"),
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder.")] = Path("runs/pcontrol/run"),
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    starts: StartsOpt = 1,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Run u = clip(K v(probe) / U, +-u_max) in closed loop beside the uncontrolled run."""
    if ctx.invoked_subcommand is not None:
        return
    from mpc.analyze import load_analysis
    from mpc.loop import ensure_start
    from mpc.pcontrol import run_pcontrol

    if gain is not None and not math.isfinite(gain):  # an argument check; run_pcontrol refuses it too
        _refuse(f"--gain {gain} must be a finite number (the paper's K = 0.4)")
    xy, law = None, None
    if from_mpc is not None:
        law = load_analysis(from_mpc)
        xy, gain = (law["x_over_d"], law["y_over_d"]), gain if gain is not None else law["gain"]
        lag = law["lag"] if lag is None else lag
    extra = tuple(x for x in (f"pcontrol.steps={steps}" if steps is not None else "",
                              "pcontrol.every_step=true" if every_step else "",
                              f"pcontrol.lag={lag}" if lag is not None else "") if x)
    cfg = _config(config, set_)
    cc = _control_config(config, set_, extra)
    _init(cfg)
    from mpc.config import parse_probe
    from mpc.pcontrol import check_probe
    from taichi_cfd.resources import check_output_folder

    if probe is not None:
        xy = parse_probe(probe)
    check_probe(cfg, xy or parse_probe(cc.pcontrol.probe))  # before any simulation
    check_output_folder(out_dir)
    start = ensure_start(cfg, start, progress=not quiet)
    if starts > 1:
        return _spread("pcontrol", cfg, starts, start, out_dir, workers, scheduler, resume, quiet, json_,
                       pc=cc.pcontrol, gain=gain, probe=xy if xy is not None else cc.pcontrol.probe)
    r = run_pcontrol(cfg, cc.pcontrol, start, out_dir, gain=gain, probe=xy, resume=resume, progress=not quiet)
    rows = [("probe (x, y) [D]", f"{r['probe_xy'][0]:.3f}, {r['probe_xy'][1]:.3f}", None, ""),
            ("gain K", r["gain"], None, "every step" if r["every_step"] else "once per interval"),
            ("sensor lag [intervals]", r["lag"], None, "")]
    err.print(_table("koop pcontrol", rows + _loop_rows(r)))
    if json_:
        _emit_json(r)


@pcontrol_app.command("compare")
def pcontrol_compare(
    runs: Annotated[list[Path], typer.Argument(help="Run folders of koop pcontrol (or koop mpc).")],
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Figure (PNG).")] = Path("runs/pcontrol/compare.png"),
) -> None:
    """Residuals against t of several runs on one plot (the paper's figure 6)."""
    from mpc.figures import compare_figure

    for r in runs:
        from mpc.loop import load_summary
        load_summary(r)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig = compare_figure(runs, out_path)
    err.print(f"figure: {fig}", soft_wrap=True)


@pcontrol_app.command("sweep")
def pcontrol_sweep(
    x: Annotated[str, typer.Option("--x", help="Sensor x / D: start:stop:step or a comma list.")] = "1:5:0.25",
    gain: Annotated[str, typer.Option("--gain", help="Gains K: start:stop:step or a comma list.")] = "-1.5:1.5:0.1",
    re: Annotated[Optional[float], typer.Option("--re", help="Reynolds number (the start state must be at it).")] = None,
    start: StartOpt = Path("runs/start/shedding.h5"),
    steps: Annotated[Optional[int], typer.Option(help="Control intervals per case (pcontrol.steps).")] = None,
    scheduler: Annotated[Optional[str], typer.Option(help="Address of a running Dask scheduler.")] = None,
    workers: Annotated[Optional[int], typer.Option(help="LocalCluster workers (default: cores / solver.threads).")] = None,
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Sweep folder.")] = Path("runs/pcontrol/sweep"),
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Every (sensor x, gain) pair as an episode on Dask; a heatmap of the lift ratio (resumable)."""
    from mpc.loop import ensure_start
    from mpc.sweep import parse_range, run_sweep
    from taichi_cfd.config import load_raw

    if workers is not None and workers < 1:
        _refuse(f"--workers {workers} must be >= 1")

    extra = tuple(v for v in (f"flow.re={re}" if re is not None else "",
                              f"pcontrol.steps={steps}" if steps is not None else "") if v)
    cfg = _config(config, set_, extra)
    cc = _control_config(config, set_, extra)
    raw = load_raw(config, [*extra, *(set_ or [])])
    _init(cfg)
    xs, ks = parse_range(x, "x"), parse_range(gain, "gain")
    start = ensure_start(cfg, start, progress=not quiet)
    r = run_sweep(cfg, raw, cc.pcontrol, start, xs, ks, out_dir, scheduler=scheduler, workers=workers,
                  progress=not quiet, log=lambda m: err.print(escape(m), soft_wrap=True))
    b = r["best_case"]
    rows = [("cases", r["cases"], None, f"Re {r['re']:g}, {r['steps']} intervals each"),
            ("suppressing cases", r["suppressing_cases"], None, "lift ratio <= 0.2"),
            ("best case", f"x = {b['x']:g} D, K = {b['gain']:g}", None, f"lift ratio {b['lift_ratio']:.3f}"),
            ("map", r["figure"], None, "")]
    err.print(_table("koop pcontrol sweep", rows))
    if json_:
        _emit_json(r)


@app.command()
def demo(
    config: ConfigOpt = Path("configs/quick.toml"),
    set_: SetOpt = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Run folder.")] = Path("runs/demo"),
    validate_cells: Annotated[int, typer.Option(help="Resolution of the quick DFG 2D-1 check.")] = 20,
    windows: Annotated[int, typer.Option(help="Independent (frame-disjoint) test windows per horizon and signal "
                                                "kind; sizes the test episodes.")] = 10,
    campaign_scale: Annotated[float, typer.Option(help="Fraction of the config's campaign snapshots the demo simulates.")] = 0.5,
    control_steps: Annotated[int, typer.Option(help="Intervals of each MPC and P-control run.")] = 400,
    dmd_r: Annotated[float, typer.Option(help="MPC input weight r for the DMD model (Deep Koopman: the config's mpc.r).")] = 300.0,
    starts: Annotated[int, typer.Option(min=1, help="Start phases of both MPCs and the P-law at d*.")] = 3,
    unforced_epochs: Annotated[Optional[int], typer.Option(help="Epochs of the unforced Deep Koopman model (the "
                                                                 "forced one: train.epochs) [default: 4].")] = None,
    baseline_updates: Annotated[Optional[int], typer.Option(help="Optimizer updates of Takeishi and the Deep VBF, "
                                                                  "each [default: 20].")] = None,
    baselines: Annotated[bool, typer.Option(help="Train and evaluate the paper's baselines (Takeishi, Deep VBF).")] = True,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
    quiet: Annotated[bool, typer.Option(help="No progress bars.")] = False,
) -> None:
    """The whole loop: validation, data and a control campaign, training, prediction, MPC and P-control.

    Each stage is skipped when its inputs and code are unchanged; an interrupted demo resumes.
    report.md, report.html and summary.json in the run folder; the report opens with the answer.
    """
    from demo import run_demo, summary_rows
    from taichi_cfd.config import load_raw

    epochs = {k: n for k, n in (("unforced_epochs", unforced_epochs), ("baseline_updates", baseline_updates)) if n is not None}
    if windows < 1 or control_steps < 1 or min(epochs.values(), default=1) < 1 or not 0 < campaign_scale <= 10 \
            or validate_cells < 10 or validate_cells % 10 or not (math.isfinite(dmd_r) and dmd_r > 0):
        _refuse("demo: need --windows >= 1, --control-steps >= 1, --unforced-epochs >= 1, --baseline-updates >= 1, "
                "0 < --campaign-scale <= 10, --validate-cells a multiple of 10 and --dmd-r > 0")
    cfg, learn_cfg = _configs(config, set_)
    cc = _control_config(config, set_)
    raw = load_raw(config, set_ or [])
    _init(cfg)
    _torch_setup(device, learn_cfg.train.threads)
    summary = run_demo(cfg, learn_cfg, out_dir, validate_cells=validate_cells, windows=windows, baselines=baselines,
                       **epochs, control=cc, raw=raw,
                       campaign_scale=campaign_scale, control_steps=control_steps, dmd_r=dmd_r, starts=starts, device=device,
                       progress=not quiet, log=lambda m: err.print(escape(m), soft_wrap=True))
    for line in summary["answer"]:
        err.print(escape(line.replace("**", "")), soft_wrap=True)
    err.print(_table(f"koop demo -> {out_dir}", summary_rows(summary)))
    err.print(f"report: {out_dir / 'report.md'} and report.html", soft_wrap=True)
    if json_:
        _emit_json(summary)


if __name__ == "__main__":
    app()
