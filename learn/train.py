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
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from learn.config import TrainConfig
from learn.data import EpisodeArrays, Normaliser
from learn.files import load_torch, save_atomic
from taichi_cfd.datafile import save_figure
from taichi_cfd.errors import ModelError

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


def train(model: NetworkModel, episodes: list[EpisodeArrays], split: dict[str, list[tuple[int, int]]],
          cfg: TrainConfig, out_dir: Path, resume: bool = False, device: str = "cpu",
          progress: bool = False, on_epoch=None) -> dict:
    """Train ``model`` in place (ending with its best validation weights); returns the history."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    net, norm = model.net, model.norm
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    net.to(device).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.patience)
    meta = resume_key(model.meta)
    hist = {"epoch": [], "train": [], "val": [], "lr": [], "wall_s": []}
    start, best, decays, best_state, wall0 = 0, float("inf"), 0, None, 0.0
    if resume and ckpt_path.exists():
        ck = load_torch(ckpt_path, "delete it and train afresh (without --resume)", device)
        if ck.get("meta") != meta:
            raise ModelError(f"{ckpt_path}: written for another config or data set; train afresh "
                             "(a new --out) or use the same config and data")
        try:
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
            sched.load_state_dict(ck["sched"])
            gen.set_state(ck["gen"])
            torch.set_rng_state(ck["rng"])
            hist, start, best, decays, best_state = ck["hist"], ck["epoch"], ck["best"], ck["decays"], ck["best_model"]
        except (KeyError, RuntimeError, ValueError, TypeError) as e:
            raise ModelError(f"{ckpt_path}: damaged or of another koop version ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:120] if str(e) else ''}); delete it and train afresh") from None
        wall0 = hist["wall_s"][-1] if hist["wall_s"] else 0.0
    val_windows = split["val"] or split["train"]
    n_batches = len(list(batches(split["train"], cfg, None)))
    t0 = time.perf_counter() - wall0
    cut = cfg.max_minutes > 0 and wall0 > 60 * cfg.max_minutes  # the safety cap, not the budget
    total = cfg.epochs * n_batches if cfg.max_updates <= 0 else min(cfg.epochs * n_batches, cfg.max_updates)
    capped = start * n_batches >= total  # the update budget is spent
    shown = -(-total // n_batches)  # the epochs the budget allows
    stopped = decays >= cfg.max_decays or cut or capped
    with _progress(progress) as bar:
        task = bar.add_task("training", total=total, completed=min(start * n_batches, total),
                            info=f"epoch {start}/{shown}")
        for epoch in range(start, cfg.epochs):
            if stopped:
                break
            net.train()
            losses = []
            for k, wins in enumerate(batches(split["train"], cfg, gen)):
                loss = model.loss(*batch_frames(episodes, wins, cfg.window, norm, device), cfg,
                                  progress=epoch + k / n_batches)
                if not torch.isfinite(loss):
                    raise ModelError(
                        f"training stopped at epoch {epoch + 1}, batch {k + 1}: the loss is {loss.item()} "
                        f"(lr {opt.param_groups[0]['lr']:.3g}); lower train.lr, or check the data files "
                        "(koop show) for blown-up snapshots; the best finite model so far is kept")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip)
                opt.step()
                losses.append(loss.item())
                v_last = f"{hist['val'][-1]:.4f}" if hist["val"] else "-"
                bar.update(task, advance=1, info=f"epoch {epoch + 1}/{shown}  loss {np.mean(losses):.4f}  "
                                                 f"val {v_last}  lr {opt.param_groups[0]['lr']:.2g}")
                if cfg.max_minutes > 0 and time.perf_counter() - t0 > 60 * cfg.max_minutes:
                    stopped = cut = True
                    break
                if epoch * n_batches + k + 1 >= total:  # the update budget: validate, save, stop
                    stopped = capped = True
                    break
            v = evaluate_loss(model, episodes, val_windows, cfg, device)
            lr = opt.param_groups[0]["lr"]
            sched.step(v)
            if opt.param_groups[0]["lr"] < lr:
                decays += 1
            if v < best:
                best = v
                best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
                model.save(out_dir)  # the best model so far is always on disk
            for k, x in zip(hist, (epoch + 1, float(np.mean(losses)), v, lr, time.perf_counter() - t0)):
                hist[k].append(x)
            save_atomic({"model": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                         "gen": gen.get_state(), "rng": torch.get_rng_state(), "hist": hist, "epoch": epoch + 1,
                         "best": best, "decays": decays, "best_model": best_state, "meta": meta,
                         "norm_mean": torch.from_numpy(norm.mean), "norm_std": torch.from_numpy(norm.std)}, ckpt_path)
            if progress:  # one line per epoch, also in logs where the bar is not drawn
                bar.console.print(f"epoch {epoch + 1}: loss {hist['train'][-1]:.5f}  val {v:.5f}  lr {lr:.2g}  "
                                  f"{hist['wall_s'][-1]:.0f} s")
            if on_epoch is not None:
                on_epoch(epoch + 1, hist)
            stopped = stopped or decays >= cfg.max_decays
    if best_state is not None:
        net.load_state_dict(best_state)
    done = hist["epoch"][-1] if hist["epoch"] else 0
    reason = "time cap" if cut else "plateau" if decays >= cfg.max_decays else \
        "updates" if capped and total < cfg.epochs * n_batches else "epochs"
    model.meta["budget"] = {"epochs": cfg.epochs, "max_updates": cfg.max_updates, "epochs_run": done, "stopped_by": reason, "budget_cut": bool(cut),
                      "max_minutes": cfg.max_minutes}
    if cut:
        Console(file=sys.stderr).print(
            f"training stopped by the safety cap train.max_minutes = {cfg.max_minutes:g} after {done} of "
            f"{cfg.epochs} epochs: this model depends on the machine's speed (raise the cap or lower train.epochs)")
    model.meta["history"] = hist
    model.save(out_dir)
    return hist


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
