"""``koop demo``: every stage of the loop that exists so far, on one config, cached and resumable.

Stages (each writes its outputs under the run folder and records a key in ``stages.json``;
a stage whose key - its settings, the content hashes of its inputs and the code version -
is unchanged and whose outputs exist is skipped; an interrupted simulation or training
continues from its checkpoint):

1. ``validation``     DFG 2D-1 at a coarse resolution against Schafer & Turek (1996);
2. ``sim_unforced``   warm-up into developed shedding, then ``sim.snapshots`` unforced snapshots;
   ``sim_unforced_test`` continues it for ``test_snapshots`` more (the unforced test set);
3. ``sim_forced``     ``forced_snapshots`` under the config's forcing (the chirp) from the unforced
   final state;
   ``sim_steps``      random steps (inputs never seen in training) from the forced final state;
4. ``figures``        channels and vorticity animations of the two training episodes;
5. ``train_unforced`` / ``train_forced``: Deep Koopman without and with B (the unforced
   model gets half of ``train.max_minutes``), then the baselines on the same data and split
   (``train_<data>_takeishi``, ``_vbf`` with ``baseline_minutes`` each, ``_dmd`` in closed form);
6. ``eval_unforced`` / ``eval_forced``: the paper's protocol on the test episodes, all four
   models in one evaluation (``eval_forced_asfitted``: the forced Deep Koopman model without
   the eigenvalue clip of A);
7. ``report.md`` and ``summary.json``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from learn.config import LearnConfig
from learn.evaluate import table_markdown
from learn.pipeline import evaluate_files, train_files
from taichi_cfd import validate as v
from taichi_cfd.config import Config
from taichi_cfd.datafile import DataFileError, open_episode, package_version, write_json_atomic, write_text_atomic
from taichi_cfd.episode import checkpoint_path, run_episode
from taichi_cfd.show import channels_figure, vorticity_gif
from taichi_cfd.signals import blockage_epsilon

# the paper's numbers (Morton et al. 2018, section 5 and figure 3) and the literature's
PAPER = {"st": "0.123 (Williamson 1996 fit)", "cd_mean": "1.40-1.45 (unconfined, approx.)",
         "unforced_128": "mean relative error < 0.2 % over 128 steps (Koopman)",
         "forced_64": "errors stay bounded over 64 steps"}
MODELS = ("koopman", "takeishi", "vbf", "dmd")  # every model the demo trains and compares


class Stages:
    """Runs stages once: ``stages.json`` maps a stage to its key, result and wall time."""

    def __init__(self, folder: Path, log: Callable[[str], None] = print):
        self.folder, self.log = folder, log
        self.path = folder / "stages.json"
        self.done = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.wall: dict[str, float] = {}

    def run(self, name: str, settings: dict, inputs: list[Path], outputs: list[Path], fn: Callable[[], dict]) -> dict:
        hashes = [_content_hash(p) for p in inputs]
        key = hashlib.sha256(json.dumps([name, settings, hashes, package_version()], sort_keys=True,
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
    """An episode's content hash; a model folder's weights hash."""
    path = Path(path)
    if path.suffix == ".h5":
        with open_episode(path) as ep:
            return str(ep.attrs.get("content_hash", ""))
    return hashlib.sha256((path / "model.pt").read_bytes()).hexdigest()


def _episode(cfg: Config, path: Path, progress: bool) -> dict:
    """run_episode, continuing from a checkpoint left by an interrupted demo."""
    if checkpoint_path(path).exists():
        try:
            return run_episode(cfg, path, resume=True, progress=progress)
        except DataFileError:
            pass  # another config: start afresh
    return run_episode(cfg, path, progress=progress)


def run_demo(cfg: Config, learn_cfg: LearnConfig, out_dir: Path, validate_cells: int = 20,
             test_snapshots: int = 200, forced_snapshots: int | None = None, baseline_minutes: float = 2.0,
             device: str = "cpu", progress: bool = True, log: Callable[[str], None] = print) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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

    test_sim = replace(cfg.sim, snapshots=test_snapshots)
    none = replace(cfg.forcing, kind="none")
    unforced = sim("unforced", replace(cfg, forcing=none), [])
    sim("unforced_test", replace(cfg, forcing=none, sim=replace(test_sim, initial=str(out / "unforced.h5"))),
        [out / "unforced.h5"])
    forced_sim = replace(cfg.sim, snapshots=forced_snapshots or cfg.sim.snapshots, initial=str(out / "unforced.h5"))
    forced = sim("forced", replace(cfg, sim=forced_sim), [out / "unforced.h5"])
    steps_forcing = replace(cfg.forcing, kind="steps", seed=cfg.forcing.seed + 1)
    sim("steps", replace(cfg, forcing=steps_forcing, sim=replace(test_sim, initial=str(out / "forced.h5"))),
        [out / "forced.h5"])

    def figures():
        for name in ("unforced", "forced"):
            with open_episode(out / f"{name}.h5") as ep:
                channels_figure(ep, ep.snapshots.shape[0] - 1, out / f"{name}_channels.png")
                vorticity_gif(ep, out / f"{name}_vorticity.gif")
        return {}
    st.run("figures", {}, [out / "unforced.h5", out / "forced.h5"],
           [out / "unforced_vorticity.gif", out / "forced_vorticity.gif"], figures)

    trained, evaluated = {}, {}
    for name, forced_model, train_file, test_file in (("unforced", False, "unforced", "unforced_test"),
                                                      ("forced", True, "forced", "steps")):
        data, test = [out / f"{train_file}.h5"], [out / f"{test_file}.h5"]
        folders = {}
        for kind in MODELS:
            lc = replace(learn_cfg, model=replace(learn_cfg.model, kind=kind, forced=forced_model))
            minutes = lc.train.max_minutes / (1 if forced_model else 2)  # the limit cycle is easier: half
            lc = replace(lc, train=replace(lc.train, max_minutes=minutes if kind == "koopman" else baseline_minutes))
            folder = folders[kind] = out / (f"model_{name}" if kind == "koopman" else f"model_{name}_{kind}")
            stage = f"train_{name}" if kind == "koopman" else f"train_{name}_{kind}"
            trained[stage.removeprefix("train_")] = st.run(
                stage, {"learn": lc.to_dict(), "obs": cfg.observation.__dict__}, data, [folder / "model.pt"],
                lambda: train_files(cfg, lc, data, folder, resume=(folder / "checkpoint.pt").exists(),
                                    device=device, progress=progress))
        evaluated[name] = st.run(
            f"eval_{name}", {"eval": learn_cfg.eval.__dict__, "models": MODELS}, [*folders.values(), *test],
            [out / f"eval_{name}" / "errors.csv"],
            lambda: evaluate_files(list(folders.values()), test, out / f"eval_{name}", learn_cfg.eval, device=device))
        if forced_model:  # the Koopman model with A as fitted (the paper), no eigenvalue clip
            evaluated[f"{name}_asfitted"] = st.run(
                f"eval_{name}_asfitted", {"eval": learn_cfg.eval.__dict__}, [folders["koopman"], *test],
                [out / f"eval_{name}_asfitted" / "errors.csv"],
                lambda: evaluate_files([folders["koopman"]], test, out / f"eval_{name}_asfitted", learn_cfg.eval,
                                       device=device, animation=False, max_radius=0.0))

    eps = blockage_epsilon(cfg.flow.blockage, unforced["cd_mean"])
    solver = {"re": cfg.flow.re, "st": unforced["st"], "st_corrected": unforced["st"] / (1 + eps),
              "cd_mean": unforced["cd_mean"], "cl_amplitude": unforced["cl_amplitude"], "mlups": unforced["mlups"]}
    prediction = {f"{kind}_{name}": res for name, r in evaluated.items() for kind, res in r["models"].items()}
    wall = {**st.wall, "total": time.perf_counter() - t_all}
    summary = {"solver": solver, "validation": validation, "prediction": prediction,
               "data": {"unforced": unforced, "forced": forced},
               "training": {k: {x: r[x] for x in ("model", "epochs", "best_epoch", "val_loss", "wall_s")}
                            for k, r in trained.items()},
               "baseline_minutes": baseline_minutes,
               "wall_s": wall, "config": cfg.to_dict(), "learn_config": learn_cfg.to_dict()}
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "report.md", report(summary, evaluated))
    return summary


def _pct(x: float) -> str:
    return f"{100 * x:.3f} %"


def report(s: dict, evaluated: dict) -> str:
    """A Markdown report: figures and our numbers next to the paper's."""
    sol, val = s["solver"], s["validation"]
    lines = ["# koop demo report", "",
             f"Config: Re {sol['re']:g}, {s['config']['flow']['cells_per_d']} cells per D, observation "
             f"{s['config']['observation']['ny']} x {s['config']['observation']['nx']}; wall time "
             f"{s['wall_s']['total'] / 60:.1f} min.", "",
             "## Solver", "", "| quantity | koop | reference |", "|---|---|---|",
             f"| DFG 2D-1 C_D ({val['cells_per_d']} cells per D) | {val['cd']:.4f} | 5.57-5.59 (Schafer & Turek 1996) |",
             f"| DFG 2D-1 C_L | {val['cl']:.5f} | 0.0104-0.0110 |",
             f"| Re {sol['re']:g} St (raw / blockage-corrected) | {sol['st']:.4f} / {sol['st_corrected']:.4f} | {PAPER['st']} |",
             f"| Re {sol['re']:g} mean C_D | {sol['cd_mean']:.3f} | {PAPER['cd_mean']} |",
             f"| solver throughput | {sol['mlups']:.1f} MLUPS | |", "",
             "![DFG 2D-1](dfg1.png)", "", "![unforced vorticity](unforced_vorticity.gif)", "",
             "## Prediction", "",
             "Relative error L1(x^ - x) / L1(x) (the paper's metric) and fluctuation-normalised error "
             "L1(x^ - x) / L1(x - mean x), mean over steps 1..h of the mean over 20 test sequences. "
             "Deep Koopman and DMD fit their dynamics on the first 16 steps; Takeishi on the first 32 and "
             "the VBF reconstructs 32 steps before it predicts (the paper's protocol). Training budgets: "
             f"Deep Koopman {s['learn_config']['train']['max_minutes'] / 2:g} min unforced and "
             f"{s['learn_config']['train']['max_minutes']:g} min forced; Takeishi and the VBF "
             f"{s['baseline_minutes']:g} min each; DMD closed form.", ""]
    for name, label, paper in (("unforced", "unforced Re 50 (continuation)", PAPER["unforced_128"]),
                               ("forced", "forced, unseen step inputs", PAPER["forced_64"])):
        lines += [f"### {label}", "", "Mean error [%] at single steps:", "", table_markdown(evaluated[name]), "",
                  "| model | horizon | rel. error mean | rel. error max | fluct. error mean | fluct. error max |",
                  "|---|---|---|---|---|---|"]
        for model, hs in evaluated[name]["models"].items():
            for h, e in hs.items():
                lines.append(f"| {model} | {h} | {_pct(e['rel_err_mean'])} | {_pct(e['rel_err_max'])} | "
                             f"{_pct(e['fluct_err_mean'])} | {_pct(e['fluct_err_max'])} |")
        lines += ["", f"Paper: {paper}.", ""]
        lines += [f"![error](eval_{name}/{Path(f).name})" for f in evaluated[name]["files"]["figures"]]
        lines += ["", f"![prediction](eval_{name}/prediction.gif)", "", f"![loss](model_{name}/loss.png)", ""]
    e = evaluated["forced_asfitted"]["models"]["koopman"]
    lines += ["Deep Koopman, forced, A as fitted (no eigenvalue clip): " + ", ".join(
        f"{h} steps {_pct(x['rel_err_mean'])} / {_pct(x['fluct_err_mean'])}" for h, x in e.items()) + ".", ""]
    lines += ["## Wall time", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {w:.0f} |" for k, w in s["wall_s"].items()]
    return "\n".join(lines) + "\n"
