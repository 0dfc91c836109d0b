"""``koop demo``: the whole loop - simulate, learn, predict, control - on one config, cached and resumable.

Stages (each writes its outputs under the run folder and records a key in ``stages.json``;
a stage whose key - its settings, the content hashes of its inputs and the hash of the source
files it runs - is unchanged and whose outputs exist is skipped; an interrupted simulation or
training continues from its checkpoint):

1. ``validation``        DFG 2D-1 at a coarse resolution against Schafer & Turek (1996);
2. ``sim_unforced``      warm-up into developed shedding, then ``sim.snapshots`` unforced snapshots
   (its final state starts every later episode and closed loop); ``sim_unforced_test`` continues
   it for ``test_snapshots`` more (the unforced test set); ``goal`` the Re 45 steady state;
3. ``campaign``          the control data (``[campaign]`` of the config, trimmed to the demo's
   budget: chirps, steps, a multisine, switched P-feedback), run as Dask tasks;
   ``campaign_test``    held-out episodes: random steps and feedback with other seeds and gains;
   ``pcontrol_d*``      the paper's P-law at d* in closed loop: a result, and a training episode of the
   suppressed wake (the states MPC drives the flow into);
4. ``figures``           channels and vorticity of the unforced and the first forced episode;
5. ``train_*``           Deep Koopman without B (unforced) and with B (the campaign), DMD on the
   same data; Takeishi and the VBF only with ``baseline_minutes`` > 0;
6. ``eval_*``            the paper's protocol beside the mean-field and persistence predictors;
7. ``mpc``, ``mpc_dmd``  MPC from the developed state with each model; ``analysis`` d* and K;
   ``pcontrol_*``        the P-law at d*/2 and 2 d*; the three residuals on one figure;
8. ``report.md``, ``report.html`` (images embedded) and ``summary.json``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from learn.config import LearnConfig
from learn.evaluate import clip_text
from learn.pipeline import evaluate_files, train_files
from mpc.config import ControlConfig
from taichi_cfd import validate as v
from taichi_cfd.config import SECTIONS, Config
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic, write_text_atomic
from taichi_cfd.episode import checkpoint_path, run_episode, run_steady
from taichi_cfd.resources import check_output_folder
from taichi_cfd.show import channels_figure, vorticity_gif
from taichi_cfd.signals import blockage_epsilon

# the paper's numbers (Morton et al. 2018, sections 5-6) and the literature's
PAPER = {"st": "0.123 (Williamson 1996 fit)", "cd_mean": "1.40-1.45 (unconfined, approx.)",
         "unforced_128": "mean relative error < 0.2 % over 128 steps (Koopman)",
         "forced_64": "errors stay bounded over 64 steps",
         "mpc": "shedding suppressed, residuals fall monotonically (~750 steps)",
         "analysis": "d* ~ 1.64 D behind the rear surface, K = 0.4",
         "pcontrol": "0.4 v(d*) suppresses; d*/2 and 2 d* do not"}
BASELINES = ("takeishi", "vbf")
PROBES = ("d*", "d*/2", "2d*")
ROOT = Path(__file__).resolve().parent
# the source files each kind of stage runs; a change to one re-runs the stages that depend on it
CODE = {"sim": ("taichi_cfd",), "learn": ("taichi_cfd", "learn"), "control": ("taichi_cfd", "learn", "mpc"),
        "report": ("taichi_cfd", "learn", "mpc", "demo.py")}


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

    def __init__(self, folder: Path, log: Callable[[str], None] = print, root: Path = ROOT):
        self.folder, self.log, self.root = folder, log, root
        self.path = folder / "stages.json"
        self.done = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.wall: dict[str, float] = {}
        self._code: dict[str, str] = {}

    def run(self, name: str, settings: dict, inputs: list[Path], outputs: list[Path], fn: Callable[[], dict],
            code: str = "sim") -> dict:
        if code not in self._code:
            self._code[code] = code_hash(CODE[code], self.root)
        hashes = [_content_hash(p) for p in inputs]
        key = hashlib.sha256(json.dumps([name, settings, hashes, self._code[code]], sort_keys=True,
                                        default=str).encode()).hexdigest()
        prev = self.done.get(name)
        if prev and prev["key"] == key and all(p.exists() for p in outputs):
            self.log(f"[demo] {name}: unchanged, skipped ({prev['wall_s']:.0f} s when run)")
            self.wall[name] = 0.0
            return prev["result"]
        self.log(f"[demo] {name} ...")
        t0 = time.perf_counter()
        result = fn()
        self.wall[name] = time.perf_counter() - t0
        self.done[name] = {"key": key, "result": result, "wall_s": self.wall[name]}
        write_json_atomic(self.path, self.done)
        return result


def _content_hash(path: Path) -> str:
    """An episode's content hash; a model folder's weights hash; a manifest's episode hashes."""
    path = Path(path)
    if path.suffix == ".h5":
        with open_episode(path) as ep:
            return str(ep.attrs.get("content_hash", ""))
    if path.name == "manifest.json":
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return hashlib.sha256((path / "model.pt").read_bytes()).hexdigest()


def _episode(cfg: Config, path: Path, progress: bool) -> dict:
    """run_episode, continuing from a checkpoint left by an interrupted demo."""
    if checkpoint_path(path).exists():
        try:
            return run_episode(cfg, path, resume=True, progress=progress)
        except DataFileError:
            pass  # another config: start afresh
    return run_episode(cfg, path, progress=progress)


def demo_campaign(raw: dict, start: Path, test: bool, scale: float, test_snapshots: int = 160) -> list:
    """The demo's control campaign: the config's episodes with snapshots scaled by ``scale``
    (training), or the held-out set (``test``, ``test_snapshots`` each): steps and feedback with
    other seeds and gains than any training episode."""
    from taichi_cfd.campaign import EpisodeSpec, expand

    specs = expand(raw.get("campaign") or {"episodes": [{"name": "steps", "set": {"forcing.kind": "steps"}}]})
    init = f"sim.initial={json.dumps(str(start))}"
    n = int((raw.get("campaign") or {}).get("snapshots", 300))
    if test:
        fb = ("forcing.kind='feedback'", "forcing.seed=21", "forcing.gain_lo=-1.3", "forcing.gain_hi=1.3",
              "forcing.hold_min=15.0", "forcing.hold_max=50.0", "forcing.u_max=0.8")
        m = test_snapshots
        return [EpisodeSpec("test_steps_s11", (init, f"sim.snapshots={m}", "forcing.kind='steps'",
                                               "forcing.amplitude=0.6", "forcing.seed=11")),
                EpisodeSpec("test_feedback_s21", (init, f"sim.snapshots={m}", *fb))]
    out = []
    for s in specs:
        snaps = next((int(o.split("=")[1]) for o in reversed(s.overrides) if o.startswith("sim.snapshots=")), n)
        out.append(EpisodeSpec(s.name, (*[o for o in s.overrides if not o.startswith(("sim.initial=", "sim.snapshots="))],
                                        init, f"sim.snapshots={max(int(round(snaps * scale)), 1)}")))
    return out


def run_demo(cfg: Config, learn_cfg: LearnConfig, out_dir: Path, validate_cells: int = 20,
             test_snapshots: int = 160, baseline_minutes: float = 0.0, control: ControlConfig | None = None,
             raw: dict | None = None, campaign_scale: float = 0.5, control_steps: int = 400, dmd_r: float = 300.0,
             device: str = "cpu", progress: bool = True, log: Callable[[str], None] = print) -> dict:
    from mpc.analyze import analyze_run
    from mpc.figures import compare_figure
    from mpc.pcontrol import run_pcontrol
    from mpc.run import run_mpc
    from taichi_cfd.campaign import manifest_files, run_campaign

    out = check_output_folder(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    control = control or ControlConfig()
    raw = raw or {k: v for k, v in cfg.to_dict().items() if k in SECTIONS}
    st = Stages(out, log)
    t_all = time.perf_counter()

    def val():
        r = v.dfg1(validate_cells, 0.05, t_max=150.0, tol=5e-4, progress=progress)
        v.plot(r, out / "dfg1.png")
        return {k: x for k, x in r.items() if not k.startswith("_")}
    validation = st.run("validation", {"cells": validate_cells}, [], [out / "dfg1.png"], val)

    def sim(name: str, c: Config, inputs: list[Path]):
        path = out / f"{name}.h5"
        return st.run(f"sim_{name}", c.to_dict(), inputs, [path], lambda: _episode(c, path, progress))

    none = replace(cfg.forcing, kind="none")
    start = out / "unforced.h5"
    unforced = sim("unforced", replace(cfg, forcing=none), [])
    sim("unforced_test", replace(cfg, forcing=none, sim=replace(cfg.sim, snapshots=test_snapshots, initial=str(start))),
        [start])
    goal_cfg = replace(cfg, flow=replace(cfg.flow, re=45.0), sim=replace(cfg.sim, steady_max=300.0), forcing=none)
    goal = out / "goal_re45.h5"
    goal_info = st.run("goal", goal_cfg.to_dict(), [], [goal], lambda: run_steady(goal_cfg, goal, progress=progress))

    base = {**raw, "solver": {**raw.get("solver", {}), "threads": cfg.solver.threads}}
    camp = {}
    for name, test in (("campaign", False), ("campaign_test", True)):
        specs = demo_campaign(raw, start, test, campaign_scale, test_snapshots)
        folder = out / name
        camp[name] = st.run(name, {"specs": [s.overrides for s in specs], "base": base}, [start],
                            [folder / "manifest.json"],
                            lambda: {"files": [e["path"] for e in run_campaign(
                                base, specs, folder, progress=progress, log=log)["episodes"].values()
                                if e["status"] == "done"]})
    forced_files = manifest_files(out / "campaign" / "manifest.json")
    test_files = manifest_files(out / "campaign_test" / "manifest.json")

    # The paper's P-law at d* in closed loop from the developed state: a result of its own (stage
    # pcontrol_d*), and the campaign's suppressed-wake episode - the states MPC must predict in.
    pc = replace(control.pcontrol, steps=control_steps)
    loops = {}

    def pcontrol_stage(probe: str) -> Path:
        folder = out / f"pcontrol_{probe.replace('*', 'star').replace('/', '_')}"
        loops[f"pcontrol {probe}"] = st.run(
            f"pcontrol_{probe}", {"pcontrol": pc.__dict__, "probe": probe}, [start], [folder / "summary.json"],
            lambda: run_pcontrol(cfg, pc, start, folder, probe=probe, progress=progress, cache=out / "reference"),
            code="control")
        return folder
    plaw = pcontrol_stage("d*") / "episode.h5"

    def figures():
        for path in (start, forced_files[0]):
            with open_episode(path) as ep:
                channels_figure(ep, ep.snapshots.shape[0] - 1, out / f"{path.stem}_channels.png")
                vorticity_gif(ep, out / f"{path.stem}_vorticity.gif", max_frames=64)  # 4 shedding periods
        return {}
    st.run("figures", {}, [start, forced_files[0]], [out / "unforced_vorticity.gif"], figures)

    kinds = ("koopman", "dmd") + (BASELINES if baseline_minutes > 0 else ())
    trained, evaluated, folders_by = {}, {}, {}
    for name, forced_model, data, test in (("unforced", False, [start], [out / "unforced_test.h5"]),
                                           ("forced", True, [out / "campaign" / "manifest.json", plaw], test_files)):
        folders = folders_by[name] = {}
        for kind in kinds:
            lc = replace(learn_cfg, model=replace(learn_cfg.model, kind=kind, forced=forced_model))
            minutes = lc.train.max_minutes / (1 if forced_model else 6)  # the limit cycle is easier: a sixth
            lc = replace(lc, train=replace(lc.train, max_minutes=minutes if kind == "koopman" else baseline_minutes))
            folder = folders[kind] = out / (f"model_{name}" if kind == "koopman" else f"model_{name}_{kind}")
            stage = f"train_{name}" if kind == "koopman" else f"train_{name}_{kind}"
            trained[stage.removeprefix("train_")] = st.run(
                stage, {"learn": lc.to_dict(), "obs": cfg.observation.__dict__}, data, [folder / "model.pt"],
                lambda: train_files(cfg, lc, data, folder, resume=(folder / "checkpoint.pt").exists(),
                                    device=device, progress=progress), code="learn")
        evaluated[name] = st.run(
            f"eval_{name}", {"eval": learn_cfg.eval.__dict__, "models": kinds}, [*folders.values(), *test],
            [out / f"eval_{name}" / "errors.csv"],
            lambda: evaluate_files(list(folders.values()), test, out / f"eval_{name}", learn_cfg.eval, device=device),
            code="learn")

    mc = replace(control.mpc, steps=control_steps)
    # R = r |B|^2 does not carry over between latent spaces (Deep Koopman's vs DMD's POD
    # coefficients): each model gets its own r (measured, docs/control.md)
    for name, kind, m in (("mpc", "koopman", mc), ("mpc_dmd", "dmd", replace(mc, r=dmd_r))):
        folder = folders_by["forced"][kind]
        loops[name] = st.run(name, {"mpc": m.__dict__}, [folder, goal, start], [out / name / "summary.json"],
                             lambda: run_mpc(cfg, m, folder, goal, start, out / name, progress=progress,
                                             cache=out / "reference"), code="control")
    analysis = st.run("analysis", {}, [out / "mpc" / "episode.h5"], [out / "mpc" / "analysis.json"],
                      lambda: analyze_run(out / "mpc", max_lag=min(8, (control_steps - mc.history) // 3)),
                      code="control")
    for probe in PROBES[1:]:
        pcontrol_stage(probe)
    pfolders = [Path(loops[f"pcontrol {p}"]["out"]) for p in PROBES]
    compare_figure(pfolders, out / "pcontrol_residuals.png", labels=[f"P-law at {p}" for p in PROBES])

    eps = blockage_epsilon(cfg.flow.blockage, unforced["cd_mean"])
    solver = {"re": cfg.flow.re, "st": unforced["st"], "st_corrected": unforced["st"] / (1 + eps),
              "cd_mean": unforced["cd_mean"], "cl_amplitude": unforced["cl_amplitude"], "mlups": unforced["mlups"]}
    prediction = {f"{kind}_{name}": res for name, r in evaluated.items() for kind, res in r["models"].items()}
    keys = ("lift_ratio", "residual_ratio", "max_abs_u", "controller_ms_per_step", "solver_ms_per_interval",
            "qp_failures", "r")
    for name in ("mpc", "mpc_dmd"):
        loops[name]["r"] = loops[name]["policy"]["r"]
    summary = {"solver": solver, "validation": validation, "goal": goal_info, "prediction": prediction,
               "mpc": {k: loops["mpc"].get(k) for k in keys}, "mpc_dmd": {k: loops["mpc_dmd"].get(k) for k in keys},
               "analysis": {k: analysis[k] for k in ("d_star_behind_rear", "x_over_d", "gain", "correlation", "lag")},
               "pcontrol": {p: {k: loops[f"pcontrol {p}"][k] for k in ("lift_ratio", "residual_ratio", "max_abs_u")}
                            for p in PROBES},
               "data": {"unforced": unforced, "campaign": camp["campaign"]["files"],
                        "campaign_test": camp["campaign_test"]["files"]},
               "training": {k: {x: r[x] for x in ("model", "epochs", "best_epoch", "val_loss", "wall_s")}
                            for k, r in trained.items()},
               "evaluation": {k: {"sequences": r["sequences"], "independent_sequences": r.get("independent_sequences"),
                                  "mean_field_from": r.get("mean_field_from")} for k, r in evaluated.items()},
               "baseline_minutes": baseline_minutes, "control_steps": control_steps, "campaign_scale": campaign_scale,
               "config": cfg.to_dict(), "learn_config": learn_cfg.to_dict(), "control_config": control.to_dict()}
    summary["wall_s"] = {**st.wall, "total": time.perf_counter() - t_all}
    text = report(summary, evaluated)
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "report.md", text)
    write_text_atomic(out / "report.html", report_html(text, out))
    return summary


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3f} %"


def _f(x, fmt=".3f") -> str:
    return "-" if x is None else format(x, fmt)


def report(s: dict, evaluated: dict) -> str:
    """A Markdown report: the setup, one results table (paper vs koop), every figure, wall times."""
    sol, val, a = s["solver"], s["validation"], s["analysis"]
    c = s["config"]
    lines = ["# koop demo report", "",
             f"Re {sol['re']:g}, {c['flow']['cells_per_d']} cells per D, domain x in [{c['flow']['x_min']:g}, "
             f"{c['flow']['x_max']:g}] D, |y| <= {c['flow']['y_half']:g} D; observation {c['observation']['ny']} x "
             f"{c['observation']['nx']} ({', '.join(c['observation']['channels'])}); control runs of "
             f"{s['control_steps']} intervals of {c['sim']['snapshot_interval']:g} D/U from the developed shedding "
             f"state; wall time {s['wall_s']['total'] / 60:.1f} min.", "",
             "## Results: paper vs koop", "", "| quantity | paper / reference | koop |", "|---|---|---|",
             f"| DFG 2D-1 C_D, C_L ({val['cells_per_d']} cells per D) | 5.57-5.59, 0.0104-0.0110 | "
             f"{val['cd']:.4f}, {val['cl']:.5f} |",
             f"| Re {sol['re']:g} St (raw / blockage-corrected) | {PAPER['st']} | {sol['st']:.4f} / {sol['st_corrected']:.4f} |",
             f"| Re {sol['re']:g} mean C_D | {PAPER['cd_mean']} | {sol['cd_mean']:.3f} |"]
    for name, label in (("unforced", "unforced continuation"), ("forced", "held-out campaign (steps, feedback)")):
        for model, hs in evaluated[name]["models"].items():
            cells = ", ".join(f"{h}: {100 * e['fluct_err_mean']:.1f} % ({100 * e['rel_err_mean']:.3f} %)"
                              for h, e in hs.items())
            paper = PAPER["unforced_128"] if (name, model) == ("unforced", "koopman") else \
                PAPER["forced_64"] if (name, model) == ("forced", "koopman") else ""
            lines.append(f"| prediction, {label}, {model}: fluct. error (paper's rel. error) by horizon | {paper} | {cells} |")
        kinds = evaluated[name].get("by_kind", {})
        for kind, r in (kinds.items() if len(kinds) > 1 else ()):
            for model, hs in r["summary"].items():
                cells = ", ".join(f"{h}: {100 * e['fluct_err_mean']:.1f} %" for h, e in hs.items())
                lines.append(f"| prediction, {label}, {kind} episodes only ({r['sequences']} sequences), {model}: "
                             f"fluct. error by horizon | | {cells} |")
        proto = evaluated[name].get("control_protocol")
        for model, e in (evaluated[name].get("control", {}).items() if proto else ()):
            lines.append(f"| MPC's view, {label}, {model}: probe v / lift proxy error over {proto['horizon']} steps from "
                         f"the newest frame (/ rms) | | {_f(e['probe_err_mean'])} / {_f(e['lift_err_mean'])} |")
    for name, label in (("mpc", "MPC, Deep Koopman"), ("mpc_dmd", "MPC, DMD")):
        m = s[name]
        lines.append(f"| {label} (r = {m['r']:g}): lift / residual ratio, max abs u, controller / solver ms per interval | "
                     f"{PAPER['mpc'] if name == 'mpc' else ''} | {_f(m['lift_ratio'])} / {_f(m['residual_ratio'])}, "
                     f"{_f(m['max_abs_u'])}, {_f(m['controller_ms_per_step'], '.2f')} / "
                     f"{_f(m['solver_ms_per_interval'], '.1f')} |")
    lines.append(f"| d* behind the rear surface, K, correlation (koop mpc analyze) | {PAPER['analysis']} | "
                 f"{a['d_star_behind_rear']:.2f} D (x = {a['x_over_d']:.2f} D), {a['gain']:.3f}, {a['correlation']:.3f} |")
    for p, m in s["pcontrol"].items():
        lines.append(f"| P-law 0.4 v/U at {p}: lift / residual ratio | {PAPER['pcontrol'] if p == 'd*' else ''} | "
                     f"{m['lift_ratio']:.3f} / {m['residual_ratio']:.3f} |")
    lines += ["", "Ratios: amplitude of C_L (mean |momentum residual|) over the last 100 intervals against the "
              "uncontrolled run from the same start over the same intervals; <= 0.2 counts as suppressed. "
              "Prediction: fluctuation-normalised error L1(x^ - x) / L1(x - x_mean), mean over steps 1..h; the "
              "paper's relative error in brackets (the mean_field row shows what a constant scores on it); "
              "eigenvalue clip at prediction: " + "; ".join(
                  f"{k}: {clip_text(r.get('max_radius', {}))}" for k, r in evaluated.items()) + ". "
              "MPC's view: A from the 16-step history, then 16 steps from the newest frame under the recorded inputs "
              "(what MPC predicts); probe v decoded then sampled, the lift proxy a linear read-out of C_L from the "
              "decoded frame, both as error / rms of the truth. "
              "Test sequences (independent, i.e. sharing no frame, per horizon): "
              + "; ".join(f"{k} {r['sequences']} ({r['independent_sequences']})" for k, r in s["evaluation"].items()),
              "", "## Figures", "", "![DFG 2D-1](dfg1.png)", "", "![unforced vorticity](unforced_vorticity.gif)", ""]
    for name in ("unforced", "forced"):
        lines += [f"![error](eval_{name}/{Path(f).name})" for f in evaluated[name]["files"]["figures"]]
        lines += ["", f"![prediction](eval_{name}/prediction.gif)", "", f"![loss](model_{name}/loss.png)", ""]
    for name in ("mpc", "mpc_dmd"):
        lines += [f"![{name}]({name}/mpc_lift.png)", "", f"![{name}]({name}/mpc_residual.png)", ""]
    lines += ["![MPC snapshots](mpc/mpc_snapshots.png)", "", "![MPC inputs vs K v(d*)](mpc/mpc_inputs.png)", "",
              "![P-law residuals](pcontrol_residuals.png)", ""]
    lines += ["## What the quick demo gives up", "",
              f"Against the full runs (docs/control.md): control episodes of {s['control_steps']} intervals instead of "
              f"750, a control campaign of {s['campaign_scale']:g} x the config's snapshots, the forced Deep Koopman "
              f"model trained {s['learn_config']['train']['max_minutes']:g} min and the unforced one a sixth of "
              "that, and no Takeishi / VBF baselines unless `--baseline-minutes` > 0 (docs/learning.md has their "
              "comparison). The forced models also train on the P-law episode at d* (stage pcontrol_d*): the "
              "suppressed wake MPC drives the flow into is then in the data (without it the quick demo's Deep "
              "Koopman MPC did not suppress shedding; docs/control.md).", ""]
    lines += ["## Wall time", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {w:.0f} |" for k, w in s["wall_s"].items()]
    return "\n".join(lines) + "\n"


def report_html(markdown: str, folder: Path) -> str:
    """The report as one offline HTML file: tables and paragraphs, images embedded as data URIs."""
    body, table = [], []

    def flush():
        if table:
            rows = [r for r in table if not set(r.replace("|", "").strip()) <= set("-")]
            html = ["<table>"]
            for k, r in enumerate(rows):
                tag = "th" if k == 0 else "td"
                cells = [c.strip() for c in r.strip().strip("|").split("|")]
                html.append("<tr>" + "".join(f"<{tag}>{_esc(c)}</{tag}>" for c in cells) + "</tr>")
            body.append("\n".join(html + ["</table>"]))
            table.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        m = re.fullmatch(r"!\[(.*)\]\((.*)\)", line.strip())
        if m:
            p = folder / m.group(2)
            if p.exists():
                mime = "image/gif" if p.suffix == ".gif" else "image/png"
                data = base64.b64encode(p.read_bytes()).decode()
                body.append(f'<p><img alt="{_esc(m.group(1))}" src="data:{mime};base64,{data}" style="max-width:100%"></p>')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{_esc(line.lstrip('#').strip())}</h{level}>")
        elif line.strip():
            body.append(f"<p>{_esc(line)}</p>")
    flush()
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}")
    return f"<!doctype html><html><head><meta charset='utf-8'><title>koop demo report</title><style>{style}</style>" \
           "</head><body>\n" + "\n".join(body) + "\n</body></html>\n"


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace("`", "")
