"""``koop demo``: the whole loop - simulate, learn, predict, control - on one config, cached and resumable.

Stages (each writes its outputs under the run folder and records a key in ``stages.json``;
a stage whose key - its settings, the content hashes of its inputs and the hash of the source
files it runs - is unchanged and whose outputs exist is skipped; an interrupted simulation or
training continues from its checkpoint):

1. ``validation``        DFG 2D-1 at a coarse resolution against Schafer & Turek (1996);
2. ``sim_unforced``      warm-up into developed shedding, then ``sim.snapshots`` unforced snapshots
   (its final state starts every later episode and closed loop); ``goal`` the MPC's goal state, the
   Re 45 steady state (the paper's) or, ``goal = "base"``, the base flow at the run's Re (SFD);
3. ``campaigns``         one stage of Dask tasks, two folders: ``campaign``, the control data (``[campaign]``
   of the config, scaled by ``campaign_scale``: chirps, steps, a multisine, switched P-feedback), and
   ``campaign_test``, the held-out episodes: the unforced continuation, ``windows`` x (longest
   horizon + 1) snapshots, and random steps and switched feedback, one of each with other seeds and
   gains than any training episode, together long enough for ``windows`` frame-disjoint 64-step
   sequences (submitted first: the unforced continuation is the longest task);
   ``pcontrol_d*``      the paper's P-law at d* in closed loop: a result, and a training episode of the
   suppressed wake (the states MPC drives the flow into);
4. ``figures``           channels and vorticity of the unforced and the first forced episode;
5. ``train_*``           Deep Koopman without B (unforced) and with B (the campaign), DMD, Takeishi
   and the Deep VBF on the same data; every budget a count of epochs (``train.max_minutes`` only a
   safety cap, reported as ``budget_cut`` when it stops a model);
6. ``eval_*``            the paper's protocol beside the mean-field and persistence predictors, with
   a block-bootstrap 90 % interval over the independent windows;
7. ``mpc``, ``mpc_dmd``  MPC from the developed state with each model, beside ``pcontrol_*`` the
   P-law at d*/2 and 2 d*; ``analysis`` the point and K the inputs follow, and the MPC's exact law;
   then on the pool at once the law read off the MPC run (``pcontrol_mpc_law``) in closed loop and
   both MPCs and the P-law at d* from the other ``starts - 1`` phases (``*_phase{j}``); the
   residuals on one figure;
8. ``report.md``, ``report.html`` (figures embedded, animations beside it) and ``summary.json``;
   the report opens with the answer (``answer``: five lines).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable

from learn.config import LearnConfig
from learn.pipeline import evaluate_files, train_files
from mpc.config import STEADY, ControlConfig, MPCConfig, suppresses, verdict
from mpc.figures import compare_figure
from mpc.law import analyze
from mpc.spread import Pool, loop_task, phase_leads, spread_of
from taichi_cfd import validate as v
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic, write_text_atomic
from taichi_cfd.campaign import EpisodeSpec, expand, manifest_files, run_campaigns
from taichi_cfd.episode import resume_or_restart, run_steady
from taichi_cfd.errors import config_arg, path_arg
from taichi_cfd.resources import check_output_folder
from taichi_cfd.runtime import ensure_taichi
from taichi_cfd.show import channels_figure, vorticity_gif
from taichi_cfd.signals import blockage_epsilon

from koop.report import answer, report, report_html
from mpc.loop import base_flow_cd, with_base
from mpc.spread import spread_verdict

BASELINES = ("takeishi", "vbf")
FORCED_HORIZON = 64   # the paper's forced prediction: 64 steps
UNFORCED_EPOCHS = 3   # the unforced Deep Koopman model (one limit cycle: fewer windows, easier)
PROBES = ("d*", "d*/2", "2d*")
GOALS = ("re45", "base")  # the MPC's goal state: the Re 45 steady state (the paper's), the base flow at the run's Re
STARTS = 3  # start phases of the MPC (both models) and the P-law at d*: 0, T/6 and T/3 after the start (half a period: the other half mirrors it)
ROOT = Path(__file__).resolve().parents[1]  # the repository (or site-packages) root
# the source files each kind of stage runs; a change to one re-runs the stages that depend on it
CODE = {"sim": ("taichi_cfd",), "learn": ("taichi_cfd", "learn"), "control": ("taichi_cfd", "learn", "mpc"),
        "report": ("taichi_cfd", "learn", "mpc", "koop/demo.py", "koop/report.py")}


def code_hash(parts: tuple[str, ...], root: Path = ROOT) -> str:
    """SHA-256 over the named packages' .py files (path and content), in sorted order."""
    h = hashlib.sha256()
    for part in parts:
        p = root / part
        for f in sorted([p] if p.is_file() else p.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


class Stages:
    """Runs stages once: ``stages.json`` maps a stage to its key, result and wall time."""

    def __init__(self, folder: Path, log: Callable[[str], None] = print, root: Path = ROOT, tag: str = "demo"):
        self.folder, self.log, self.root, self.tag = folder, log, root, tag  # tag: the log lines' [prefix]
        self.path = folder / "stages.json"
        self.done = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.wall: dict[str, float] = {}
        self._code: dict[str, str] = {}

    def _lookup(self, name: str, settings: dict, inputs: list[Path], outputs: list[Path],
                code: str) -> tuple[str, dict | None]:
        """The stage's key (settings, input content hashes, source hash) and, when ``stages.json``
        holds that key and the outputs exist, the recorded result (the stage is then skipped)."""
        if code not in self._code:
            self._code[code] = code_hash(CODE[code], self.root)
        hashes = [_content_hash(p) for p in inputs]
        key = hashlib.sha256(json.dumps([name, settings, hashes, self._code[code]], sort_keys=True,
                                        default=str).encode()).hexdigest()
        prev = self.done.get(name)
        if prev and prev.get("key") == key and all(p.exists() for p in outputs):
            self.log(f"[{self.tag}] {name}: unchanged, skipped ({prev['wall_s']:.0f} s when run)")
            return key, prev["result"]
        return key, None

    def run(self, name: str, settings: dict, inputs: list[Path], outputs: list[Path], fn: Callable[[], dict],
            code: str = "sim") -> dict:
        key, result = self._lookup(name, settings, inputs, outputs, code)
        if result is not None:
            self.wall[name] = 0.0
            return result
        self.log(f"[{self.tag}] {name} ...")
        t0 = time.perf_counter()
        result = stage_record(fn())
        self.wall[name] = time.perf_counter() - t0
        self.done[name] = {"key": key, "result": result, "wall_s": self.wall[name]}
        write_json_atomic(self.path, self.done)
        return result

    def run_group(self, group: str, jobs: list[tuple], pool: "Pool",
                  while_running: Callable[[], None] | None = None) -> dict[str, dict]:
        """Stages that do not depend on one another, as tasks on the demo's Dask pool: ``jobs`` of
        (name, settings, inputs, outputs, fn, code) with ``fn`` picklable. Each stage's own wall time
        (on its worker) goes to ``stages.json``; the group's elapsed time to ``wall[group]``.
        ``while_running`` runs here while the tasks run (stages of its own, e.g. a campaign on the pool)."""
        t0 = time.perf_counter()
        results, todo = {}, []
        for name, settings, inputs, outputs, fn, code in jobs:
            key, prev = self._lookup(name, settings, inputs, outputs, code)
            if prev is not None:
                results[name] = prev
            else:
                self.log(f"[{self.tag}] {name} ... (on the Dask pool)")
                todo.append((name, key, pool.submit(partial(_timed, fn), key=f"stage-{name}-{key[:8]}")))
        inner = 0.0
        if while_running is not None:
            before = dict(self.wall)
            while_running()
            inner = sum(w for k, w in self.wall.items() if k not in before)
        for name, key, fut in todo:
            result, wall = fut.result()
            self.done[name] = {"key": key, "result": result, "wall_s": wall, "pool": True}
            write_json_atomic(self.path, self.done)
            results[name] = result
        self.wall[group] = max(time.perf_counter() - t0 - inner, 0.0) if todo else 0.0  # beyond its inner stages
        if todo:  # what the group added to the demo's wall time, for full_wall()
            self.done[f"group {group}"] = {"wall_s": self.wall[group], "group": True}
            write_json_atomic(self.path, self.done)
        return results

    def full_wall(self) -> float:
        """The demo's wall time as if every stage had run now: the stages run in this process and
        each pool group's time beyond them, each as long as it took when it last ran."""
        return sum(d["wall_s"] for d in self.done.values() if not d.get("pool"))


def stage_record(result) -> dict:
    """A stage's record in ``stages.json``: a typed result's ``to_dict()``, or the dict itself."""
    return result.to_dict() if hasattr(result, "to_dict") else result


def _timed(fn: Callable[[], dict]) -> tuple[dict, float]:
    t0 = time.perf_counter()
    return stage_record(fn()), time.perf_counter() - t0


def goal_file(kind: str, re: float) -> str:
    """The goal state's file name in a demo folder: ``goal_re45.h5`` or ``goal_base_re{Re}.h5``."""
    return "goal_re45.h5" if kind == "re45" else f"goal_base_re{re:g}.h5"


def goal_config(cfg: Config, kind: str) -> tuple[Config, bool]:
    """The unforced run that makes the MPC's goal of ``kind`` (GOALS) and whether it is selective frequency
    damping: the Re 45 steady state (300 D/U at most) or the base flow at the run's Re (SFD, 600 D/U)."""
    none = replace(cfg.forcing, kind="none")
    if kind == "re45":
        return replace(cfg, flow=replace(cfg.flow, re=45.0), sim=replace(cfg.sim, steady_max=300.0), forcing=none), False
    # SFD meets the tolerance at t ~ 330-360 D/U at Re 50-60 on the quick grid (docs/data.md)
    return replace(cfg, sim=replace(cfg.sim, steady_max=600.0), forcing=none), True


def steady_task(cfg: Config, path: Path, sfd: bool = False) -> dict:
    """``run_steady`` on a worker, one solver thread (``sfd``: the base flow by selective frequency damping)."""
    cfg = replace(cfg, solver=replace(cfg.solver, threads=1))
    ensure_taichi(cfg.solver.arch, 1, cfg.solver.precision)
    return run_steady(cfg, path, sfd=sfd, progress=False)


def _content_hash(path: Path) -> str:
    """An episode's content hash; a model folder's weights hash; a manifest's episode hashes."""
    path = Path(path)
    if path.suffix == ".h5":
        with open_episode(path) as ep:
            return str(ep.attrs.get("content_hash", ""))
    if path.name == "manifest.json":
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return hashlib.sha256((path / "model.pt").read_bytes()).hexdigest()


def demo_campaign(campaign: dict, start: Path, test: bool, scale: float, test_snapshots: int = 325,
                  unforced_snapshots: int = 1290) -> list:
    """The demo's control campaign: the config's episodes (the ``[campaign]`` table) with snapshots
    scaled by ``scale`` (training), or the held-out set (``test``): the unforced continuation
    (``unforced_snapshots``, first: the longest task), then random steps and switched feedback, one
    episode of each (``test_snapshots`` each) with other seeds and gains than any training episode."""
    specs = expand(campaign or {"episodes": [{"name": "steps", "set": {"forcing.kind": "steps"}}]})
    init = {"sim.initial": str(start)}
    n = int((campaign or {}).get("snapshots", 300))
    if test:
        fb = {"forcing.kind": "feedback", "forcing.gain_lo": -1.3, "forcing.gain_hi": 1.3, "forcing.hold_min": 15.0,
              "forcing.hold_max": 50.0, "forcing.u_max": 0.8}
        steps = {"forcing.kind": "steps", "forcing.amplitude": 0.6}
        return [EpisodeSpec("test_unforced", {**init, "sim.snapshots": unforced_snapshots, "forcing.kind": "none"}),
                *(EpisodeSpec(f"test_{kind}_s{seed}", {**init, "sim.snapshots": test_snapshots, **extra,
                                                         "forcing.seed": seed})
                  for kind, extra, seeds in (("steps", steps, (11,)), ("feedback", fb, (21,))) for seed in seeds)]
    out = []
    for s in specs:
        kept = {k: v for k, v in s.changes.items() if k not in ("sim.initial", "sim.snapshots")}
        snaps = int(s.changes.get("sim.snapshots", n))
        out.append(EpisodeSpec(s.name, {**kept, **init, "sim.snapshots": max(int(round(snaps * scale)), 1)}))
    return out


def held_out_lengths(eval_cfg, windows: int, forced_max: int = FORCED_HORIZON) -> tuple[int, int, tuple[int, ...]]:
    """Snapshots of the unforced test episode and of each of the two held-out forced ones (random
    steps, switched feedback), and the forced horizons, so that every horizon has ``windows``
    frame-disjoint test sequences per signal kind (unforced; forced, half in each episode)."""
    forced = tuple(h for h in eval_cfg.horizons if h <= forced_max) or eval_cfg.horizons[:1]
    return windows * (max(eval_cfg.horizons) + 1), -(-windows // 2) * (max(forced) + 1), forced


def machine() -> str:
    """'2 cores, Intel(R) Xeon(R) ... ' from /proc/cpuinfo where there is one."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {name}"


@dataclass(frozen=True)
class DemoOptions:
    """The demo's budget and switches beside the configs (``koop demo``'s options); checked on
    construction, so that a bad option is refused before any stage starts."""

    validate_cells: int = 20  # DFG 2D-1 resolution (cells per D, a multiple of 10)
    windows: int = 10  # independent test windows per horizon and signal kind
    baselines: bool = False  # train and evaluate Takeishi and the Deep VBF, each to Deep Koopman's update count
    unforced_epochs: int = UNFORCED_EPOCHS
    control: ControlConfig = field(default_factory=ControlConfig)
    campaign: dict = field(default_factory=dict)  # the config's [campaign] table
    campaign_scale: float = 1.0  # of the campaign's snapshots, for training
    control_steps: int = 400  # intervals of every closed loop
    dmd_r: float | None = None  # the DMD MPC's mpc.r (None: the config's)
    starts: int = STARTS  # start phases of both MPCs and the P-law at d*
    goal: str = "re45"  # the MPC's goal: the Re 45 steady state (the paper's) or "base", the base flow at the run's Re
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self):
        config_arg(self.control, ControlConfig, "run_demo: control")
        if not isinstance(self.campaign, dict):
            raise ConfigError(f"run_demo: campaign must be the [campaign] table (a dict, k.campaign), got "
                              f"{type(self.campaign).__name__}")
        for name in ("windows", "unforced_epochs", "control_steps", "starts"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"demo: {name} = {value!r} must be an integer >= 1 (--{name.replace('_', '-')})")
        if not 0 < self.campaign_scale <= 10:
            raise ConfigError(f"demo: campaign_scale = {self.campaign_scale} must be in (0, 10] (--campaign-scale: "
                              "the share of the config's campaign snapshots used for training)")
        if self.validate_cells < 10 or self.validate_cells % 10:
            raise ConfigError(f"demo: validate_cells = {self.validate_cells} must be a multiple of 10 (the DFG "
                              "channel), >= 10")
        if self.goal not in GOALS:
            raise ConfigError(f"demo: goal = {self.goal!r} is not one of {', '.join(GOALS)} (re45: the paper's Re 45 "
                              "steady state; base: the unstable base flow at the run's Re, by selective frequency "
                              "damping)")
        if self.dmd_r is not None and not (math.isfinite(self.dmd_r) and self.dmd_r > 0):
            raise ConfigError(f"demo: dmd_r = {self.dmd_r} must be a finite number > 0 (the DMD MPC's mpc.r)")


def check_options(**options) -> DemoOptions:
    """The demo's options, refused before any work starts when no stage can run with them
    (``control`` / ``campaign`` None: the defaults)."""
    unknown = sorted(set(options) - set(DemoOptions.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"run_demo: no option {', '.join(unknown)}; the options are "
                          f"{', '.join(DemoOptions.__dataclass_fields__)}")
    return DemoOptions(**{k: v for k, v in options.items() if not (k in ("control", "campaign") and v is None)})


def run_demo(cfg: Config, learn_cfg: LearnConfig, out_dir: Path, log: Callable[[str], None] = print,
             pool: Pool | None = None, **options) -> dict:
    """Every stage in order (module docstring) on one config; returns the summary (also
    ``summary.json``). ``options``: ``DemoOptions``' fields (windows, baselines, epochs, control
    steps, ...). The campaigns and closed loops run on a Dask pool of ``solver.threads`` workers."""
    config_arg(cfg, Config, "run_demo: cfg")
    config_arg(learn_cfg, LearnConfig, "run_demo: learn_cfg")
    path_arg(out_dir, "run_demo: out_dir", "a run folder")
    opts = check_options(**options)
    if pool is not None:  # a caller's pool (koop study: one for every Re), left running
        return Demo(cfg, learn_cfg, Path(out_dir), opts, pool, log, owns_pool=False).run()
    pool = Pool(cfg.solver.threads)  # starts on first use: Demo refuses a bad run folder before that
    try:
        return Demo(cfg, learn_cfg, Path(out_dir), opts, pool, log).run()
    finally:
        pool.close()


class Demo:
    """One demo run: each stage group a method, called in order by ``run``; what a stage makes that
    a later one needs (the start file, the data, the model folders, the closed loops) is kept here.
    Every stage goes through ``Stages`` (skipped when unchanged); the pool runs the independent ones."""

    def __init__(self, cfg: Config, learn_cfg: LearnConfig, out: Path, opts: DemoOptions, pool: Pool,
                 log: Callable[[str], None] = print, owns_pool: bool = True):
        out = check_output_folder(out)
        out.mkdir(parents=True, exist_ok=True)
        self.cfg, self.learn_cfg, self.out, self.opts, self.pool, self.log = cfg, learn_cfg, out, opts, pool, log
        self.owns_pool = owns_pool  # close it once the last closed loops are done
        self.stages = Stages(out, log)
        self.unforced_len, self.forced_len, self.forced_h = held_out_lengths(learn_cfg.eval, opts.windows)
        self.start = out / "unforced.h5"  # its final state starts every later episode and closed loop
        # MPC's target: the Re 45 steady state (the paper's) or the unstable base flow at the run's Re (SFD)
        self.goal = out / goal_file(opts.goal, cfg.flow.re)
        self.base = self.goal if opts.goal == "base" else None  # the Re's base flow: every loop's drag share
        # (MPC's from its goal; the P-law runs, which may finish before the SFD does, get it after: with_drag)
        self.reference = out / "reference"  # the uncontrolled runs, one per start phase
        self.pc = replace(opts.control.pcontrol, steps=opts.control_steps)
        # both models share the config's r (``dmd_r``: another for DMD); with mpc.scale = "field" one r
        # prices the input alike in any latent coordinates (docs/control.md, "The input weight")
        self.mc = replace(opts.control.mpc, steps=opts.control_steps)
        self.mc_dmd = self.mc if opts.dmd_r is None else replace(self.mc, r=opts.dmd_r)
        self.loops: dict[str, dict] = {}  # closed-loop summaries by label
        self.camp: dict[str, dict] = {}  # campaign stage -> {"files": [...]}
        # made by ``data``: the P-law episode at d*, the training and the held-out episode files
        self.plaw: Path | None = None
        self.forced_files: list[Path] = []
        self.unforced_test: list[Path] = []
        self.test_files: list[Path] = []
        self.folders: dict[str, dict[str, Path]] = {}  # by ``train_and_evaluate``: data set -> kind -> model folder

    def run(self) -> dict:
        t_all = time.perf_counter()
        validation = self.validation()
        unforced, goal_info = self.data()
        self.figures()
        trained, evaluated = self.train_and_evaluate()
        analysis = self.closed_loops()
        leads, period, spreads = self.phases_and_law(analysis)
        summary = self.summary(validation, unforced, goal_info, trained, evaluated, analysis, leads, period, spreads)
        summary["wall_s"] = {**self.stages.wall, "total": time.perf_counter() - t_all, "all_stages": self.stages.full_wall()}
        summary["answer"] = answer(summary)
        text = report(summary, evaluated)
        write_json_atomic(self.out / "summary.json", summary)
        write_text_atomic(self.out / "report.md", text)
        write_text_atomic(self.out / "report.html", report_html(text, self.out))
        return summary

    def validation(self) -> dict:
        """DFG 2D-1 at ``validate_cells`` against Schafer & Turek."""
        cells, out = self.opts.validate_cells, self.out

        def val():
            r = v.dfg1(cells, 0.05, t_max=150.0, tol=5e-4, progress=self.opts.progress)
            v.plot(r, out / "dfg1.png")
            return {k: x for k, x in r.items() if not k.startswith("_")}
        return self.stages.run("validation", {"cells": cells}, [], [out / "dfg1.png"], val)

    def with_drag(self, loops: dict) -> dict:
        """Closed-loop summaries with the base flow's drag (``mpc.loop.with_base``), when the goal is the base flow."""
        if self.base is None:
            return loops
        cd = base_flow_cd(self.cfg, self.base)
        return {k: with_base(v, cd) if isinstance(v, dict) and "cd_mean" in v else v for k, v in loops.items()}

    def pcontrol_job(self, name: str, probe, gain: float | None = None, lag: int = 0) -> tuple:
        """The stage of the P-law at ``probe`` (a name or (x, y)) from the demo's start."""
        folder = self.out / f"pcontrol_{name.replace('*', 'star').replace('/', '_')}"
        pc = replace(self.pc, lag=lag)
        fn = partial(loop_task, "pcontrol", self.cfg, pc=pc, start=self.start, out_dir=folder, gain=gain,
                     probe=probe if isinstance(probe, str) else tuple(probe), cache=self.reference)
        return (f"pcontrol_{name}", {"pcontrol": pc.__dict__, "probe": probe, "gain": gain}, [self.start],
                [folder / "summary.json"], fn, "control")

    def mpc_job(self, name: str, kind: str, mc: MPCConfig, cfg: Config | None = None, settings: dict | None = None,
                figures: bool = True) -> tuple:
        """The stage of MPC with the forced ``kind`` model (``cfg``: a phase's flow config; ``figures``: the
        run's own, drawn for the first phase only)."""
        folder = self.folders["forced"][kind]
        return (name, {"mpc": mc.__dict__, **(settings or {})}, [folder, self.goal, self.start],
                [self.out / name / "summary.json"],
                partial(loop_task, "mpc", cfg or self.cfg, mc=mc, model_dir=folder, goal=self.goal, start=self.start,
                        out_dir=self.out / name, cache=self.reference, figures=figures), "control")

    def data(self) -> tuple[dict, dict]:
        """The unforced episode, then on the Dask pool: the goal and the P-law at d* from the developed
        state (a result of its own, and the campaign's suppressed-wake episode: the states MPC must
        predict in) beside the campaigns - the control data and the held-out episodes with the unforced
        test continuation. Every episode one solver thread, as many workers as the config has threads."""
        cfg, out, progress = self.cfg, self.out, self.opts.progress
        none = replace(cfg.forcing, kind="none")
        c = replace(cfg, forcing=none)
        unforced = self.stages.run("sim_unforced", c.to_dict(), [], [self.start],
                               lambda: resume_or_restart(c, self.start, progress=progress))
        goal_cfg, sfd = goal_config(cfg, self.opts.goal)
        goal_job = ("goal", {**goal_cfg.to_dict(), **({"sfd": True} if sfd else {})}, [], [self.goal],
                    partial(steady_task, goal_cfg, self.goal, sfd), "sim")
        got = self.stages.run_group("data_goal_pcontrol_d*", [goal_job, self.pcontrol_job("d*", "d*")], self.pool,
                                while_running=self.campaigns)
        self.loops["pcontrol d*"] = got["pcontrol_d*"]
        self.plaw = Path(got["pcontrol_d*"]["out"]) / "episode.h5"
        self.forced_files = manifest_files(out / "campaign" / "manifest.json")
        held_out = manifest_files(out / "campaign_test" / "manifest.json")
        self.unforced_test = [p for p in held_out if p.stem == "test_unforced"]
        self.test_files = [p for p in held_out if p.stem != "test_unforced"]
        if not self.unforced_test or not self.test_files:
            raise DataFileError(f"{out / 'campaign_test'}: a held-out episode failed (manifest.json says which); "
                                "run the demo again to retry it")
        return unforced, got["goal"]

    def campaigns(self) -> None:
        """The held-out set and the training campaign on the demo's pool, one stage: their episodes are submitted
        together, the held-out unforced continuation (the longest task) first, so that neither worker waits for
        one campaign's last episode."""
        base = replace(self.cfg, solver=replace(self.cfg.solver, threads=1))
        groups = {name: demo_campaign(self.opts.campaign, self.start, test, self.opts.campaign_scale, self.forced_len,
                                      self.unforced_len)
                  for name, test in (("campaign_test", True), ("campaign", False))}

        def run() -> dict:
            done = run_campaigns(base, [(specs, self.out / name) for name, specs in groups.items()],
                                 scheduler=self.pool.address, progress=self.opts.progress, log=self.log)
            return {name: {"files": [str(p) for p in c.files()]} for name, c in zip(groups, done)}
        self.camp = self.stages.run("campaigns", {name: [s.changes for s in specs] for name, specs in groups.items()}
                                    | {"base": base.to_dict()}, [self.start],
                                    [self.out / name / "manifest.json" for name in groups], run)

    def figures(self) -> None:
        """Channels and vorticity of the unforced and the first forced episode."""
        out = self.out

        def draw():
            for path in (self.start, self.forced_files[0]):
                with open_episode(path) as ep:
                    channels_figure(ep, ep.snapshots.shape[0] - 1, out / f"{path.stem}_channels.png")
                    vorticity_gif(ep, out / f"{path.stem}_vorticity.gif", max_frames=64)  # 4 shedding periods
            return {}
        self.stages.run("figures", {}, [self.start, self.forced_files[0]], [out / "unforced_vorticity.gif"], draw)

    def train_and_evaluate(self) -> tuple[dict, dict]:
        """Deep Koopman, DMD (and the baselines) on the unforced and on the forced data, DMD on time delays
        (``learn.hankel``) on the forced data too, each set then
        evaluated on its held-out episodes. Every budget is a count of work, the same on any machine:
        Deep Koopman's epochs, and for Takeishi and the VBF the optimiser updates Deep Koopman ran on the
        same data (a fair comparison: no network gets less training); train.max_minutes only caps."""
        cfg, base_learn, out, o = self.cfg, self.learn_cfg, self.out, self.opts
        kinds = ("koopman", "dmd") + (BASELINES if o.baselines else ())
        trained, evaluated, self.folders = {}, {}, {}
        for name, forced_model, data, test, horizons in (
                ("unforced", False, [self.start], self.unforced_test, base_learn.eval.horizons),
                ("forced", True, [out / "campaign" / "manifest.json", self.plaw], self.test_files, self.forced_h)):
            folders = self.folders[name] = {}
            # time delays: a model of the inputs' effect, linear, and with the config's mean-field terms (model.landau)
            set_kinds = kinds + ((("hdmd",) + (("hdmd_mf",) if base_learn.model.landau else ())) if forced_model else ())
            for kind in set_kinds:
                tc = base_learn.train  # the forced Deep Koopman model: the config's budget
                if kind == "koopman" and not forced_model:
                    tc = replace(tc, epochs=o.unforced_epochs)
                elif kind in BASELINES:  # as many updates as Deep Koopman on this data (trained first)
                    tc = replace(tc, epochs=max(tc.epochs, 1000), max_updates=trained[name]["updates"])
                model_cfg = replace(base_learn.model, forced=forced_model, **(
                    # one kind, two models: the linear delay model and the one with the config's mean-field terms
                    {"kind": "hdmd", "landau": base_learn.model.landau if kind == "hdmd_mf" else 0}
                    if kind.startswith("hdmd") else {"kind": kind}))
                lc = replace(base_learn, model=model_cfg, train=tc)
                folder = folders[kind] = out / (f"model_{name}" if kind == "koopman" else f"model_{name}_{kind}")
                stage = f"train_{name}" if kind == "koopman" else f"train_{name}_{kind}"
                trained[stage.removeprefix("train_")] = self.stages.run(
                    stage, {"learn": lc.to_dict(), "obs": cfg.observation.__dict__}, data, [folder / "model.pt"],
                    lambda: train_files(cfg, lc, data, folder, resume=(folder / "checkpoint.pt").exists(),
                                        device=o.device, progress=o.progress, restart_stale=True), code="learn")
            ec = replace(base_learn.eval, horizons=horizons)
            evaluated[name] = self.stages.run(
                f"eval_{name}", {"eval": ec.__dict__, "models": set_kinds}, [*folders.values(), *test],
                [out / f"eval_{name}" / "errors.csv"],
                lambda: evaluate_files(list(folders.values()), test, out / f"eval_{name}", ec, device=o.device),
                code="learn")
        return trained, evaluated

    def closed_loops(self) -> dict:
        """MPC with each model and the P-law at d*/2 and 2 d*: four loops on the pool at once; then the
        law on the centreline the MPC's inputs follow, and the MPC's exact feedback map."""
        jobs = [self.mpc_job("mpc", "koopman", self.mc), self.mpc_job("mpc_dmd", "dmd", self.mc_dmd)]
        jobs += [self.pcontrol_job(p, p) for p in PROBES[1:]]
        got = self.stages.run_group("closed_loops", jobs, self.pool)
        self.loops.update({"mpc": got["mpc"], "mpc_dmd": got["mpc_dmd"],
                           **{f"pcontrol {p}": got[f"pcontrol_{p}"] for p in PROBES[1:]}})
        mpc = self.out / "mpc"
        return self.stages.run("analysis", {"region": "centreline"}, [mpc / "episode.h5"], [mpc / "analysis.json"],
                           lambda: analyze(mpc, max_lag=min(8, (self.opts.control_steps - self.mc.history) // 3),
                                           law=True), code="control")

    def phases_and_law(self, analysis: dict) -> tuple[list[float], float, dict]:
        """On the pool at once: the law read off the MPC run, with its lag, in closed loop (does it
        suppress by itself?), and the same three controllers from the other start phases, each against
        its own reference; the spreads over the phases, and the P-laws' residuals on one figure.
        Ordered so that no job waits for a reference another job is simulating: the first run of each
        phase (it simulates the phase's reference), then the law (the demo's start: its reference
        exists), then the other runs of each phase."""
        cfg, out = self.cfg, self.out
        leads, period, _ = phase_leads(cfg, self.start, self.opts.starts)
        by_phase = []
        for j, lead in enumerate(leads[1:], 1):
            pcfg = replace(cfg, sim=replace(cfg.sim, initial=str(self.start), lead=lead))
            phase = [self.mpc_job(f"{name}_phase{j}", kind, m, pcfg, {"lead": lead}, figures=False)
                     for name, kind, m in (("mpc", "koopman", self.mc), ("mpc_dmd", "dmd", self.mc_dmd))]
            phase.append((f"pcontrol_d*_phase{j}", {"pcontrol": self.pc.__dict__, "lead": lead}, [self.start],
                          [out / f"pcontrol_dstar_phase{j}" / "summary.json"],
                          partial(loop_task, "pcontrol", pcfg, pc=self.pc, start=self.start,
                                  out_dir=out / f"pcontrol_dstar_phase{j}", probe="d*", cache=self.reference,
                                  figures=False),
                          "control"))
            by_phase.append(phase)
        law_job = self.pcontrol_job("mpc_law", [analysis["x_over_d"], analysis["y_over_d"]], analysis["gain"],
                                    analysis["lag"])
        jobs = [p[0] for p in by_phase] + [law_job] + [job for round_ in zip(*(p[1:] for p in by_phase)) for job in round_]
        got = self.with_drag(self.stages.run_group("closed_loop_phases_law", jobs, self.pool))
        self.loops["pcontrol mpc_law"] = got["pcontrol_mpc_law"]
        self.loops = self.with_drag(self.loops)
        spreads = {name: spread_of([first, *(got[f"{name}_phase{j}"] for j in range(1, len(leads)))])
                   for name, first in (("mpc", self.loops["mpc"]), ("mpc_dmd", self.loops["mpc_dmd"]),
                                       ("pcontrol_d*", self.loops["pcontrol d*"]))}
        for sp in spreads.values():  # the worst phase's verdict beside the numbers
            sp["verdict"] = spread_verdict(sp)
        if self.owns_pool:
            self.pool.close()
        pfolders = [Path(self.loops[f"pcontrol {p}"]["out"]) for p in (*PROBES, "mpc_law")]
        compare_figure(pfolders, out / "pcontrol_residuals.png",
                       labels=[*(f"P-law at {p}" for p in PROBES), "the law read off MPC"], title="proportional control")
        return leads, period, spreads

    def summary(self, validation: dict, unforced: dict, goal_info: dict, trained: dict, evaluated: dict,
                analysis: dict, leads: list[float], period: float, spreads: dict) -> dict:
        """summary.json (without the wall times and the answer): every number the report quotes."""
        cfg, o, loops = self.cfg, self.opts, self.loops
        eps = blockage_epsilon(cfg.flow.blockage, unforced["cd_mean"])
        solver = {"re": cfg.flow.re, "st": unforced["st"], "st_corrected": unforced["st"] / (1 + eps),
                  "cd_mean": unforced["cd_mean"], "cl_amplitude": unforced["cl_amplitude"], "mlups": unforced["mlups"]}
        prediction = {f"{kind}_{name}": res for name, r in evaluated.items() for kind, res in r["models"].items()}
        steady = ("lift_ratio", "residual_ratio", "max_abs_u", "u_mean", "abs_u_mean", "cl_mean", "cd_mean",
                  "cd_mean_reference", "cd_base", "drag_share", "u2_mean", "bound_fraction")
        keys = (*steady, "verdict", "controller_ms_per_step", "solver_ms_per_interval", "qp_failures", "r", "scale")
        for name in ("mpc", "mpc_dmd"):
            loops[name]["r"] = loops[name]["policy"]["r"]
            loops[name]["scale"] = loops[name]["policy"].get("scale", "step")
        law = loops["pcontrol mpc_law"]
        budget = {k: {x: r[x] for x in ("epochs", "stopped_by", "budget_cut")} for k, r in trained.items()}
        return {"machine": machine(), "windows": o.windows, "starts": o.starts, "leads": leads, "period": period,
                "spreads": spreads,
                "budget_cut": any(b["budget_cut"] for b in budget.values()), "budget": budget,
                "solver": solver, "validation": validation, "goal": {**goal_info, "goal_kind": o.goal},
                "prediction": prediction,
                "mpc": {k: loops["mpc"].get(k) for k in keys}, "mpc_dmd": {k: loops["mpc_dmd"].get(k) for k in keys},
                "analysis": {**{k: analysis[k] for k in ("d_star_behind_rear", "x_over_d", "y_over_d", "gain", "lag",
                                                         "score", "correlation", "region", "spectrum", "at_d_star")},
                             "near_ties": len(analysis["near_ties"]),
                             "law": {k: analysis["law"][k] for k in ("channel", "peak_x_over_d", "peak_y_over_d",
                                                                     "channel_share", "max_abs_deviation")},
                             "validation": {"lift_ratio": law["lift_ratio"], "residual_ratio": law["residual_ratio"],
                                            "u_mean": law["u_mean"], "cl_mean": law["cl_mean"],
                                            "verdict": verdict(law["lift_ratio"], law["residual_ratio"]),
                                            "suppresses": suppresses(law["lift_ratio"], law["residual_ratio"]),
                                            "steady": abs(law["u_mean"]) <= STEADY}},
                "pcontrol": {p: {k: loops[f"pcontrol {p}"].get(k) for k in (*steady, "verdict")} for p in PROBES},
                "pcontrol_mpc_law": {"probe_xy": law["probe_xy"], "gain": law["gain"], "lag": analysis["lag"],
                                     **{k: law.get(k) for k in steady}},
                "data": {"unforced": unforced, "campaign": self.camp["campaign"]["files"],
                         "campaign_test": self.camp["campaign_test"]["files"]},
                "training": {k: {x: r[x] for x in ("model", "epochs", "updates", "best_epoch", "val_loss", "stopped_by",
                                                   "budget_cut", "wall_s")} for k, r in trained.items()},
                "evaluation": {k: {"sequences": r["sequences"], "independent_sequences": r.get("independent_sequences"),
                                   "horizons": r["horizons"], "mean_field_from": r.get("mean_field_from")}
                               for k, r in evaluated.items()},
                "epochs": {"forced_koopman": self.learn_cfg.train.epochs, "unforced_koopman": o.unforced_epochs},
                "baselines": o.baselines,  # each trained to Deep Koopman's updates on its data set (training.*)
                "control_steps": o.control_steps, "campaign_scale": o.campaign_scale,
                "config": cfg.to_dict(), "learn_config": self.learn_cfg.to_dict(), "control_config": o.control.to_dict()}


def comparable(x, out: str = ""):
    """A summary without what may differ between two runs on the same inputs: times (``*_s``, ms),
    rates, the file size on disk, the run folder's name (``out``), the solver's thread count and
    the answer (its fifth line is the wall time)."""
    if isinstance(x, dict):
        return {k: comparable(v, out) for k, v in x.items()
                if not (any(t in k for t in ("wall", "mlups", "_ms", "ms_per")) or k.endswith("_s"))
                and k not in ("threads", "answer", "file_mb")}
    if isinstance(x, list):
        return [comparable(v, out) for v in x]
    if isinstance(x, float) and x != x:
        return "nan"  # NaN != NaN: compare it as a word
    return x.replace(out, "<out>") if out and isinstance(x, str) else x


def differences(a, b, path: str = "") -> list[str]:
    """Where two comparable summaries differ, as 'key.path: a != b' lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in differences(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path.lstrip('.')}: {a!r} != {b!r}"]


def leaves(x) -> int:
    return sum(map(leaves, x.values())) if isinstance(x, dict) else sum(map(leaves, x)) if isinstance(x, list) else 1


if __name__ == "__main__":  # python -m koop.demo A/summary.json B/summary.json: do two demos agree outside times?
    import sys

    a, b = (comparable(json.loads(Path(f).read_text())) for f in sys.argv[1:3])
    diff = differences(a, b)
    print("\n".join(diff) or f"the same: {leaves(a)} values outside wall times")
    sys.exit(1 if diff else 0)
