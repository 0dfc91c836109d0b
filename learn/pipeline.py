"""What ``koop train`` and ``koop evaluate`` do: files in, a model folder or results out."""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from learn.config import EvalConfig, LearnConfig, TrainConfig
from learn.data import EpisodeArrays, Normaliser, ObservationMismatch, load_episodes, split_windows, truncation_warnings
from learn.dynamics import DynamicsModel, ModelError, NetworkModel, check_data
from learn.registry import load_model, model_classes
from learn.evaluate import (Evaluation, check_max_radius, ci_text, clip_text, error_figures, evaluate, prediction_gif,
                            table_markdown, write_errors_csv)
from learn.limits import limit_models
from learn.train import loss_figure, train
from taichi_cfd.campaign import MANIFEST, manifest_files
from taichi_cfd.config import Config, ObservationConfig
from taichi_cfd.datafile import DataFileError, package_version, write_json_atomic, write_text_atomic
from taichi_cfd.errors import ConfigError, config_arg, path_arg, paths_arg
from taichi_cfd.resources import check_output_folder


def expand_manifests(data: list[Path]) -> list[Path]:
    """Episode files, with each ``manifest.json`` of a campaign replaced by its finished episodes."""
    out = []
    for p in data:
        out.extend(manifest_files(Path(p)) if Path(p).name == MANIFEST else [Path(p)])
    return out


def fitted_files(model_dir: Path) -> list[Path]:
    """The episode files a saved model was trained or refitted on (its model.json), less the mirror images a
    ``train.mirror`` fit made of them (``#mirror``: made from the files listed)."""
    import json

    files = json.loads((Path(model_dir) / "model.json").read_text())["data"]["files"]
    return [Path(f) for f in files if not f.endswith("#mirror")]


@dataclass(frozen=True)
class TrainingRun:
    """``koop train``'s result (``to_dict()``: its ``--json``): the model folder and the budget used."""

    model: str  # model.kind
    out: str  # the model folder
    epochs: int  # epochs run
    updates: int  # optimiser updates run (0: a closed-form fit)
    best_epoch: int  # the epoch of the lowest validation loss (the weights kept)
    val_loss: float
    train_loss: float  # of the last epoch
    windows: dict  # train / val / test window counts
    wall_s: float
    stopped_by: str  # epochs, plateau, max_updates, the time cap, closed form
    budget_cut: bool  # train.max_minutes stopped it: the model depends on the machine's speed
    figure: str  # loss.png
    warnings: list[str]
    fit_frames: str = "train"  # the frames the weights were fitted on: a closed-form fit's "train + val" (in-sample val)

    def to_dict(self) -> dict:
        return asdict(self)


def train_files(sim_cfg: Config, cfg: LearnConfig, data: list[Path], out_dir: Path, resume: bool = False,
                device: str = "cpu", progress: bool = True, init: Path | None = None,
                restart_stale: bool = False) -> TrainingRun:
    """Train ``cfg.model.kind`` on the episode files; the model folder is ``out_dir``.

    ``resume``: continue its ``checkpoint.pt``; ``restart_stale``: train afresh over one of another config or
    data set instead of refusing it (the demo's and the study's stages, rerun when their inputs change).

    ``init``: a model folder of the same architecture to start from (its weights and its
    normaliser; an input matrix B it lacks starts at zero), e.g. a forced model from an
    unforced one.
    """
    config_arg(sim_cfg, Config, "train: sim_cfg")
    config_arg(cfg, LearnConfig, "train: cfg")
    given = paths_arg(data, "train: data", "episode files (.h5)")
    check_output_folder(path_arg(out_dir, "train: out_dir", "a model folder"))
    if init is not None:
        path_arg(init, "train: init", "a model folder")
    data = expand_manifests(given)
    if not data:  # manifests with no finished episode
        raise DataFileError(f"{', '.join(map(str, given))}: no finished episode to train on; finish the campaign "
                            "(koop campaign --resume) or give episode files")
    if resume and not (Path(out_dir) / "checkpoint.pt").exists():
        raise ModelError(f"{Path(out_dir) / 'checkpoint.pt'}: nothing to resume; train without --resume")
    episodes = load_training_episodes(data, sim_cfg.observation)
    if cfg.train.mirror:  # the reflection symmetry as data: each episode and its mirror image
        from learn.symmetry import mirrored

        episodes = episodes + [mirrored(ep) for ep in episodes]
        data = list(data) + [Path(f"{p}#mirror") for p in data]
    split, warnings = training_split(episodes, data, cfg.train)
    start, norm = starting_point(init, episodes, split, sim_cfg.observation, cfg.train)
    meta = training_meta(sim_cfg, cfg.train, data, episodes, split)
    torch.manual_seed(cfg.train.seed)  # the network's initial weights
    if start is not None:
        meta["init"] = {"from": str(init), "data": start.meta.get("data", {}).get("hashes", [])}
    t0 = time.perf_counter()
    model, hist = train_into_folder(cfg, episodes, split, norm, meta, Path(out_dir), resume, device, progress, start,
                                    restart_stale)
    return training_result(cfg, out_dir, model, hist, meta, time.perf_counter() - t0, warnings)


def load_training_episodes(data: list[Path], obs: ObservationConfig) -> list[EpisodeArrays]:
    """The episode files with the config's channels and grid. Every refusal names the file; only a
    channel or grid mismatch (``ObservationMismatch``) adds the hint about the config's [observation]
    section, the others (not an episode, cut short, a folder, NaN) are about the file itself."""
    try:
        return load_episodes(data, channels=list(obs.channels), grid_shape=(obs.ny, obs.nx))
    except ObservationMismatch as e:
        raise ObservationMismatch(f"{e} (the config's [observation] section; simulate with it or change it)") from None


def training_split(episodes: list[EpisodeArrays], data: list[Path], tc: TrainConfig) -> tuple[dict, list[str]]:
    """The windows of each split (``split_windows``; no training window is refused) and the warnings:
    interrupted episodes, no validation window."""
    lengths = [len(ep.frames) for ep in episodes]
    split = split_windows(lengths, tc.window, tc.stride, tc.fractions, by=tc.split)
    if not split["train"]:
        raise DataFileError(f"{', '.join(map(str, data))}: {sum(lengths)} snapshots give no training window of "
                            f"{tc.window} frames; record more snapshots or lower train.window")
    warnings = truncation_warnings(episodes)
    if not split["val"]:
        warnings.append(f"no validation window of {tc.window} frames fits the validation block(s); the plateau "
                        "and early stop use the training loss (raise train.fractions[1] or record more)")
    return split, warnings


def centre_snapshot(tc: TrainConfig, obs: ObservationConfig) -> np.ndarray | None:
    """The last snapshot (C, H, W) of ``train.centre`` (None where it is unset), checked against the observation."""
    if not tc.centre:
        return None
    path = Path(tc.centre)
    if not path.is_file():
        raise DataFileError(f"train.centre = {tc.centre}: no such file; write the base flow with koop sim --base-flow")
    (ep,) = load_training_episodes([path], obs)
    return ep.frames[-1]


def starting_point(init: Path | None, episodes: list[EpisodeArrays], split: dict, obs: ObservationConfig,
                   tc: TrainConfig) -> tuple[DynamicsModel | None, Normaliser]:
    """(the ``init`` model or None, the normaliser): ``init``'s (checked against the observation), else
    fitted on the training frames."""
    if init is None:
        return None, Normaliser.fit(episodes, split["train"], tc.window, tc.normalise, centre_snapshot(tc, obs))
    start = load_model(init)
    check_data(start, list(obs.channels), (obs.ny, obs.nx), str(init))
    return start, start.norm


def training_meta(sim_cfg: Config, tc: TrainConfig, data: list[Path], episodes: list[EpisodeArrays],
                  split: dict) -> dict:
    """What model.json records of the data and the observation (``resume_key`` compares it)."""
    obs = sim_cfg.observation
    lengths = [len(ep.frames) for ep in episodes]
    return {"data": {"files": [str(p) for p in data], "hashes": [ep.content_hash for ep in episodes],
                     "snapshots": lengths, "split": tc.split, "fractions": list(tc.fractions),
                     "windows": {k: len(v) for k, v in split.items()},
                     # the episodes each split draws windows from (split 'episode': disjoint, so a test
                     # episode is never seen in training; split 'time': blocks of every episode)
                     "episodes": {k: sorted({str(data[e]) for e, _ in v}) for k, v in split.items()}},
            "observation": obs.__dict__ | {"channels": list(obs.channels)}, "re": sim_cfg.flow.re,
            "version": package_version(), "torch": torch.__version__}


def train_model(cfg: LearnConfig, episodes: list[EpisodeArrays], split: dict, norm: Normaliser, meta: dict,
                out_dir: Path, resume: bool = False, device: str = "cpu", progress: bool = False,
                init: DynamicsModel | None = None, restart_stale: bool = False) -> tuple[DynamicsModel, dict]:
    """A new model of ``cfg.model.kind`` and its history, saved as the folder ``out_dir``: a network
    trained by ``learn.train.train`` (from ``init``'s weights, else set up on the training data); DMD
    and hdmd fitted in closed form (``fit_new``)."""
    cls = model_classes()[cfg.model.kind]
    if not issubclass(cls, NetworkModel):
        return cls.fit_new(cfg, episodes, split, norm, meta, out_dir, init=init)
    model = cls.for_training(cfg, episodes, split, norm, meta, init)
    return model, train(model, episodes, split, cfg.train, out_dir, resume=resume, device=device, progress=progress,
                        restart_stale=restart_stale)


def train_into_folder(cfg: LearnConfig, episodes: list[EpisodeArrays], split: dict, norm: Normaliser, meta: dict,
                      out_dir: Path, resume: bool, device: str, progress: bool,
                      start: DynamicsModel | None, restart_stale: bool = False) -> tuple[DynamicsModel, dict]:
    """``train_model``; a run that fails before its first model was saved (e.g. a non-finite loss in the
    first epoch) leaves no empty model folder behind."""
    made = not out_dir.exists()
    try:
        return train_model(cfg, episodes, split, norm, meta, out_dir, resume=resume, device=device,
                           progress=progress, init=start, restart_stale=restart_stale)
    except ModelError:
        if made and not (out_dir / "model.pt").exists():
            shutil.rmtree(out_dir, ignore_errors=True)
        raise


def training_result(cfg: LearnConfig, out_dir: Path, model: DynamicsModel, hist: dict, meta: dict, wall: float,
                    warnings: list[str]) -> TrainingRun:
    """The ``TrainingRun``: the budget used (a warning where the safety cap cut it), the loss figure, the
    best epoch (the lowest validation loss: the weights kept)."""
    budget = model.meta.get("budget", {"epochs_run": len(hist["epoch"]), "stopped_by": "closed form",
                                       "budget_cut": False})
    if budget["budget_cut"]:
        warnings.append(f"the safety cap train.max_minutes = {budget['max_minutes']:g} stopped training after "
                        f"{budget['epochs_run']} of {budget['epochs']} epochs: the model depends on the machine's "
                        "speed; raise the cap or lower train.epochs")
    fig = loss_figure(hist, Path(out_dir) / "loss.png")
    best = int(np.argmin(hist["val"])) if hist["val"] else -1
    return TrainingRun(model=cfg.model.kind, out=str(out_dir), epochs=len(hist["epoch"]),
                       updates=int(budget.get("updates", 0)),
                       best_epoch=hist["epoch"][best] if hist["val"] else 0,
                       val_loss=hist["val"][best] if hist["val"] else float("nan"),
                       train_loss=hist["train"][-1] if hist["train"] else float("nan"),
                       windows=meta["data"]["windows"], wall_s=hist["wall_s"][-1] if hist["wall_s"] else wall,
                       stopped_by=budget["stopped_by"], budget_cut=budget["budget_cut"], figure=str(fig),
                       warnings=warnings, fit_frames=model.meta.get("fit_frames", "train"))


@dataclass(frozen=True)
class EvaluationRun:
    """``koop evaluate``'s result: the evaluation, the data it ran on and the files it wrote
    (``to_dict()``: summary.json)."""

    evaluation: Evaluation
    data: list[str]
    files: dict  # csv, table, figures, animation
    warnings: list[str]
    wall_s: float

    def to_dict(self) -> dict:
        return {**self.evaluation.to_dict(), "data": self.data, "files": self.files, "warnings": self.warnings,
                "wall_s": self.wall_s}


def evaluate_files(model_dirs: list[Path], data: list[Path], out_dir: Path, cfg: EvalConfig | None = None,
                   device: str = "cpu", animation: bool = True, max_radius: float | None = None,
                   limits: bool = False, train_data: list[Path] | None = None) -> EvaluationRun:
    """Evaluate saved models on the episode files; writes errors.csv, figures, summary.json.

    ``max_radius`` overrides the models' eigenvalue clip (0: the fitted A as it is). ``limits``
    adds what limits each linear model (``learn.limits``: a global A fitted on its training
    data - ``train_data``, default the files in its model.json - and two oracles).
    """
    model_dirs = paths_arg(model_dirs, "evaluate: model_dirs", "model folders")
    data = paths_arg(data, "evaluate: data", "episode files (.h5)")
    check_output_folder(path_arg(out_dir, "evaluate: out_dir", "a folder"))
    if cfg is not None:
        config_arg(cfg, EvalConfig, "evaluate: cfg")
    if train_data is not None:
        paths_arg(train_data, "evaluate: train_data", "episode files (.h5)", empty_ok=True)  # []: model.json's
    check_max_radius(max_radius)
    models = {}
    for d in model_dirs:
        m = load_model(d, device)
        name = m.name if m.name not in models else f"{m.name}_{len(models)}"
        models[name] = m
    first = next(iter(models.values()))
    cfg = cfg or LearnConfig.from_dict(first.meta["learn_config"]).eval
    episodes = load_episodes(data)  # a bad data file raises its own DataFileError
    t0 = time.perf_counter()
    oracles = None
    if limits:
        extra, oracles = limit_models(models, train_data, max_radius)
        models = {**models, **extra}
    result = evaluate(models, episodes, cfg, oracles=oracles, max_radius=max_radius)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"csv": str(write_errors_csv(result, out_dir / "errors.csv")),
             "table": str(write_text_atomic(out_dir / "table.md", table_markdown(result))),
             "figures": [str(p) for p in error_figures(result, out_dir)]}
    if animation:
        files["animation"] = str(prediction_gif(result, out_dir / "prediction.gif"))
    run = EvaluationRun(result, [str(p) for p in data], files, truncation_warnings(episodes), time.perf_counter() - t0)
    write_json_atomic(out_dir / "summary.json", run.to_dict())
    return run


MODELS_DIR = Path("runs/models")  # koop train's default parent folder: runs/models/<kind>


def model_folders(names: str | None = None, folders: list[Path] | None = None) -> list[Path]:
    """``folders`` and the comma-separated ``names`` (a path, or a folder of runs/models) as model
    folders; none at all is refused."""
    out = [Path(f) for f in folders or []]
    for entry in filter(None, (m.strip() for m in (names or "").split(","))):
        out.append(Path(entry) if Path(entry).is_dir() or "/" in entry else MODELS_DIR / entry)
    if not out:
        raise ConfigError("no model: give --models koopman,dmd (folders in runs/models or paths) or --model DIR")
    return out


def train_rows(r: TrainingRun) -> list[tuple]:
    """(quantity, value, reference, note) rows of a ``train_files`` result."""
    w = r.windows
    return [("model", r.model, None, r.out), ("epochs", r.epochs, None, f"best {r.best_epoch}"),
            ("windows train / val / test", f"{w['train']} / {w['val']} / {w['test']}", None, ""),
            ("training loss", r.train_loss, None, "last epoch"), ("validation loss", r.val_loss, None,
             "best" if r.fit_frames == "train" else f"in-sample: fitted on {r.fit_frames}"),
            ("loss curve", r.figure, None, ""), ("wall time [s]", r.wall_s, None, "")]


def evaluate_tables(run: EvaluationRun) -> list[tuple[str, tuple[str, ...], list[tuple[str, ...]]]]:
    """(title, columns, rows) of an ``evaluate_files`` result: errors per horizon, per single
    step, and (for forced models) the MPC's view."""
    result = run.evaluation
    fits = ", ".join(f"{k} {n}" for k, n in result.history.items())
    seen = ", ".join(f"{k} {n}" for k, n in result.seen.items())
    errors = [(name, h, f"{100 * e['rel_err_mean']:.3f}", f"{100 * e['rel_err_max']:.3f}", ci_text(e),
               f"{100 * e['fluct_err_max']:.1f}", f"{e['probe_err_mean']:.3f}")
              for name, hs in result.summary.items() for h, e in hs.items()]
    steps = list(next(iter(result.table.values())))
    single = [(name, *(f"{100 * row[k]['rel_err']:.3f} / {100 * row[k]['fluct_err']:.1f}" for k in steps))
              for name, row in result.table.items()]
    tables = [(f"koop evaluate: {result.sequences} sequences, history given: {fits}; last frame seen: {seen}; "
               f"eigenvalue clip: {clip_text(result.max_radius)}",
               ("model", "horizon", "rel. error mean [%]", "rel. error max [%]",
                "fluct. error mean [90 % CI] (independent) [%]", "fluct. error max [%]", "probe v error mean"), errors),
              ("mean error at single steps [%]: relative / fluctuation", ("model", *(f"step {k}" for k in steps)), single)]
    if result.control:
        proto = result.control_protocol
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        tables.append((f"the MPC's view: {proto['horizon']} steps from the newest frame after {proto['history']} "
                       "fitted (error / rms of the truth)", ("model", "probe v error", "lift proxy error"),
                       [(name, fmt(view["probe_err_mean"]), fmt(view["lift_err_mean"]))
                        for name, view in result.control.items()]))
    return tables
