"""``koop study``: the loop past the paper - the demo at several Reynolds numbers, the best P-law of
a sensor x gain map at each, and one table across them (docs/control.md, "Past the paper").

Per config (one Reynolds number; folder ``re{Re}`` of the study):

1. the demo (``demo.run_demo``, cached and resumable, no baselines): the developed state, the control
   campaign, Deep Koopman, DMD and DMD on time delays, MPC with each and the paper's P-law (K = 0.4 at d*) from ``starts``
   phases, each against the uncontrolled run from the same phase;
2. ``sweep``: the P-law over ``sweep_x`` x ``sweep_gain`` from the developed state
   (``mpc.sweep.run_sweep``); its best cell (the one nearest to suppressing: min max(lift / 0.2, residual / 0.3));
3. ``best_plaw``: that cell from the same phases as the MPC (``mpc.spread.run_spread``); ``mpc_hdmd``: MPC
   with the demo's DMD on time delays (``learn.hankel``) from the same phases;
4. ``seed{s}`` (Reynolds numbers in ``seed_re``): the forced Deep Koopman model trained again with
   ``train.seed = s``, and its MPC from the same phases;
5. the levers (``expert_epochs``, ``aggregate_rounds`` with its branches, ``aggregate_mpc`` and
   ``aggregate_expert``) and, with ``bound``, ``bound{u}``: a second, labelled table at |u| <= bound (the map
   again, its best cell, and the MPC rows' models). Every MPC row carries its controller's share of the
   solver's time.

Then ``resolution``: the developed shedding at the highest Re at 20 cells per D and at each of
``resolution`` (St, mean C_D), so that the grid is shown to be fine enough where it matters most.
Files: ``summary.json`` (per Re: the flow check, each controller's spread and verdict; ``wall``: each Re's loop
time from nothing and in this run), ``study.md``
(the table), ``residual_vs_re.png``. Every stage is skipped when its inputs and code are unchanged.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

# matplotlib is imported where the figure is drawn (residual_figure): the study's stages run without it.

from koop.demo import GOALS, Stages, goal_config, goal_file, machine, run_demo
from koop.probe_study import PROBES, probe_points, probe_rounds, probe_spread, start_files
from koop.config import KoopConfig
from learn.pipeline import fitted_files, train_files
from mpc.config import CRITERION, margin, verdict
from mpc.loop import base_flow_cd, load_run_json
from mpc.run import run_mpc
from mpc.spread import SPREAD_KEYS, Pool, held_out_lead, run_spread, spread_of
from mpc.sweep import run_sweep
from taichi_cfd import validate as v
from taichi_cfd.config import ConfigError
from taichi_cfd.datafile import write_json_atomic, write_text_atomic
from taichi_cfd.episode import near_base, run_episode, run_steady
from taichi_cfd.figures import save_figure
from taichi_cfd.runtime import ensure_taichi
from taichi_cfd.signals import blockage_epsilon, williamson_st

CONTROLLERS = {"uncontrolled": "uncontrolled", "plaw_paper": "P-law K = 0.4 at d* (the paper's)",
               "plaw_best": "best P-law of the map", "mpc": "MPC, Deep Koopman", "mpc_dmd": "MPC, DMD",
               "mpc_hdmd": "MPC, DMD with time delays"}
EXPERT = ("mpc_expert", "MPC, Deep Koopman fine-tuned on the best P-law's runs")
AGGREGATED = ("mpc_aggregated", "MPC, Deep Koopman after data aggregation")
AGGREGATED_HDMD = ("mpc_hdmd_aggregated", "MPC, DMD with time delays after data aggregation")
# with aggregate_expert: the rounds' data hold the best P-law's phase runs too
AGGREGATED_EXPERT = ("mpc_aggregated_expert", "MPC, Deep Koopman after data aggregation with the best P-law's runs")
AGGREGATED_HDMD_EXPERT = ("mpc_hdmd_aggregated_expert",
                          "MPC, DMD with time delays after data aggregation with the best P-law's runs")
LQG = ("lqg", "LQG, identified near the base flow")
SAME_DATA = ("mpc_koopman_same_data", "MPC, Deep Koopman fine-tuned on the aggregation's data")
EXTRA = dict((EXPERT, AGGREGATED, AGGREGATED_HDMD, AGGREGATED_EXPERT, AGGREGATED_HDMD_EXPERT, SAME_DATA, PROBES,
              LQG))  # rows the options add
CLOSED_FORM = ("dmd", "hdmd")  # model kinds fitted in closed form: a round refits them, no init, no rate
# Mean drag of the unconfined cylinder, approx. (Henderson 1995, Phys. Fluids 7; large-domain DNS)
CD_REFERENCE = {100.0: "1.33-1.35 (Henderson 1995, approx.)"}


@dataclass(frozen=True)
class StudyOptions:
    """The study's budget beside each config's own (``koop study``'s options); checked on construction."""

    sweep_x: tuple[float, ...] = (1.32, 2.14, 3.0, 3.78)  # sensor x / D of the map (d*/2, d*, 3 D, 2 d*)
    sweep_gain: tuple[float, ...] = (0.2, 0.4, 0.8, 1.6)  # gains K of the map
    sweep_steps: int = 300  # intervals of each map case
    seeds: int = 1  # training seeds of the forced Deep Koopman model (the demo's is train.seed; more: +1, +2)
    seed_re: tuple[float, ...] = (60.0, 100.0)  # the Reynolds numbers that get the extra seeds
    lever_re: tuple[float, ...] = ()  # the Reynolds numbers that get the levers' rows (expert, aggregation); empty: every Re
    baselines_re: tuple[float, ...] = ()  # with demo["baselines"], the Reynolds numbers whose demo trains them; empty: every Re
    resolution: tuple[int, ...] = (30,)  # cells per D of the resolution check at the highest Re (empty: none)
    resolution_t: float = 200.0  # D/U of each resolution run (impulsive start, kick at 5 D/U)
    expert_epochs: int = 0  # > 0: the forced Deep Koopman model fine-tuned this many epochs with the best P-law's
    # phase runs in its data (the calm wake the controller must predict), and its MPC from the same phases
    aggregate_rounds: int = 0  # > 0: data aggregation in closed loop (``aggregate``, one epoch a round); the round
    # nearest to suppressing on its own run (phase 0) is then run from every phase
    aggregate_lr: tuple[float, ...] = ()  # the fine-tune's learning rates to try (each its own branch of rounds;
    # empty: train.lr); the pick is over every round of every rate, per training seed
    aggregate_model: str = "koopman"  # the model the rounds start from: the forced Deep Koopman model of each
    # training seed (fine-tuned a round), or "hdmd", the demo's DMD on time delays (refitted a round)
    aggregate_goals: tuple[str, ...] = ()  # the goals of the rounds' plain MPC runs to try (GOALS; each its own
    # branches, the pick over all of them; empty: the demo's goal). The picked round runs with the demo's goal.
    aggregate_mpc: str = "config"  # the MPC the picked round runs with from every phase: "config" (the config's,
    # e.g. offset-free) or "rounds" (the plain MPC the rounds ran and were picked by)
    aggregate_expert: bool = False  # the rounds' data also hold the best P-law's phase runs (states of a calmer
    # wake the model has not seen; its own folders and row, beside the plain aggregation's)
    aggregate_weight: int = 1  # every round's MPC episode stands this many times in the rounds' data (the refit
    # weighs the controlled flow's transitions so against the campaign's; folders ``*_w{n}`` when not 1)
    aggregate_dither: float = 0.0  # > 0: each round also runs its MPC with a seeded uniform dither in [-e, e]
    # (mpc.dither; repeat j's seeds 1000 j + round) and that run joins the rounds' data, so that the refit sees the
    # input's effect near the calmed flow, where the plain MPC's input is a function of the state; the plain run
    # still scores the round (folders ``*_d{e}``)
    centre: bool = False  # the rounds' delay model fitted about the Re's base flow (train.centre; goal "base"):
    # the goal is then the model's fixed point, not a state it must hold with a steady rotation
    repeats: int = 1  # independent repeats of the aggregation, each picked and reported alone (the worst decides)
    held_out: bool = False  # the rounds run from starts no reported phase uses: repeat j from lead (2 j + 1) T / (4 N)
    same_data: bool = False  # the demo's Deep Koopman model fine-tuned (one epoch) on the data of the aggregation's
    # picked round (campaign, P-law run, the rounds' runs), with its MPC from the phases: models compared on one data set
    lqg: bool = False  # a row of the LQG baseline (mpc.lqg) at every Re: identified on two episodes near the Re's
    # base flow (a chirp and random steps, |u| <= 0.02, ``near_base_snapshots`` each), from the demo's phases
    near_base_snapshots: int = 30  # snapshots of each identification episode (the instability grows meanwhile)
    probes: tuple[str, ...] = ()  # an MPC-from-probes row (koop.probe_study) seeing these points ("X,Y" in D, moved
    # to the nearest observation-grid node), after ``probe_rounds`` rounds of its own runs; empty: no such row
    probe_rounds: int = 16  # rounds of the probe MPC's own dithered runs before its final model is scored
    probe_dither: float = 0.02  # the dither's amplitude on those rounds' runs (probe_mpc.dither)
    bound: float | None = None  # a second, labelled table at |u| <= bound (mpc.u_max and pcontrol.u_max): the map
    # again and its best cell, MPC with the demo's Deep Koopman and delay models and with the aggregation's pick
    demo: dict = field(default_factory=dict)  # demo.DemoOptions fields for every Re (starts, goal, control_steps, ...)

    @property
    def aggregation_row(self) -> str:
        """The row the aggregation fills: by the model its rounds start from, and whether they see the P-law's runs."""
        hdmd = self.aggregate_model == "hdmd"
        if self.aggregate_expert:
            return (AGGREGATED_HDMD_EXPERT if hdmd else AGGREGATED_EXPERT)[0]
        return (AGGREGATED_HDMD if hdmd else AGGREGATED)[0]

    def __post_init__(self):
        if not self.sweep_x or not self.sweep_gain:
            raise ConfigError("study: the sensor x gain map needs at least one sensor x and one gain")
        if not all(math.isfinite(v) for v in (*self.sweep_x, *self.sweep_gain)):
            raise ConfigError("study: sensor positions and gains must be finite")
        if not all(math.isfinite(lr) and 0 < lr < 1 for lr in self.aggregate_lr):
            raise ConfigError(f"study: aggregate_lr {self.aggregate_lr} must lie in (0, 1) (a fine-tune's learning rate)")
        if self.aggregate_model not in ("koopman", "hdmd"):
            raise ConfigError(f"study: aggregate_model = {self.aggregate_model!r} is not koopman or hdmd")
        if any(g not in GOALS for g in self.aggregate_goals) or len(set(self.aggregate_goals)) < len(self.aggregate_goals):
            raise ConfigError(f"study: aggregate_goals {self.aggregate_goals} must be distinct, each one of "
                              f"{', '.join(GOALS)}")
        if self.aggregate_mpc not in ("config", "rounds"):
            raise ConfigError(f"study: aggregate_mpc = {self.aggregate_mpc!r} is not config or rounds")
        if self.aggregate_model == "hdmd" and self.aggregate_lr:
            raise ConfigError("study: aggregate_lr is for fine-tuning a network; the hdmd rounds refit in closed form")
        if not (isinstance(self.aggregate_weight, int) and 1 <= self.aggregate_weight <= 100):
            raise ConfigError(f"study: aggregate_weight = {self.aggregate_weight!r} must be an integer in 1..100 (the "
                              "times each MPC episode stands in the rounds' data)")
        if not (isinstance(self.aggregate_dither, (int, float)) and not isinstance(self.aggregate_dither, bool)
                and 0 <= self.aggregate_dither <= 0.42):
            raise ConfigError(f"study: aggregate_dither = {self.aggregate_dither!r} must be a number in [0, 0.42] (the "
                              "dither's amplitude on the rounds' data runs; 0: none)")
        if self.aggregate_dither and self.aggregate_model != "hdmd":
            raise ConfigError("study: aggregate_dither adds dithered runs to the rounds' refits: it needs "
                              "aggregate_model = \"hdmd\"")
        if self.expert_epochs < 0 or self.aggregate_rounds < 0:
            raise ConfigError(f"study: expert_epochs = {self.expert_epochs} and aggregate_rounds = "
                              f"{self.aggregate_rounds} must be >= 0 (0: no such row)")
        if self.bound is not None and not (math.isfinite(self.bound) and 0 < self.bound <= 3):
            raise ConfigError(f"study: bound = {self.bound} must lie in (0, 3] (the input bound of the second table; "
                              "the paper's is 0.42)")
        starts = self.demo.get("starts", 3)
        if not (isinstance(self.repeats, int) and 1 <= self.repeats <= 2 * starts):
            raise ConfigError(f"study: repeats = {self.repeats!r} must be a whole number in 1..{2 * starts} (twice the "
                              f"{starts} start phases: one held-out start between each two)")
        if self.repeats > 1 and not self.held_out:
            raise ConfigError(f"study: repeats = {self.repeats} repeats the rounds from other starts: set held_out = "
                              "true (repeat j's rounds from lead (2 j + 1) T / (4 N))")
        if self.centre and self.demo.get("goal", "base") != "base":
            raise ConfigError(f"study: centre = true fits the rounds about the base flow: it needs goal = \"base\" "
                              f"(not {self.demo.get('goal')!r})")
        if self.centre and self.aggregate_model != "hdmd":
            raise ConfigError("study: centre = true refits the rounds' delay model: it needs aggregate_model = \"hdmd\"")
        self._check_probes()
        if not (isinstance(self.near_base_snapshots, int) and self.near_base_snapshots >= 2):
            raise ConfigError(f"study: near_base_snapshots = {self.near_base_snapshots!r} must be an integer >= 2")
        if min(self.sweep_steps, self.seeds) < 1:
            raise ConfigError(f"study: sweep_steps = {self.sweep_steps} and seeds = {self.seeds} must be >= 1")
        if any(c < 10 or c > 80 for c in self.resolution) or not self.resolution_t > 50:
            raise ConfigError(f"study: resolution {self.resolution} must lie in 10..80 cells per D and resolution_t = "
                              f"{self.resolution_t} above 50 D/U (shedding must develop)")

    def _check_probes(self) -> None:
        """The probe row's refusals: its points, its goal (the base flow), its rounds and dither."""
        if self.probes and self.demo.get("goal", "base") != "base":
            raise ConfigError(f"study: probes: the probe MPC is fitted about the base flow and drives to it: it needs "
                              f"goal = \"base\" (not {self.demo.get('goal')!r})")
        if self.probes:
            from mpc.config import parse_probe

            for p in self.probes:
                parse_probe(p)
        if isinstance(self.probe_rounds, bool) or not isinstance(self.probe_rounds, int) or self.probe_rounds < 0:
            raise ConfigError(f"study: probe_rounds = {self.probe_rounds!r} must be a whole number >= 0")
        if isinstance(self.probe_dither, bool) or not (isinstance(self.probe_dither, (int, float))
                                                       and 0 <= self.probe_dither <= 0.42):
            raise ConfigError(f"study: probe_dither = {self.probe_dither!r} must be a number in [0, 0.42] (0: none)")


def rep_suffix(a: dict) -> str:
    """The folder suffix of an aggregation entry's repeat (none for the first)."""
    return f"_rep{a['repeat']}" if a.get("repeat") else ""


def hdmd_kind(o: StudyOptions) -> bool:
    """Whether the aggregation's rounds refit the delay model (``aggregate_model = "hdmd"``)."""
    return o.aggregate_model == "hdmd"


def base_file(folder: Path, cfg) -> Path | None:
    """The demo folder's base flow at the config's Re (its goal with goal = "base"), for the drag share; None without."""
    path = Path(folder) / goal_file("base", cfg.flow.re)
    return path if path.is_file() else None


def demo_runs(folder: Path, name: str, starts: int) -> list[Path]:
    """A demo's run folders of one controller, one per phase (``name``, then ``name_phase{j}``)."""
    return [folder / n for n in [name, *(f"{name}_phase{j}" for j in range(1, starts))]]


def demo_phases(folder: Path, starts: int) -> list[dict]:
    """The summaries of a demo's Deep Koopman MPC runs, one per phase (``mpc``, then ``mpc_phase{j}``)."""
    return [load_run_json(r) for r in demo_runs(folder, "mpc", starts)]


def phase_dirs(sp: dict) -> list[Path]:
    """The run folders of a spread's phases (``mpc.spread.run_spread``'s ``phases``)."""
    return [Path(p["out"]) for p in sp["phases"]]


def timing(runs: list[Path]) -> dict:
    """The controller's cost over closed-loop runs (folders with summary.json): ms per interval and its share of
    the solver's ms per interval in the same run, each median [min, max] - the ratio, not the ms, compares machines."""
    s = [load_run_json(r) for r in runs]
    return {"controller_ms": _median_range([x["controller_ms_per_step"] for x in s]),
            "controller_share": _median_range([x["controller_ms_per_step"] / x["solver_ms_per_interval"] for x in s])}


def worst_repeat(sps: list[dict], row: dict, repeats: int) -> dict:
    """Every repeat must pass: the largest lift and residual ratios over the repeats' phases (``sps``, one spread
    each) and their verdict with the row's median drag share, which becomes the row's verdict."""
    worst = {x: max(sp["spread"][x]["max"] for sp in sps) for x in ("lift_ratio", "residual_ratio")}
    row["verdict"] = verdict(worst["lift_ratio"], worst["residual_ratio"], (row.get("drag_share") or {}).get("median"))
    return {**worst, "verdict": row["verdict"], "repeats": repeats}


def pooled_row(sps: list[dict]) -> dict:
    """One table row from spreads of the same controller (one per training seed; each with ``spread`` and its
    ``phases``): ``over_seeds`` of them and the controller's ``timing`` over every phase run, and the row
    (the pooled spread, the verdict of the seeds' worst phases, the timing)."""
    runs = [{x: p.get(x) for x in SPREAD_KEYS} for sp in sps for p in sp["phases"]]
    pooled = over_seeds([sp["spread"] for sp in sps], runs)
    t = timing([d for sp in sps for d in phase_dirs(sp)])
    return {**pooled, "row": {**pooled["pooled"], "verdict": pooled["verdict"], **t}}


def _median_range(values: list[float]) -> dict:
    return {"median": float(np.median(values)), "min": float(np.min(values)), "max": float(np.max(values))}


def flow_check(re: float, solver: dict, blockage: float) -> dict:
    """St and mean C_D of the developed state against Williamson's St fit, blockage-corrected as at Re 50
    (docs/solver.md): St_c = St / (1 + eps) against the fit at Re_eff = Re (1 + eps), C_D,c = C_D / (1 + eps)^2."""
    eps = blockage_epsilon(blockage, solver["cd_mean"])
    ref = williamson_st(re * (1 + eps))
    return {"re": re, "re_effective": re * (1 + eps), "st": solver["st"], "st_corrected": solver["st_corrected"],
            "st_williamson": ref, "st_error": solver["st_corrected"] / ref - 1, "cd_mean": solver["cd_mean"],
            "cd_corrected": solver["cd_mean"] / (1 + eps) ** 2, "cd_reference": CD_REFERENCE.get(re, "n/a"),
            "cl_amplitude": solver["cl_amplitude"], "blockage_eps": eps}


class Study:
    """One study run: ``run`` calls ``one_re`` per config, then the resolution check and the summary."""

    def __init__(self, configs: list[tuple[str, KoopConfig]], out: Path, opts: StudyOptions,
                 log: Callable[[str], None] = print, progress: bool = True):
        if not configs:
            raise ConfigError("study: give at least one config")
        res = [k.sim.flow.re for _, k in configs]
        if len(set(res)) != len(res):
            raise ConfigError(f"study: two configs at the same Reynolds number ({res}); one per Re")
        first = configs[0][1].sim
        if any((replace(k.sim.flow, re=first.flow.re), k.sim.observation) != (first.flow, first.observation)
               for _, k in configs):
            raise ConfigError("study: the configs differ in more than the Reynolds number (grid or observation); "
                              "the table compares Reynolds numbers, so only flow.re and the start file may differ")
        for name in ("lever_re", "baselines_re"):
            if set(getattr(opts, name)) - set(res):
                raise ConfigError(f"study: {name} {getattr(opts, name)} names a Reynolds number no config has "
                                  f"(the configs': {res}; --{name.replace('_', '-')})")
        self.configs, self.out, self.opts, self.log, self.progress = configs, Path(out), opts, log, progress
        self.out.mkdir(parents=True, exist_ok=True)
        self.stages = Stages(self.out, log, tag="study")

    def run(self) -> dict:
        # one Dask pool for every Re: each demo's campaigns and closed loops, the maps, every spread
        # (its workers keep their compiled kernels from one stage to the next)
        self.pool = Pool(self.configs[0][1].sim.solver.threads)
        try:
            per_re, wall = {}, {}
            for name, k in self.configs:
                re, t0 = f"{k.sim.flow.re:g}", time.perf_counter()
                per_re[re], demo_s = self.one_re(name, k)
                wall[re] = self.loop_wall(re, demo_s, time.perf_counter() - t0)
            resolution = self.resolution()
        finally:
            self.pool.close()
        summary = {"machine": machine(), "criterion": CRITERION, "re": per_re, "wall": wall, "resolution": resolution,
                   "options": {k: v for k, v in self.opts.__dict__.items()}, "controllers": CONTROLLERS}
        summary["figure"] = str(residual_figure(summary, self.out / "residual_vs_re.png"))
        write_json_atomic(self.out / "summary.json", summary)
        write_text_atomic(self.out / "study.md", report(summary))
        return summary

    def one_re(self, name: str, k: KoopConfig) -> tuple[dict, float]:
        """The Re's row of the summary, and its demo's wall time as if every stage had run (``loop_wall``)."""
        cfg, o, re = k.sim, self.opts, k.sim.flow.re
        folder = self.out / f"re{re:g}"
        self.log(f"[study] Re {re:g} ({name}): the demo -> {folder}")
        baselines = o.demo.get("baselines", False) and (not o.baselines_re or re in o.baselines_re)
        d = run_demo(cfg, k.learn, folder, log=self.log, pool=self.pool, control=k.control, campaign=k.campaign,
                     progress=self.progress, **{**o.demo, "baselines": baselines})
        start, starts, steps = folder / "unforced.h5", d["starts"], d["control_steps"]
        pc = replace(k.control.pcontrol, steps=steps)
        sweep, best = self.map_and_best(k, folder, pc, starts, folder, f"re{re:g}")
        b = sweep["best_case"]
        phases = demo_phases(folder, starts)
        refs = [p["cl_mean_reference"] for p in phases]  # each phase's uncontrolled run
        cd_unc = _median_range([p["cd_mean_reference"] for p in phases])
        rows = {"uncontrolled": {"verdict": "does not suppress", "cl_mean": _median_range(refs), "cd_mean": cd_unc,
                                 **{x: _median_range([v]) for x, v in (("lift_ratio", 1.0), ("residual_ratio", 1.0),
                                    ("max_abs_u", 0.0), ("u_mean", 0.0), ("abs_u_mean", 0.0), ("drag_share", 0.0),
                                    ("u2_mean", 0.0), ("bound_fraction", 0.0))}},
                "plaw_paper": d["spreads"]["pcontrol_d*"], "plaw_best": {**best["spread"], "verdict": best["verdict"]},
                "mpc": {**d["spreads"]["mpc"], **timing(demo_runs(folder, "mpc", starts))},
                "mpc_dmd": {**d["spreads"]["mpc_dmd"], **timing(demo_runs(folder, "mpc_dmd", starts))},
                "mpc_hdmd": self.delay_mpc(k, folder, d)}
        seeds = self.seeds(k, folder, d) if re in o.seed_re and o.seeds > 1 else None
        if seeds:
            rows["mpc"] = seeds.pop("row")
        levers = not o.lever_re or re in o.lever_re
        best_runs = [r / "episode.h5" for r in phase_dirs(best)]  # the best P-law's phase runs (the levers' data)
        if o.expert_epochs and levers:
            rows[EXPERT[0]] = self.expert(k, folder, d, best_runs)
        aggregation = self.aggregated(k, folder, d, best_runs if o.aggregate_expert else []) \
            if o.aggregate_rounds and levers else None
        if aggregation:
            rows[o.aggregation_row] = aggregation.pop("row")
            if o.same_data:
                rows[SAME_DATA[0]] = self.same_data(k, folder, d, aggregation)
        probes = self.probes_row(k, folder, d, aggregation) if o.probes and levers else None
        if probes:
            rows[PROBES[0]] = probes.pop("row")
        bound = self.larger_bound(k, folder, d, pc, aggregation) if o.bound is not None else None
        if o.lqg:
            rows[LQG[0]] = self.lqg(k, folder, d)
        base = base_file(folder, cfg)
        flow = {**flow_check(re, d["solver"], cfg.flow.blockage), "cd_base": base_flow_cd(cfg, base)}
        return {"config": name, "folder": str(folder), "flow": flow,
                "starts": starts, "control_steps": steps, "goal": d["goal"].get("goal_kind", "re45"),
                "sweep": {"best_case": b, "cases": sweep["cases"], "suppressing_cases": sweep["suppressing_cases"],
                          "figure": sweep["figure"]},
                "controllers": rows, "seeds": seeds, "aggregation": aggregation, "probes": probes, "bound": bound,
                "mpc_r": d["mpc"]["r"], "controller_ms_per_step": d["mpc"]["controller_ms_per_step"],
                "solver_ms_per_interval": d["mpc"]["solver_ms_per_interval"]}, d["wall_s"]["all_stages"]

    def loop_wall(self, re: str, demo: float, elapsed: float) -> dict:
        """The Re's loop time: ``elapsed`` in this run (a skipped stage costs ~0) and ``from_nothing_s``: the demo's
        stages as if every one had run now (``Stages.full_wall``) plus the study's stages of this Re that this run
        ran or skipped, each at the wall time recorded when it ran (so under the load of that moment); ``demo``: the
        demo's ``full_wall``."""
        study = sum(self.stages.done[n]["wall_s"] for n in self.stages.wall if n.startswith(f"re{re}_"))
        return {"elapsed_s": elapsed, "demo_s": demo, "study_s": study, "from_nothing_s": demo + study}

    def map_and_best(self, k: KoopConfig, folder: Path, pc, starts: int, out: Path, tag: str) -> tuple[dict, dict]:
        """The P-law over sweep_x x sweep_gain from the developed state (``OUT/sweep``) and its best cell - the one
        nearest to suppressing - from the demo's ``starts`` phases (``OUT/best_plaw``), each a cached stage."""
        o, cfg, start = self.opts, k.sim, folder / "unforced.h5"
        sweep = self.stages.run(f"{tag}_sweep", {"x": o.sweep_x, "gain": o.sweep_gain, "steps": o.sweep_steps,
                                                 "pcontrol": pc.__dict__}, [start], [out / "sweep" / "sweep.json"],
                                lambda: run_sweep(cfg, replace(pc, steps=o.sweep_steps), start, np.array(o.sweep_x),
                                                  np.array(o.sweep_gain), out / "sweep", scheduler=self.pool.address,
                                                  progress=self.progress, log=self.log), code="control")
        b = sweep["best_case"]
        best = self.stages.run(f"{tag}_best_plaw", {"best": b, "pcontrol": pc.__dict__, "starts": starts}, [start],
                               [out / "best_plaw" / "spread.json"],
                               lambda: run_spread("pcontrol", cfg, starts, start, out / "best_plaw", pc=pc,
                                                  gain=b["gain"], probe=(b["x"], sweep["y"]), progress=self.progress,
                                                  scheduler=self.pool.address, cache=folder / "reference",
                                                  base=base_file(folder, cfg)).to_dict(),
                               code="control")
        return sweep, best

    def larger_bound(self, k: KoopConfig, folder: Path, d: dict, pc, aggregation: dict | None) -> dict:
        """The second table, at |u| <= bound (``OUT/bound{u}``): the map run again with pcontrol.u_max = bound and
        its best cell from the phases; MPC with mpc.u_max = bound and the demo's Deep Koopman model, its DMD on time
        delays and, with aggregation, each seed's picked model (the rounds themselves ran at the config's bound).
        Not the fair comparison of the first table (the paper's bound): it measures how much the bound limits."""
        u, re = self.opts.bound, k.sim.flow.re
        out, tag = folder / f"bound{u:g}", f"re{re:g}_bound{u:g}"
        pc = replace(pc, u_max=u)
        mc = replace(k.control.mpc, steps=d["control_steps"], u_max=u)
        goal, starts = Path(d["goal"]["path"]), d["starts"]
        sweep, best = self.map_and_best(k, folder, pc, starts, out, tag)
        rows = {"plaw_best": {**best["spread"], "verdict": best["verdict"]}}
        for name, model in (("mpc", folder / "model_forced"), ("mpc_hdmd", folder / "model_forced_hdmd")):
            sp = self.mpc_spread(f"{tag}_{name}", k.sim, mc, model, goal, folder, out / name, starts)
            rows[name] = {**sp["spread"], "verdict": sp["verdict"], **timing(phase_dirs(sp))}
        if aggregation:
            final, x_mpc = self.final_mpc(mc)
            sps = [self.mpc_spread(f"{tag}_aggregated_seed{a['seed']}{x_mpc}", k.sim, final,
                                   Path(a["rounds"][a["picked_index"]]["model"]), goal, folder,
                                   out / f"aggregated_seed{a['seed']}{rep_suffix(a)}{x_mpc}", starts)
                   for a in aggregation["per_seed"]]
            rows[self.opts.aggregation_row] = {**pooled_row(sps)["row"], "final_mpc": self.opts.aggregate_mpc,
                                                "weight": self.opts.aggregate_weight}
        return {"u_max": u, "controllers": rows, "sweep": {"best_case": sweep["best_case"], "cases": sweep["cases"],
                                                           "figure": sweep["figure"]}}

    def seeds(self, k: KoopConfig, folder: Path, d: dict) -> dict:
        """The forced Deep Koopman model with train.seed + s (s = 1..seeds-1, the demo's is s = 0), each with its
        MPC spread; pooled over seeds and phases, and the worst phase's ratios per seed with their median."""
        cfg, base_learn, o = k.sim, k.learn, self.opts
        data = [folder / "campaign" / "manifest.json", folder / "pcontrol_dstar" / "episode.h5"]
        mc = replace(k.control.mpc, steps=d["control_steps"])
        goal = Path(d["goal"]["path"])
        sps = [{"spread": d["spreads"]["mpc"], "phases": demo_phases(folder, d["starts"])}]  # seed 0: the demo's
        for s, model in enumerate(self.seed_models(k, folder)[1:], 1):
            lc = replace(base_learn, model=replace(base_learn.model, kind="koopman", forced=True),
                         train=replace(base_learn.train, seed=base_learn.train.seed + s))
            self.stages.run(f"re{cfg.flow.re:g}_seed{s}_train", {"learn": lc.to_dict(), "obs": cfg.observation.__dict__},
                        data, [model / "model.pt"],
                        lambda: train_files(cfg, lc, data, model, resume=(model / "checkpoint.pt").exists(),
                                            progress=self.progress, restart_stale=True), code="learn")
            sp = self.mpc_spread(f"re{cfg.flow.re:g}_seed{s}_mpc", cfg, mc, model, goal, folder,
                                 folder / f"seed{s}" / "mpc", d["starts"])
            sps.append(sp)
        return {"seeds": o.seeds, **pooled_row(sps)}

    def seed_models(self, k: KoopConfig, folder: Path) -> list[Path]:
        """The forced Deep Koopman models of this Re: the demo's (seed 0), then ``seed{s}`` where the seeds ran."""
        extra = range(1, self.opts.seeds) if k.sim.flow.re in self.opts.seed_re else ()
        return [folder / "model_forced", *(folder / f"seed{s}" / "model_forced" for s in extra)]

    def expert(self, k: KoopConfig, folder: Path, d: dict, episodes: list[Path]) -> dict:
        """The demo's forced Deep Koopman model fine-tuned ``expert_epochs`` with ``episodes`` (the best
        P-law's runs) beside its data, then its MPC spread from the demo's phases."""
        cfg, re, o = k.sim, k.sim.flow.re, self.opts
        data = [folder / "campaign" / "manifest.json", folder / "pcontrol_dstar" / "episode.h5", *episodes]
        lc = replace(k.learn, train=replace(k.learn.train, epochs=o.expert_epochs))
        init, model = folder / "model_forced", folder / "expert" / "model_forced"
        self.stages.run(f"re{re:g}_expert_train", {"learn": lc.to_dict(), "init": str(init)}, [*data, init],
                    [model / "model.pt"], lambda: train_files(cfg, lc, data, model, init=init, progress=self.progress),
                    code="learn")
        mc, goal = replace(k.control.mpc, steps=d["control_steps"]), Path(d["goal"]["path"])
        sp = self.mpc_spread(f"re{re:g}_expert_mpc", cfg, mc, model, goal, folder, folder / "expert" / "mpc", d["starts"])
        return {**sp["spread"], "verdict": sp["verdict"], **timing(phase_dirs(sp))}

    def aggregated(self, k: KoopConfig, folder: Path, d: dict, expert: list[Path] = ()) -> dict:
        """``aggregate_rounds`` rounds of data aggregation from each training seed's forced Deep Koopman model
        (the plain MPC's runs), one branch per fine-tune rate of ``aggregate_lr`` and goal of ``aggregate_goals``
        (the goal of the rounds' runs: the data the fine-tune sees); per seed the round nearest to suppressing on
        its own run (min max(lift / 0.2, residual / 0.3)) over every branch, then from every phase with the
        config's MPC and the demo's goal; pooled over seeds as ``seeds`` pools them (the verdict: median of the
        worst phases). ``aggregate_model = "hdmd"``: the rounds start from the demo's DMD on time delays and
        refit it (one model). ``expert`` (the best P-law's runs): episodes added to every round's data, in
        folders and stages of their own (``aggregate_expert``, ``aggregate_hdmd_expert``, ``*_expert``).
        ``repeats`` R > 1: the whole aggregation R times, repeat j's rounds from their own start (``held_out``:
        lead (2 j + 1) T / (4 N), none of the N reported phases), each picked and reported alone; the verdict is
        then the worst repeat's (every repeat must pass)."""
        o = self.opts
        hdmd = hdmd_kind(o)
        # the demo's linear delay model (model_forced_hdmd), refitted: no mean-field terms whatever the config's landau
        learn = replace(k.learn, model=replace(k.learn.model, kind="hdmd", landau=0)) if hdmd else k.learn
        if o.centre:  # the refits about the base flow (the demo's goal): c = 0 is the goal and a fixed point
            learn = replace(learn, train=replace(learn.train, centre=str(d["goal"]["path"])))
        models = [folder / "model_forced_hdmd"] if hdmd else self.seed_models(k, folder)
        per_seed, sps = [], []
        for j in range(o.repeats):
            lead = held_out_lead(k.sim, folder / "unforced.h5", d["starts"], j, period=d.get("period")) \
                if o.held_out else 0.0  # between the demo's reported phases (its period)
            for s, model in enumerate(models):
                entry, sp = self.aggregation_branch(k, folder, d, expert, learn, s, model, j, lead)
                per_seed.append(entry)
                sps.append(sp)
        pooled = pooled_row(sps)
        row = {**pooled["row"], "final_mpc": o.aggregate_mpc, "weight": o.aggregate_weight}
        out = {"per_seed": per_seed, "worst_phase": pooled["worst_phase"]}
        if o.repeats > 1:  # every repeat must pass: the verdict of the worst repeat's worst phase
            out["worst_repeat"] = worst_repeat(sps, row, o.repeats)
        return {**out, "row": row}

    def aggregation_branch(self, k: KoopConfig, folder: Path, d: dict, expert, learn, s: int, model: Path,
                           rep: int, lead: float) -> tuple[dict, dict]:
        """One seed's (and repeat's) rounds, its pick and the pick's runs from every reported phase."""
        cfg, re, o = k.sim, k.sim.flow.re, self.opts
        mc, goal, start = replace(k.control.mpc, steps=d["control_steps"]), Path(d["goal"]["path"]), folder / "unforced.h5"
        own = d["goal"].get("goal_kind", "re45")  # the demo's goal: its branches keep the folders they always had
        goals = {g: goal if g == own else self.goal_state(k, folder, g) for g in o.aggregate_goals or (own,)}
        data = [folder / "campaign" / "manifest.json", folder / "pcontrol_dstar" / "episode.h5", *expert]
        w = o.aggregate_weight
        x = ("_expert" if expert else "") + (f"_w{w}" if w != 1 else "") + ("_centred" if o.centre else "") + \
            ("_held" if o.held_out else "") + (f"_d{o.aggregate_dither:g}" if o.aggregate_dither else "") + \
            (f"_rep{rep}" if rep else "")
        final, x_mpc = self.final_mpc(mc)
        out = folder / (("aggregate_hdmd" if hdmd_kind(o) else "aggregate") + x) if s == 0 else \
            folder / f"seed{s}" / f"aggregate{x}"
        tag = (f"re{re:g}_aggregate_hdmd{x}" if hdmd_kind(o) else f"re{re:g}_aggregate{x}") if s == 0 else \
            f"re{re:g}_seed{s}_aggregate{x}"
        # the rounds' data come from the plain MPC (the paper's prediction); the round picked then runs with
        # the config's MPC (e.g. mpc.disturbance = true: offset-free, docs/control.md "Past the paper")
        rounds = []
        for g, g_path in goals.items():
            g_out, g_tag = (out, tag) if g == own else (out / f"goal_{g}", f"{tag}_goal_{g}")
            for n, lr in enumerate(o.aggregate_lr or (None,)):
                branch = aggregate(cfg, learn, replace(mc, disturbance=False), data, model, g_path, start, g_out,
                                   o.aggregate_rounds, stages=self.stages, progress=self.progress,
                                   name=g_tag, cache=folder / "reference", lr=lr, weight=w, lead=lead,
                                   dither=o.aggregate_dither, dither_seed=1000 * rep)
                rounds += branch if n == 0 else branch[1:]  # a goal's round 0 (the seed's own model): once
        pick = min(rounds, key=lambda r: (margin(r.lift_ratio, r.residual_ratio), r.round))
        picked_goal = next(g for g, p in goals.items() if str(p) == pick.goal)
        # the round's goal joins the stage's settings only when it is not the demo's (earlier runs stay cached)
        sp = self.mpc_spread(f"{tag}_mpc{x_mpc}", cfg, final, Path(pick.model), goal, folder, out / f"mpc{x_mpc}",
                             d["starts"],
                             {"round": pick.round, "lr": pick.lr, **({} if picked_goal == own else
                                                                      {"round_goal": picked_goal})})
        entry = {"seed": s, "repeat": rep, "lead": lead, "rounds": [r.__dict__ for r in rounds], "picked": pick.round,
                 "picked_lr": pick.lr, "picked_goal": picked_goal, "picked_index": rounds.index(pick),
                 "spread": sp["spread"], "verdict": sp["verdict"]}
        return entry, sp

    def probes_row(self, k: KoopConfig, folder: Path, d: dict, aggregation: dict | None) -> dict:
        """MPC from ``probes`` (koop.probe_study): each repeat's rounds from its own start and its final model from
        the demo's phases; the row pooled over the repeats, the worst repeat's worst phase deciding the verdict."""
        o, cfg, re = self.opts, k.sim, k.sim.flow.re
        base, start, cache = Path(d["goal"]["path"]), folder / "unforced.h5", folder / "reference"
        xy = probe_points(cfg.observation, o.probes)
        pc = replace(k.control.probe_mpc, centre=True, steps=d["control_steps"])
        files = start_files(folder, aggregation)
        sps, reps = [], []
        for rep in range(o.repeats):
            lead = held_out_lead(cfg, start, d["starts"], rep, period=d.get("period")) if o.held_out else 0.0
            kind = f"{len(xy)}probes" + ("" if pc.channel == "v" else f"_{pc.channel}")  # the keys hold the points
            out, tag = folder / "probe_mpc" / kind / f"rep{rep}", f"re{re:g}_probe_mpc_{kind}_rep{rep}"
            rounds, data = probe_rounds(self.stages, cfg, pc, files, start, base, xy, out, o.probe_rounds,
                                        o.probe_dither, 1000 * rep, lead, tag, cache, self.progress)
            sp = probe_spread(self.stages, self.pool, cfg, pc, data, start, base, xy, out / "loops", d["starts"],
                              f"{tag}_loops", cache, self.progress)
            sps.append(sp)
            reps.append({"repeat": rep, "lead": lead, "rounds": rounds, "spread": sp["spread"], "verdict": sp["verdict"]})
        row = {**pooled_row(sps)["row"], "probes": xy.tolist(), "rounds": o.probe_rounds}
        worst = worst_repeat(sps, row, o.repeats)
        return {"row": row, "per_repeat": reps, "probes": xy.tolist(), "files": len(files), "worst_repeat": worst}

    def same_data(self, k: KoopConfig, folder: Path, d: dict, aggregation: dict) -> dict:
        """The demo's forced Deep Koopman model fine-tuned for one epoch on the files the aggregation's pick (seed 0,
        repeat 0) was fitted on, and its MPC (the config's) from the demo's phases: Deep Koopman beside the delay
        model on the same data."""
        a = aggregation["per_seed"][0]
        picked = Path(a["rounds"][a["picked_index"]]["model"])
        files = fitted_files(picked)
        cfg, re = k.sim, k.sim.flow.re
        lc = replace(k.learn, model=replace(k.learn.model, kind="koopman", forced=True),
                     train=replace(k.learn.train, epochs=1))
        init, model = folder / "model_forced", folder / "same_data" / "model"
        self.stages.run(f"re{re:g}_same_data_train", {"learn": lc.to_dict(), "init": str(init)}, [*files, init],
                        [model / "model.pt"],
                        lambda: train_files(cfg, lc, files, model, init=init, progress=self.progress,
                                            restart_stale=True), code="learn")
        mc = replace(k.control.mpc, steps=d["control_steps"])
        sp = self.mpc_spread(f"re{re:g}_same_data_mpc", cfg, mc, model, Path(d["goal"]["path"]), folder,
                             folder / "same_data" / "mpc", d["starts"])
        return {**sp["spread"], "verdict": sp["verdict"], **timing(phase_dirs(sp)), "files": len(files),
                "from_round": a["picked"]}

    def final_mpc(self, mc):
        """The MPC the aggregation's picked round runs with from every phase, and the suffix of its stage and folder:
        the config's (``aggregate_mpc = "config"``, no suffix), or the plain MPC its rounds ran (``"rounds"``)."""
        return (mc, "") if self.opts.aggregate_mpc == "config" else (replace(mc, disturbance=False), "_plain")

    def goal_state(self, k: KoopConfig, folder: Path, kind: str) -> Path:
        """A goal state of ``kind`` the demo did not make (``demo.goal_config``), as a stage of the study."""
        path = folder / goal_file(kind, k.sim.flow.re)
        g_cfg, sfd = goal_config(k.sim, kind)
        self.stages.run(f"re{k.sim.flow.re:g}_goal_{kind}", {**g_cfg.to_dict(), "sfd": sfd}, [], [path],
                        lambda: run_steady(g_cfg, path, sfd=sfd, progress=self.progress))
        return path

    def delay_mpc(self, k: KoopConfig, folder: Path, d: dict) -> dict:
        """MPC with the demo's DMD on time delays (``model_forced_hdmd``, ``learn.hankel``) from the demo's
        phases, with the config's MPC as the demo's DMD MPC runs it."""
        mc = replace(k.control.mpc, steps=d["control_steps"])
        sp = self.mpc_spread(f"re{k.sim.flow.re:g}_mpc_hdmd", k.sim, mc, folder / "model_forced_hdmd",
                             Path(d["goal"]["path"]), folder, folder / "mpc_hdmd", d["starts"])
        return {**sp["spread"], "verdict": sp["verdict"], **timing(phase_dirs(sp))}

    def lqg(self, k: KoopConfig, folder: Path, d: dict) -> dict:
        """The LQG baseline from the demo's phases (OUT/lqg): the Re's base flow (the demo's goal with goal "base",
        else made here by SFD as the demo makes it), two identification episodes from it (``near_base``: a chirp and
        random steps at |u| <= 0.02, ``near_base_snapshots`` each), and the LQG identified on them, each a stage."""
        cfg, tag, out, o = k.sim, f"re{k.sim.flow.re:g}", folder / "lqg", self.opts
        base = folder / goal_file("base", cfg.flow.re)
        if not base.is_file():
            base_cfg, _ = goal_config(cfg, "base")
            self.stages.run(f"{tag}_lqg_base", base_cfg.to_dict(), [], [base],
                            lambda: run_steady(base_cfg, base, sfd=True, progress=self.progress).to_dict(), code="sim")
        files = []
        for name, forcing in (("near_chirp", {}), ("near_steps", {"kind": "steps", "seed": 5})):
            c = near_base(replace(cfg, sim=replace(cfg.sim, snapshots=o.near_base_snapshots),
                                  forcing=replace(cfg.forcing, **forcing)), base)
            path = out / f"{name}.h5"
            self.stages.run(f"{tag}_lqg_{name}", c.to_dict(), [base], [path],
                            lambda c=c, path=path: run_episode(c, path, progress=self.progress).to_dict(), code="sim")
            files.append(path)
        lc, start = replace(k.control.lqg, steps=d["control_steps"]), folder / "unforced.h5"
        sp = self.stages.run(f"{tag}_lqg", {"lqg": lc.__dict__, "starts": d["starts"]}, [*files, base, start],
                             [out / "loops" / "spread.json"],
                             lambda: run_spread("lqg", cfg, d["starts"], start, out / "loops", lc=lc, files=files,
                                                base=base, progress=self.progress, scheduler=self.pool.address,
                                                cache=folder / "reference").to_dict(),
                             code="control")
        return {**sp["spread"], "verdict": sp["verdict"], **timing(phase_dirs(sp))}

    def mpc_spread(self, stage: str, cfg, mc, model: Path, goal: Path, folder: Path, out: Path, starts: int,
                   settings: dict | None = None) -> dict:
        """The cached stage of MPC with ``model`` from the demo's ``starts`` phases (its references shared)."""
        start = folder / "unforced.h5"
        return self.stages.run(stage, {"mpc": mc.__dict__, "starts": starts, **(settings or {})}, [model, goal, start],
                           [out / "spread.json"],
                           lambda: run_spread("mpc", cfg, starts, start, out, mc=mc, model_dir=model, goal=goal,
                                              progress=self.progress, scheduler=self.pool.address,
                                              cache=folder / "reference").to_dict(),
                           code="control")

    def resolution(self) -> dict | None:
        """St and C_D of the developed shedding at the highest Re at 20 cells per D and at ``resolution``,
        the runs side by side on the pool."""
        if not self.opts.resolution:
            return None
        name, k = max(self.configs, key=lambda c: c[1].sim.flow.re)
        cells = sorted({k.sim.flow.cells_per_d, *self.opts.resolution})
        t_end = self.opts.resolution_t
        grids = {c: replace(k.sim, flow=replace(k.sim.flow, cells_per_d=c)) for c in cells}
        got = self.stages.run_group("resolution", [(f"resolution_{c}", {"sim": g.to_dict(), "t_end": t_end}, [], [],
                                                    partial(resolution_task, g, t_end), "sim")
                                                   for c, g in grids.items()], self.pool)
        runs = {f"{c}": got[f"resolution_{c}"] for c in cells}
        ref = runs[f"{cells[-1]}"]
        return {"re": k.sim.flow.re, "t_end": t_end, "runs": runs,
                "st_change": {c: r["st"] / ref["st"] - 1 for c, r in runs.items()},
                "cd_change": {c: r["cd_mean"] / ref["cd_mean"] - 1 for c, r in runs.items()}}


def resolution_task(cfg, t_end: float) -> dict:
    """One run of the resolution check on a pool worker (one solver thread, as every task): the developed
    shedding's St, C_D and lift amplitude after an impulsive start and ``t_end`` D/U."""
    cfg = replace(cfg, solver=replace(cfg.solver, threads=1))
    ensure_taichi(cfg.solver.arch, 1, cfg.solver.precision)
    _, _, top = v.saturated_shedding(cfg, t_end=t_end, progress=False)
    return {x: top[x] for x in ("st", "st_corrected", "cd_mean", "cl_amplitude", "mlups", "cells")}


@dataclass(frozen=True)
class AggregationRound:
    """One round of data aggregation: the MPC run with the model of the round before, the model after."""

    round: int
    model: str  # the model this round's MPC used
    run: str  # its closed-loop run folder (episode.h5 joins the training data)
    lift_ratio: float
    residual_ratio: float
    u_mean: float
    verdict: str
    trained: str  # the model trained after it (on the data and every MPC episode so far)
    lr: float | None = None  # the fine-tune's learning rate of this branch (None: train.lr)
    goal: str = ""  # the goal state of this round's MPC


def aggregate(cfg, learn_cfg, mc, data: list[Path], model: Path, goal: Path, start: Path, out: Path, rounds: int,
              epochs: int = 1, stages: Stages | None = None, progress: bool = True, name: str | None = None,
              cache: Path | None = None, lr: float | None = None, weight: int = 1,
              lead: float = 0.0, dither: float = 0.0, dither_seed: int = 0) -> list[AggregationRound]:
    """Data aggregation in closed loop (DAgger-like): round j runs MPC with model_j from ``start`` for
    ``mc.steps`` intervals, adds its episode to the training data, and fine-tunes model_{j+1} from
    model_j on ``data`` + every MPC episode so far for ``epochs`` epochs (at ``lr``, default train.lr) -
    so that the model learns the states its own controller drives the flow into. A round's run is data for
    the next round and draws no figures (the round a study picks runs again from every phase, with them).
    Folders OUT/round{j}/mpc and OUT/round{j}/model; with ``lr``, OUT/lr{lr}/round{j}/... except round 0's run, which every rate
    shares. Every step a cached stage (``stages``, named ``name``[_lr{lr}]_round{j}_*; ``cache``: the
    uncontrolled references). A model of a closed-form kind (``CLOSED_FORM``, ``learn_cfg.model.kind``) is refitted
    on the same data instead (no init, no epochs). ``weight`` w: every MPC episode stands w times in the data (a
    refit weighs its transitions w times against ``data``'s, a fine-tune sees its windows w times an epoch).
    ``lead``: the rounds' runs start that many D/U after ``start``'s final state (``sim.lead``; 0: at it).
    ``dither`` e > 0: round j also runs its MPC with ``mpc.dither`` = e (seed ``dither_seed`` + j; OUT/round{j}/data),
    and that run, not the plain one, joins the data; the plain run scores the round.
    Returns the rounds (round ``rounds`` is the final model's run)."""
    if not all(isinstance(n, int) and n >= 1 for n in (rounds, epochs, weight)):
        raise ConfigError(f"aggregation: rounds = {rounds!r}, epochs = {epochs!r} and weight = {weight!r} must be "
                          "integers >= 1")
    stages = stages or Stages(Path(out), tag="aggregate")
    name = name or Path(out).name
    at = {"lead": lead} if lead else {}  # a stage's settings: the rounds' start (none at lead 0, as always)
    cfg = replace(cfg, sim=replace(cfg.sim, initial=str(start), lead=lead)) if lead else cfg
    train = replace(learn_cfg.train, epochs=epochs, **({} if lr is None else {"lr": lr}))
    lc = replace(learn_cfg, train=train)
    branch, tag = (Path(out), name) if lr is None else (Path(out) / f"lr{lr:g}", f"{name}_lr{lr:g}")
    episodes: list[Path] = []
    done: list[AggregationRound] = []
    def closed_loop(stage: str, m, model: Path, run_dir: Path) -> dict:  # one cached MPC run of a round
        return stages.run(stage, {"mpc": m.__dict__, **at}, [model, goal, start], [run_dir / "summary.json"],
                          lambda: run_mpc(cfg, m, model, goal, start, run_dir, progress=progress,
                                          cache=cache or Path(out) / "reference", figures=False).to_dict(),
                          code="control")

    for j in range(rounds + 1):
        run_dir = (Path(out) / "round0" if j == 0 else branch / f"round{j}") / "mpc"  # round 0: the given model
        stage = f"{name if j == 0 else tag}_round{j}"
        r = closed_loop(f"{stage}_mpc", mc, model, run_dir)
        if dither and j < rounds:  # the data run: the same MPC and start, its input dithered
            dm = replace(mc, dither=dither, dither_seed=dither_seed + j)
            closed_loop(f"{stage}_data", dm, model, run_dir.parent / "data")
            episodes.append(run_dir.parent / "data" / "episode.h5")
        else:
            episodes.append(run_dir / "episode.h5")
        nxt = branch / f"round{j}" / "model"
        if j < rounds:
            init = None if lc.model.kind in CLOSED_FORM else model  # a refit, or a fine-tune from model_j
            weighted = [e for e in episodes for _ in range(weight)]  # each MPC episode w times
            stages.run(f"{tag}_round{j}_train", {"learn": lc.to_dict(), "init": str(init),
                                                 **({"weight": weight} if weight != 1 else {})},
                       [*data, *episodes, model], [nxt / "model.pt"],
                       lambda: train_files(cfg, lc, [*data, *weighted], nxt, init=init, progress=progress), code="learn")
        done.append(AggregationRound(j, str(model), str(run_dir), r["lift_ratio"], r["residual_ratio"],
                                     r["u_mean"], r["verdict"], str(nxt) if j < rounds else "", lr, str(goal)))
        model = nxt
    return done


def over_seeds(spreads: list[dict], runs: list[dict]) -> dict:
    """Spreads (one per training seed, over its phases) and every phase's run of every seed -> the pooled
    spread, each seed's worst phase (largest lift and residual ratios, largest |mean u|) with their median
    over seeds, and the verdict of those medians (the study's rule for a row with several seeds)."""
    worst = {x: _median_range([sp[x]["max"] for sp in spreads]) for x in ("lift_ratio", "residual_ratio")}
    worst["abs_u_mean"] = _median_range([max(abs(sp["u_mean"]["min"]), abs(sp["u_mean"]["max"])) for sp in spreads])
    pooled = spread_of(runs)
    share = (pooled.get("drag_share") or {}).get("median")
    return {"pooled": pooled, "per_seed": spreads, "worst_phase": worst,
            "verdict": verdict(worst["lift_ratio"]["median"], worst["residual_ratio"]["median"], share)}


def run_study(configs: list[tuple[str, KoopConfig]], out_dir: Path, log: Callable[[str], None] = print,
              progress: bool = True, **options) -> dict:
    """``koop study``: ``configs`` [(name, config)] one per Reynolds number; ``options``: StudyOptions' fields."""
    return Study(configs, Path(out_dir), StudyOptions(**options), log, progress).run()


def _cell(v: dict, fmt: str) -> str:
    """median [min, max]; a value that is not a number (NaN, written as null by ``--json``) or not known as n/a."""
    if v is None:  # a row recorded before the value was (e.g. a cached spread without the drag share)
        return "n/a"
    f = lambda x: "n/a" if x is None or x != x else f"{x:{fmt}}"  # noqa: E731
    return f"{f(v['median'])} [{f(v['min'])}, {f(v['max'])}]"


def table_rows(s: dict, bound: bool = False) -> list[str]:
    """The Markdown table: Re down the side, the controllers across their metrics (``bound``: the second table's
    rows, at the larger input bound)."""
    keys = (("lift_ratio", ".3f"), ("residual_ratio", ".3f"), ("cd_mean", ".3f"), ("drag_share", ".0%"),
            ("u_mean", "+.4f"), ("abs_u_mean", ".4f"), ("u2_mean", ".4f"), ("bound_fraction", ".0%"),
            ("max_abs_u", ".3f"), ("cl_mean", "+.4f"))
    lines = ["| Re | controller | verdict (worst phase) | lift ratio | residual ratio | mean C_D | drag share | mean u "
             "| mean abs u | mean u^2 | at the bound | max abs u | mean C_L | controller / solver time |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for re, r in s["re"].items():
        if bound and not r.get("bound"):
            continue
        have = r["bound"] if bound else r
        for name, label in {**CONTROLLERS, **EXTRA}.items():
            if name not in have["controllers"]:
                continue
            m = have["controllers"][name]
            extra = ""
            if name == "plaw_best":
                b = have["sweep"]["best_case"]
                extra = f" (K = {b['gain']:g} at x = {b['x']:g} D)"
            if m.get("final_mpc") == "rounds":
                extra = " (plain MPC, as its rounds)"
            if m.get("weight", 1) != 1:
                extra += f" (its runs {m['weight']} times in the data)"
            if name == "mpc" and r.get("seeds") and not bound:
                extra = f" ({r['seeds']['seeds']} seeds x {r['starts']} phases)"
            share = _cell(m["controller_share"], ".1%") if "controller_share" in m else ""  # the MPC rows
            lines.append(f"| {re} | {label}{extra} | {m['verdict']} | " + " | ".join(_cell(m.get(k), f) for k, f in keys)
                         + f" | {share} |")
    return lines


def report(s: dict) -> str:
    lines = ["# koop study: control past the paper", "",
             f"Each value: median [min, max] over the start phases, last 100 intervals against the uncontrolled run "
             f"from the same phase; {s['criterion']} ('lift cancelled, wake still sheds': the lift ratio alone is "
             "small). Every controller within |u| <= the config's bound.", ""]
    o = s.get("options", {})
    if o.get("aggregate_rounds"):
        chose = ("from held-out starts between the reported phases (the leads in the aggregation's table below): no "
                 "reported run chose anything" if o.get("held_out") else "from lead 0, the reported phase 0: the pick "
                 "saw one of the runs it is reported by")
        lines += [f"The aggregation's round is picked on the rounds' own runs, {chose}"
                  + (f"; {o['repeats']} independent repeats, each picked and reported alone, the worst deciding the "
                     "row's verdict." if o.get("repeats", 1) > 1 else "."), ""]
    lines += table_rows(s)
    bounds = sorted({r["bound"]["u_max"] for r in s["re"].values() if r.get("bound")})
    if bounds:
        lines += ["", f"## A second table: every controller within |u| <= {', '.join(f'{u:g}' for u in bounds)}", "",
                  "Not the fair comparison above (the paper's bound): how much the bound limits each controller. "
                  "The map is run again at this bound and its best cell from the same phases; the MPC rows use the "
                  "same models as above (the aggregation's picked round, whose rounds ran at the first bound).", ""]
        lines += table_rows(s, bound=True)
    lines += ["", "## The flow at each Re", "", "| Re | St (raw / blockage-corrected) | Williamson 1996 at Re_eff | mean C_D "
              "(raw / corrected) | reference | base flow C_D | C_L amplitude |", "|---|---|---|---|---|---|---|"]
    for re, r in s["re"].items():
        f = r["flow"]
        lines.append(f"| {re} | {f['st']:.4f} / {f['st_corrected']:.4f} | {f['st_williamson']:.4f} (Re_eff "
                     f"{f['re_effective']:.1f}, {100 * f['st_error']:+.1f} %) | {f['cd_mean']:.3f} / "
                     f"{f['cd_corrected']:.3f} | {f['cd_reference']} | "
                     f"{'n/a' if f.get('cd_base') is None else format(f['cd_base'], '.3f')} | {f['cl_amplitude']:.3f} |")
    res = s.get("resolution")
    if res:
        lines += ["", f"Resolution at Re {res['re']:g} (impulsive start, {res['t_end']:g} D/U):", "",
                  "| cells per D | St | mean C_D | C_L amplitude | St change | C_D change |", "|---|---|---|---|---|---|"]
        for c, r in res["runs"].items():
            lines.append(f"| {c} | {r['st']:.4f} | {r['cd_mean']:.4f} | {r['cl_amplitude']:.4f} | "
                         f"{100 * res['st_change'][c]:+.2f} % | {100 * res['cd_change'][c]:+.2f} % |")
    lines += aggregation_lines(s) + probe_lines(s)
    walls = s.get("wall", {})
    if walls:
        lines += ["", f"## Each Re's loop from nothing ({s['machine']})", "", "Every stage's wall time as recorded "
                  "when it ran (the demo's and this Re's study stages, each under the load of its moment), summed; "
                  "summary.json's `wall` also has this run's elapsed time, in which a cached stage costs nothing.", "",
                  "| Re | minutes | the demo | the study's stages |", "|---|---|---|---|"]
        lines += [f"| {re} | {w['from_nothing_s'] / 60:.1f} | {w['demo_s'] / 60:.1f} | {w['study_s'] / 60:.1f} |"
                  for re, w in walls.items()]
    lines += ["", f"![residual ratio against Re]({Path(s['figure']).name})", ""]
    return "\n".join(lines)


def aggregation_lines(s: dict) -> list[str]:
    """Per Re, training seed and repeat: each aggregation round's own run (plain MPC, from the rounds' start: lead
    0, phase 0 of the table, or a held-out lead between its phases) and the one picked; each repeat's verdict."""
    lines, reps = [], []
    for re, r in s["re"].items():
        for a in (r.get("aggregation") or {}).get("per_seed", []):
            if not lines:
                lines = ["", "## Data aggregation: each round's own run (plain MPC) and the pick", "",
                         "The rounds' start is the lead after the start file their runs begin at: 0 is the table's phase 0 "
                         "(the pick then saw a reported run); a held-out lead lies between two reported phases.", "",
                         "| Re | seed | repeat | rounds' start (lead D/U) | round | goal | lr | lift ratio | residual ratio "
                         "| mean u | picked |", "|---|---|---|---|---|---|---|---|---|---|---|"]
            for i, x in enumerate(a["rounds"]):
                goal = Path(x["goal"]).stem.removeprefix("goal_")  # re45 or base_re{Re}
                picked = i == a["picked_index"]
                lr = "" if x["lr"] is None else f"{x['lr']:g}"
                lines.append(f"| {re} | {a['seed']} | {a.get('repeat', 0)} | {a.get('lead', 0.0):.2f} | {x['round']} | "
                             f"{goal} | {lr} | {x['lift_ratio']:.3f} | {x['residual_ratio']:.3f} | {x['u_mean']:+.4f} | "
                             f"{'**picked**' if picked else ''} |")
            sp = a["spread"]
            reps.append(f"| {re} | {a['seed']} | {a.get('repeat', 0)} | {a.get('lead', 0.0):.2f} | {a['picked']} | "
                        f"{sp['lift_ratio']['max']:.3f} | {sp['residual_ratio']['max']:.3f} | "
                        f"{_cell(sp.get('drag_share'), '.0%')} | {a['verdict']} |")
    if len(reps) > 1:
        lines += ["", "Each repeat's pick from the reported phases (worst phase; drag share median [min, max]):", "",
                  "| Re | seed | repeat | rounds' start (lead D/U) | picked round | lift ratio | residual ratio | drag share "
                  "| verdict |", "|---|---|---|---|---|---|---|---|---|"] + reps
    return lines



def probe_lines(s: dict) -> list[str]:
    """Per Re and repeat: the probe MPC's rounds (each its own dithered run, from the repeat's start) and its final
    model from the reported phases (worst phase)."""
    lines = []
    for re, r in s["re"].items():
        p = r.get("probes")
        if not p:
            continue
        if not lines:
            lines = ["", "## MPC from probes: each round's own run (dithered) and the final model", "",
                     "No round is picked: the model refitted on every round's run is the row, from the reported phases.", ""]
        lines += [f"Re {re}, probes (grid nodes, D): " + ", ".join(f"({x:.2f}, {y:.3f})" for x, y in p["probes"])
                  + f"; the rounds start from {p['files']} files.", "",
                  "| repeat | rounds' start (lead D/U) | rounds' residual ratios | final: lift ratio (worst) | residual "
                  "ratio (worst) | drag share | verdict |", "|---|---|---|---|---|---|---|"]
        for x in p["per_repeat"]:
            sp = x["spread"]
            own = ", ".join(f"{q['residual_ratio']:.3f}" for q in x["rounds"]) or "none"
            lines.append(f"| {x['repeat']} | {x['lead']:.2f} | {own} | {sp['lift_ratio']['max']:.3f} | "
                         f"{sp['residual_ratio']['max']:.3f} | {_cell(sp.get('drag_share'), '.1%')} | {x['verdict']} |")
    return lines


def residual_figure(s: dict, path: Path) -> Path:
    """Residual ratio (median, min-max bars over the phases) against Re, one line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = sorted(s["re"], key=float)
    fig, ax = plt.subplots(figsize=(6.5, 4))  # the legend beside the axes: it would hide the calm rows below 0.3
    names = {**CONTROLLERS, **EXTRA}
    for n, (name, label) in enumerate(names.items()):
        have = [r for r in res if name in s["re"][r]["controllers"]]
        if not have:
            continue
        x = np.array([float(r) for r in have]) + 0.6 * (n - 2)  # side by side
        m = [s["re"][r]["controllers"][name]["residual_ratio"] for r in have]
        med = np.array([v["median"] for v in m])
        err = np.array([[v["median"] - v["min"] for v in m], [v["max"] - v["median"] for v in m]])
        line = ax.errorbar(x, med, yerr=err, marker="o", capsize=3, label=label)
        have = [r for r in res if name in (s["re"][r].get("bound") or {}).get("controllers", {})]
        if have:  # the second table's rows: the same colour, dashed, open markers
            m = [s["re"][r]["bound"]["controllers"][name]["residual_ratio"] for r in have]
            u = s["re"][have[0]]["bound"]["u_max"]
            ax.errorbar(np.array([float(r) for r in have]) + 0.6 * (n - 2) + 0.3, [v["median"] for v in m],
                        yerr=[[v["median"] - v["min"] for v in m], [v["max"] - v["median"] for v in m]], marker="o",
                        mfc="none", ls="--", capsize=3, color=line[0].get_color(), label=f"{label}, |u| <= {u:g}")
    ax.axhline(0.3, color="k", ls=":", lw=1, label="calm wake (0.3)")
    ax.set(xlabel="Re", ylabel="residual ratio (controlled / uncontrolled)", ylim=(0, None),
           title="Wake unsteadiness under control, last 100 intervals")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    return save_figure(fig, path, dpi=130, bbox_inches="tight")


def summary_rows(s: dict) -> list[tuple]:
    """(quantity, value, reference, note) rows for the CLI's table."""
    rows = []
    for re, r in s["re"].items():
        f = r["flow"]
        rows.append((f"Re {re}: St corrected", f["st_corrected"], None, f"Williamson 1996: {f['st_williamson']:.4f}"))
        for name, label in {**CONTROLLERS, **EXTRA}.items():
            if name == "uncontrolled" or name not in r["controllers"]:
                continue
            m = r["controllers"][name]
            rows.append((f"Re {re}: {label}", m["verdict"], None,
                         f"lift {_cell(m['lift_ratio'], '.3f')}, residual {_cell(m['residual_ratio'], '.3f')}"))
        for name, m in (r.get("bound") or {}).get("controllers", {}).items():
            rows.append((f"Re {re}, |u| <= {r['bound']['u_max']:g}: {({**CONTROLLERS, **EXTRA})[name]}", m["verdict"],
                         None, f"lift {_cell(m['lift_ratio'], '.3f')}, residual {_cell(m['residual_ratio'], '.3f')}"))
    return rows + [("table", str(Path(s["figure"]).parent / "study.md"), None, ""), ("figure", s["figure"], None, "")]
