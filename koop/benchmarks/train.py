"""Training throughput of the Deep Koopman model at a config's input size and widths.

One timed step = the full training step of ``learn.train``: encode the distinct frames of a
batch, fit A, roll out, decode every window, backward, Adam. Synthetic frames of the config's
shape stand in for data (the arithmetic does not depend on the values). Timed in fp32, in bf16 autocast, and in bf16 with windows that share no frame (what
encoding each window on its own would cost). Reported:
windows/s, frames/s = windows/s x (T + 1) (window frames consumed per second), and the
epoch time for the config's data set size.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from learn.config import LearnConfig
from learn.data import EpisodeArrays, Normaliser
from learn.model import KoopmanAutoencoder
from learn.koopman import koopman_loss
from learn.train import batch_frames, batches
from taichi_cfd.config import Config, ConfigError


def bench_train(sim_cfg: Config, cfg: LearnConfig, n_batches: int = 3, device: str = "cpu") -> dict:
    if n_batches < 1:
        raise ConfigError(f"n_batches = {n_batches} must be >= 1 (timed batches per setting)")
    obs, tc, mc = sim_cfg.observation, cfg.train, cfg.model
    c, h, w = len(obs.channels), obs.ny, obs.nx
    n_frames = tc.batch * tc.window  # room for windows that share no frame
    rng = np.random.default_rng(0)
    ep = EpisodeArrays(None, rng.standard_normal((n_frames, c, h, w), dtype=np.float32),
                       rng.uniform(-1, 1, n_frames).astype(np.float32), list(obs.channels), "")
    staggered = [(0, i * tc.stride) for i in range(tc.batch)]  # as in training: consecutive windows share frames
    disjoint = [(0, i * tc.window) for i in range(tc.batch)]  # what encoding window by window costs
    norm = Normaliser(np.zeros(c, np.float32), np.ones(c, np.float32))
    n_train = max(0, (int(tc.fractions[0] * sim_cfg.sim.snapshots) - tc.window) // tc.stride + 1)
    out = {"input": f"{c} x {h} x {w}", "widths": list(mc.widths), "latent": mc.latent, "batch": tc.batch,
           "group": tc.group, "window": tc.window, "train_windows": n_train, "threads": torch.get_num_threads()}
    for prec, wins in (("fp32", staggered), ("bf16", staggered), ("bf16_unshared", disjoint)):
        torch.manual_seed(0)
        net = KoopmanAutoencoder(c, h, w, mc.widths, mc.latent, 1 if mc.forced else 0).to(device)
        net = net.to(memory_format=torch.channels_last)
        opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
        run_cfg = replace(tc, bf16=prec.startswith("bf16"))
        batch = next(iter(batches(wins, run_cfg, None)))
        frames, idx, u = batch_frames([ep], batch, tc.window, norm, device)
        times = []
        for k in range(n_batches + 1):  # the first step warms up (allocations, oneDNN kernels)
            t0 = time.perf_counter()
            loss = koopman_loss(net, frames, idx, u, run_cfg, tc.fit_steps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if k:
                times.append(time.perf_counter() - t0)
        dt = float(np.median(times))
        out[prec] = {"step_s": dt, "windows_per_s": len(batch) / dt, "frames_per_s": len(batch) * tc.window / dt,
                     "encoded_frames": int(frames.shape[0]), "decoded_frames": int(idx.numel())}
    out["bf16_speedup"] = out["fp32"]["step_s"] / out["bf16"]["step_s"]
    out["sharing_speedup"] = out["bf16_unshared"]["step_s"] / out["bf16"]["step_s"]
    return out


def table(results: dict) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """(columns, rows) of ``bench_train`` results by config name."""
    rows = []
    for name, r in results.items():
        for prec in ("fp32", "bf16", "bf16_unshared"):
            p = r[prec]
            rows.append((name, r["input"], prec, f"{p['frames_per_s']:.1f}", f"{p['windows_per_s']:.2f}",
                         f"{r['train_windows'] / p['windows_per_s']:.0f} ({r['train_windows']} windows)"))
    return ("config", "input", "precision", "frames/s", "windows/s", "s per epoch"), rows
