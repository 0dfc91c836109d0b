"""The trainer of every network model (``learn.koopman``, ``learn.vbf``) on ``koop sim`` windows.

The model gives the objective (``model.loss``); this module feeds it batches and runs the
optimisation. Batches are built from ``group`` consecutive windows of T + 1 frames at a time
and every distinct frame of a batch is normalised and passed once (consecutive windows share
T of their T + 1 frames), with an index (B, T + 1) into them.

Adam with L2 weight decay, global-norm clipping, halving the learning rate on a validation
plateau, early stop after ``max_decays`` halvings. The budget is ``epochs`` (a count of work, so the
same config trains the same model on any machine); ``max_minutes`` is only a safety cap, and when
it stops a run the model says so (``meta["budget"]["budget_cut"]``, in model.json). Every epoch writes
``checkpoint.pt`` atomically (loaded with ``weights_only=True`` by ``resume``); the best
validation weights are saved as the model folder (``model.pt``, ``model.json``).

The steps of ``train``: ``start_run`` (seeds, optimiser, schedule), ``resume_run`` (from the
checkpoint), then per epoch ``train_epoch`` (the updates) and ``end_epoch`` (validation, best
weights, checkpoint), and ``finish`` (best weights back, ``stop_reason``, the model folder).
The models never import this module: ``learn.pipeline.train_model`` brings the two together.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from rich.console import Console
from rich.progress import (BarColumn, Progress, TaskID, TaskProgressColumn, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

from learn.config import TrainConfig
from learn.data import EpisodeArrays, Normaliser
from learn.files import load_torch, save_atomic
from taichi_cfd.figures import save_figure
from taichi_cfd.errors import ModelError

# matplotlib is imported in loss_figure, the one place that draws: importing the trainer does not start it

if TYPE_CHECKING:  # the trainer knows the model's interface, not its module (imports run one way)
    from learn.dynamics import NetworkModel


def batch_frames(episodes: list[EpisodeArrays], wins: list[tuple[int, int]], window: int, norm: Normaliser,
                 device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The distinct frames F (M, C, H, W) of the windows, normalised; index (B, T+1) into F; inputs (B, T+1)."""
    keys = sorted({(e, i + k) for e, i in wins for k in range(window)})
    pos = {key: j for j, key in enumerate(keys)}
    f = torch.from_numpy(np.stack([episodes[e].frames[i] for e, i in keys]))
    idx = torch.tensor([[pos[(e, i + k)] for k in range(window)] for e, i in wins])
    u = torch.from_numpy(np.stack([episodes[e].u[i: i + window] for e, i in wins]))
    return norm.apply(f.to(device)), idx.to(device), u.to(device)


def batches(windows: list[tuple[int, int]], cfg: TrainConfig, gen: torch.Generator | None):
    """Batches of ``cfg.batch`` windows made of groups of ``cfg.group`` consecutive ones (shuffled by group)."""
    groups = [windows[s: s + cfg.group] for s in range(0, len(windows), cfg.group)]
    order = torch.randperm(len(groups), generator=gen).tolist() if gen is not None else range(len(groups))
    per = max(1, cfg.batch // cfg.group)
    order = list(order)
    for s in range(0, len(order), per):
        yield [w for g in order[s: s + per] for w in groups[g]]


def resume_key(meta: dict) -> str:
    """What a checkpoint must share with a run to continue it: all but the budget (epochs, minutes)
    and the spelling of the data paths (the data are identified by their content hashes)."""
    m = json.loads(json.dumps(meta))
    m.pop("history", None)
    m.get("data", {}).pop("files", None)
    m.pop("budget", None)
    for k in ("epochs", "max_updates", "max_minutes", "threads"):
        m.get("learn_config", {}).get("train", {}).pop(k, None)
    return json.dumps(m, sort_keys=True)


def _progress(enabled: bool) -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=Console(file=sys.stderr), disable=not enabled)


def evaluate_loss(model: NetworkModel, episodes, windows, cfg: TrainConfig, device) -> float:
    """The model's loss over ``windows`` in evaluation mode (batch statistics frozen, no sampling)."""
    model.net.eval()
    with torch.no_grad():
        vals = [(model.loss(*batch_frames(episodes, w, cfg.window, model.norm, device), cfg).item(), len(w))
                for w in batches(windows, cfg, None)]
    return float(sum(v * n for v, n in vals) / max(1, sum(n for _, n in vals)))


# per epoch: its number, mean batch loss, validation loss, the learning rate it ran with, wall s since the run began
HISTORY = ("epoch", "train", "val", "lr", "wall_s")


@dataclass(frozen=True)
class Budget:
    """The work a run may do, counted in optimiser updates (batches), so that it is the same on any machine."""

    per_epoch: int  # batches per epoch
    total: int  # epochs x per_epoch, or train.max_updates where that is fewer
    epochs: int  # the epochs it allows: ceil(total / per_epoch)
    by_updates: bool  # train.max_updates is the tighter limit

    @classmethod
    def of(cls, cfg: TrainConfig, per_epoch: int) -> "Budget":
        full = cfg.epochs * per_epoch
        total = full if cfg.max_updates <= 0 else min(full, cfg.max_updates)
        return cls(per_epoch, total, -(-total // per_epoch), total < full)


@dataclass
class RunState:
    """A run between updates (mutable): the optimiser, the plateau schedule, the batch shuffle and what
    ``checkpoint.pt`` carries beside the weights; the wall clock and the two budget flags."""

    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau
    gen: torch.Generator  # the shuffle of the training batches
    hist: dict[str, list]  # HISTORY -> one value per epoch done
    epoch: int = 0  # epochs done
    updates: int = 0  # optimiser updates done (batches), the budget's unit
    best: float = float("inf")  # the lowest validation loss so far
    decays: int = 0  # halvings of the learning rate so far
    best_state: dict | None = None  # the weights that scored ``best``
    t0: float = 0.0  # perf_counter() at which the run (earlier sessions included) began
    cut: bool = False  # the safety cap train.max_minutes stopped the run
    capped: bool = False  # the update budget is spent

    @property
    def lr(self) -> float:
        return self.opt.param_groups[0]["lr"]

    def wall(self) -> float:
        return time.perf_counter() - self.t0

    def plateau(self, cfg: TrainConfig) -> bool:
        return self.decays >= cfg.max_decays  # the early stop after train.max_decays halvings

    def stopped(self, cfg: TrainConfig) -> bool:
        return self.cut or self.plateau(cfg) or self.capped


def stop_reason(cut: bool, plateau: bool, capped: bool, by_updates: bool) -> str:
    """Why a run ended (``stopped_by`` in model.json): the first of these that holds, else 'epochs'."""
    reasons = (("time cap", cut),  # the safety cap train.max_minutes
               ("plateau", plateau),  # train.max_decays halvings of the learning rate
               ("updates", capped and by_updates))  # train.max_updates, where tighter than train.epochs
    return next((reason for reason, holds in reasons if holds), "epochs")


@dataclass(frozen=True)
class TrainingSetup:
    """What a run trains on and within, fixed for the whole run."""

    model: NetworkModel
    episodes: list[EpisodeArrays]
    train: list[tuple[int, int]]  # training windows (episode, start)
    val: list[tuple[int, int]]  # validation windows; the training ones where there are none
    cfg: TrainConfig
    device: str
    budget: Budget


def start_run(model: NetworkModel, cfg: TrainConfig, device) -> RunState:
    """Seed torch and the batch shuffle, place the network, make Adam (L2 weight decay) and the schedule
    that halves the learning rate after ``cfg.patience`` epochs without a better validation loss."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model.net.to(device).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.patience)
    return RunState(opt, sched, gen, {k: [] for k in HISTORY})


def resume_run(run: RunState, net: torch.nn.Module, path: Path, key: str, device) -> None:
    """Continue from ``checkpoint.pt`` where it stopped (weights, optimiser, schedule, both random states,
    history, best weights); refuse one of another config or data set (``key``: ``resume_key``), or damaged."""
    checkpoint = load_torch(path, "delete it and train afresh (without --resume)", device)
    if checkpoint.get("meta") != key:
        raise ModelError(f"{path}: written for another config or data set; train afresh "
                         "(a new --out) or use the same config and data")
    try:
        net.load_state_dict(checkpoint["model"])
        run.opt.load_state_dict(checkpoint["opt"])
        run.sched.load_state_dict(checkpoint["sched"])
        run.gen.set_state(checkpoint["gen"])
        torch.set_rng_state(checkpoint["rng"])
        run.hist, run.epoch, run.best, run.decays, run.best_state = (
            checkpoint["hist"], checkpoint["epoch"], checkpoint["best"], checkpoint["decays"], checkpoint["best_model"])
        run.updates = int(checkpoint["updates"])
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise ModelError(f"{path}: damaged or of another koop version ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:120] if str(e) else ''}); delete it and train afresh") from None


def start_clock(run: RunState, cfg: TrainConfig, budget: Budget) -> None:
    """The wall clock goes on from the history's last entry; a resumed run may be over a budget already."""
    wall0 = run.hist["wall_s"][-1] if run.hist["wall_s"] else 0.0
    run.t0 = time.perf_counter() - wall0
    run.cut = cfg.max_minutes > 0 and wall0 > 60 * cfg.max_minutes  # the safety cap, not the budget
    run.capped = run.updates >= budget.total  # the update budget is spent


def save_checkpoint(run: RunState, model: NetworkModel, key: str, path: Path) -> None:
    """``checkpoint.pt``, written atomically: all that ``resume_run`` needs to continue the run bit for bit."""
    save_atomic({"model": model.net.state_dict(), "opt": run.opt.state_dict(), "sched": run.sched.state_dict(),
                 "gen": run.gen.get_state(), "rng": torch.get_rng_state(), "hist": run.hist, "epoch": run.epoch,
                 "updates": run.updates, "best": run.best, "decays": run.decays, "best_model": run.best_state, "meta": key,
                 "norm_mean": torch.from_numpy(model.norm.mean), "norm_std": torch.from_numpy(model.norm.std)}, path)


@dataclass(frozen=True)
class ProgressDisplay:
    """The bar (updated after every batch and, with the epoch's validation loss, after every epoch) and,
    with ``lines``, one line per epoch, also in logs where the bar is not drawn."""

    bar: Progress
    task: TaskID
    epochs: int  # the epochs the budget allows
    lines: bool

    @classmethod
    def start(cls, bar: Progress, run: RunState, budget: Budget, lines: bool) -> "ProgressDisplay":
        task = bar.add_task("training", total=budget.total, completed=min(run.updates, budget.total),
                            info=f"epoch {run.epoch}/{budget.epochs}")
        return cls(bar, task, budget.epochs, lines)

    def batch(self, epoch: int, losses: list[float], run: RunState) -> None:
        """During epoch ``epoch`` (0-based): its mean batch loss so far, the previous epoch's validation loss."""
        v_last = f"{run.hist['val'][-1]:.4f}" if run.hist["val"] else "-"
        self.bar.update(self.task, advance=1, info=f"epoch {epoch + 1}/{self.epochs}  loss {np.mean(losses):.4f}  "
                                                   f"val {v_last}  lr {run.lr:.2g}")

    def epoch_done(self, hist: dict) -> None:
        """After an epoch's validation: the bar and the line both show that epoch's numbers."""
        self.bar.update(self.task, info=f"epoch {hist['epoch'][-1]}/{self.epochs}  loss {hist['train'][-1]:.4f}  "
                                        f"val {hist['val'][-1]:.4f}  lr {hist['lr'][-1]:.2g}")
        if self.lines:
            self.bar.console.print(f"epoch {hist['epoch'][-1]}: loss {hist['train'][-1]:.5f}  "
                                   f"val {hist['val'][-1]:.5f}  lr {hist['lr'][-1]:.2g}  {hist['wall_s'][-1]:.0f} s")


def train_epoch(setup: TrainingSetup, run: RunState, epoch: int, show: ProgressDisplay) -> list[float]:
    """One pass over the shuffled training batches: loss, clipped gradient, Adam step. Ends after the batch
    that passes the safety cap (``run.cut``) or spends the update budget (``run.capped``); the batch losses."""
    model, cfg, budget = setup.model, setup.cfg, setup.budget
    model.net.train()
    losses = []
    for k, wins in enumerate(batches(setup.train, cfg, run.gen)):
        loss = model.loss(*batch_frames(setup.episodes, wins, cfg.window, model.norm, setup.device), cfg,
                          progress=epoch + k / budget.per_epoch)
        if not torch.isfinite(loss):
            raise ModelError(
                f"training stopped at epoch {epoch + 1}, batch {k + 1}: the loss is {loss.item()} "
                f"(lr {run.lr:.3g}); lower train.lr, or check the data files "
                "(koop show) for blown-up snapshots; the best finite model so far is kept")
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.net.parameters(), cfg.clip)
        run.opt.step()
        run.updates += 1
        losses.append(loss.item())
        show.batch(epoch, losses, run)
        if cfg.max_minutes > 0 and run.wall() > 60 * cfg.max_minutes:
            run.cut = True
            break
        if run.updates >= budget.total:  # the update budget: validate, save, stop
            run.capped = True
            break
    return losses


def end_epoch(setup: TrainingSetup, run: RunState, epoch: int, losses: list[float], out_dir: Path, key: str) -> None:
    """Validate; step the plateau schedule (counting halvings); keep the best weights and save them as the
    model folder; append the epoch to the history; write ``checkpoint.pt``."""
    model = setup.model
    val_loss = evaluate_loss(model, setup.episodes, setup.val, setup.cfg, setup.device)
    lr = run.lr
    run.sched.step(val_loss)
    if run.lr < lr:
        run.decays += 1
    if val_loss < run.best:
        run.best = val_loss
        run.best_state = {k: t.detach().clone() for k, t in model.net.state_dict().items()}
        model.save(out_dir)  # the best model so far is always on disk
    for k, x in zip(run.hist, (epoch + 1, float(np.mean(losses)), val_loss, lr, run.wall())):
        run.hist[k].append(x)
    run.epoch = epoch + 1
    save_checkpoint(run, model, key, out_dir / "checkpoint.pt")


def finish(model: NetworkModel, run: RunState, cfg: TrainConfig, budget: Budget, out_dir: Path) -> dict:
    """Load the best weights; record the budget and why the run stopped (``meta['budget']``) and the
    history; say so when the safety cap cut the run; save the model folder. Returns the history."""
    if run.best_state is not None:
        model.net.load_state_dict(run.best_state)
    done = run.hist["epoch"][-1] if run.hist["epoch"] else 0
    reason = stop_reason(run.cut, run.plateau(cfg), run.capped, budget.by_updates)
    model.meta["budget"] = {"epochs": cfg.epochs, "max_updates": cfg.max_updates, "epochs_run": done,
                            "updates": run.updates, "stopped_by": reason, "budget_cut": bool(run.cut), "max_minutes": cfg.max_minutes}
    if run.cut:
        Console(file=sys.stderr).print(
            f"training stopped by the safety cap train.max_minutes = {cfg.max_minutes:g} after {done} of "
            f"{cfg.epochs} epochs: this model depends on the machine's speed (raise the cap or lower train.epochs)")
    model.meta["history"] = run.hist
    model.save(out_dir)
    return run.hist


def train(model: NetworkModel, episodes: list[EpisodeArrays], split: dict[str, list[tuple[int, int]]],
          cfg: TrainConfig, out_dir: Path, resume: bool = False, device: str = "cpu",
          progress: bool = False, on_epoch=None, restart_stale: bool = False) -> dict:
    """Train ``model`` in place (ending with its best validation weights); returns the history.

    ``resume``: continue from ``out_dir/checkpoint.pt`` where there is one; one of another config or data
    set is refused, or with ``restart_stale`` (a pipeline stage rerun after its inputs changed) trained over
    afresh, and said so. ``on_epoch(epochs done, history)`` after every epoch."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = start_run(model, cfg, device)
    key = resume_key(model.meta)
    ckpt = out_dir / "checkpoint.pt"
    if resume and ckpt.exists():
        if restart_stale and load_torch(ckpt, "delete it", device).get("meta") != key:
            Console(file=sys.stderr).print(f"{ckpt}: of another config or data set; training afresh")
        else:
            resume_run(run, model.net, ckpt, key, device)
    budget = Budget.of(cfg, len(list(batches(split["train"], cfg, None))))
    setup = TrainingSetup(model, episodes, split["train"], split["val"] or split["train"], cfg, device, budget)
    start_clock(run, cfg, budget)
    with _progress(progress) as bar:
        show = ProgressDisplay.start(bar, run, budget, progress)
        for epoch in range(run.epoch, cfg.epochs):
            if run.stopped(cfg):
                break
            losses = train_epoch(setup, run, epoch, show)
            end_epoch(setup, run, epoch, losses, out_dir, key)
            show.epoch_done(run.hist)
            if on_epoch is not None:
                on_epoch(epoch + 1, run.hist)
    return finish(model, run, cfg, budget, out_dir)


def loss_figure(hist: dict, path: Path) -> Path:
    """Training and validation loss per epoch (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=150)
    ax.semilogy(hist["epoch"], hist["train"], "o-", ms=3, label="training")
    ax.semilogy(hist["epoch"], hist["val"], "s-", ms=3, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel(r"$\|X-\hat X\|^2+\|Y-\hat Y\|^2$ (standardised)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)
