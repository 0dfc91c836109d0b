"""Training of the Deep Koopman model (REFERENCE.md 1) on ``koop sim`` windows.

Per window of T + 1 frames: encode, fit A by ridge least squares on the first
``fit_fraction`` of the T transitions (given the global B), roll out c^_{t+1} = A c^_t + B u_t
from c_1 over all T steps, decode, and minimise ||X - X^||^2 + ||Y - Y^||^2 (X = frames 1..T,
Y = frames 2..T+1). (Each window is encoded on its own; encoding the frames that
overlapping windows share only once is still to do.) Adam with L2 weight decay, global-norm clipping, halving the learning rate on a validation
plateau and stopping after ``max_decays`` halvings. A checkpoint is written atomically every
epoch and loaded with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from learn.data import EpisodeArrays, Normaliser, gather
from learn.linear import fit_a, rollout
from learn.model import KoopmanAutoencoder


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (section ``[train]``)."""

    window: int = 33
    """Frames per window, T + 1."""
    stride: int = 1
    """Offset between staggered windows."""
    batch: int = 8
    """Windows per batch."""
    epochs: int = 50
    lr: float = 7.5e-4
    weight_decay: float = 1e-4
    clip: float = 5.0
    """Global gradient-norm clip."""
    patience: int = 2
    """Epochs without validation improvement before the learning rate is halved."""
    max_decays: int = 3
    """Stop after this many halvings."""
    fit_fraction: float = 0.5
    """A is fitted on this fraction of the T transitions (the paper: half)."""
    ridge: float = 1.0
    """Ridge lambda of the least-squares fit."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.window < 3:
            raise ValueError(f"train.window = {self.window} must be >= 3")
        if not 0 < self.fit_fraction <= 1:
            raise ValueError(f"train.fit_fraction = {self.fit_fraction} must lie in (0, 1]")


def window_loss(model: KoopmanAutoencoder, x: torch.Tensor, u: torch.Tensor | None, cfg: TrainConfig) -> torch.Tensor:
    """The paper's loss for a batch of normalised windows x (B, T+1, C, H, W), inputs u (B, T+1)."""
    t1 = x.shape[1]
    c = model.encode(x)  # (B, T+1, k)
    n = max(1, round(cfg.fit_fraction * (t1 - 1)))
    uu = u[..., None] if (u is not None and model.b is not None) else None
    a = fit_a(c, uu, model.b, n=n, ridge=cfg.ridge)
    pred = model.decode(rollout(a, c[:, 0], t1, uu, model.b))  # (B, T+1, C, H, W)
    return ((pred[:, :-1] - x[:, :-1]) ** 2).mean() + ((pred[:, 1:] - x[:, 1:]) ** 2).mean()


def _batches(windows: list[tuple[int, int]], size: int, gen: torch.Generator | None):
    order = torch.randperm(len(windows), generator=gen).tolist() if gen is not None else range(len(windows))
    idx = list(order)
    for s in range(0, len(idx), size):
        yield [windows[i] for i in idx[s: s + size]]


def _gather(episodes: list[EpisodeArrays], wins, window: int, norm: Normaliser, device):
    x, u = gather(episodes, wins, window)
    return norm.apply(x.to(device)), u.to(device)


def save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(model: KoopmanAutoencoder, episodes: list[EpisodeArrays], split: dict[str, list[tuple[int, int]]],
          norm: Normaliser, cfg: TrainConfig, out_dir: Path, meta: dict, resume: bool = False,
          device: str = "cpu", on_epoch=None) -> dict:
    """Train ``model`` in place; returns the history. Checkpoint: ``out_dir/checkpoint.pt``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.patience)
    hist = {"epoch": [], "train": [], "val": [], "lr": [], "wall_s": []}
    start, best, decays = 0, float("inf"), 0
    if resume:
        ck = torch.load(ckpt_path, weights_only=True, map_location=device)
        if ck["meta"] != json.dumps(meta, sort_keys=True):
            raise ValueError(f"{ckpt_path}: written for another config or data set; train afresh or use the same")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        gen.set_state(ck["gen"])
        torch.set_rng_state(ck["rng"])
        hist, start, best, decays = ck["hist"], ck["epoch"], ck["best"], ck["decays"]
    t0 = time.perf_counter()
    for epoch in range(start, cfg.epochs):
        model.train()
        losses = []
        for wins in _batches(split["train"], cfg.batch, gen):
            x, u = _gather(episodes, wins, cfg.window, norm, device)
            loss = window_loss(model, x, u, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            losses.append(loss.item())
        model.eval()
        with torch.no_grad():
            val = [window_loss(model, *_gather(episodes, w, cfg.window, norm, device), cfg).item()
                   for w in _batches(split["val"] or split["train"], cfg.batch, None)]
        v = float(np.mean(val))
        lr = opt.param_groups[0]["lr"]
        sched.step(v)
        if opt.param_groups[0]["lr"] < lr:
            decays += 1
        best = min(best, v)
        for k, x in zip(hist, (epoch + 1, float(np.mean(losses)), v, lr, time.perf_counter() - t0)):
            hist[k].append(x)
        save_atomic({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                     "gen": gen.get_state(), "rng": torch.get_rng_state(), "hist": hist, "epoch": epoch + 1,
                     "best": best, "decays": decays, "meta": json.dumps(meta, sort_keys=True),
                     "norm_mean": torch.from_numpy(norm.mean), "norm_std": torch.from_numpy(norm.std),
                     "train_config": json.dumps(asdict(cfg))}, ckpt_path)
        if on_epoch is not None:
            on_epoch(epoch + 1, hist)
        if decays >= cfg.max_decays:
            break
    return hist
