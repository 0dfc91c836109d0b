"""Torch's process settings, set once per command: the device, a fixed thread count, determinism.

Same inputs, same numbers: the thread count comes from the config (``train.threads``), not
from the machine's core count (a CPU reduction split over another number of threads adds in
another order), and torch's deterministic algorithms are on. Data order, initialisation and
dropout draw from generators seeded by ``train.seed``.
"""

from __future__ import annotations

import torch

from taichi_cfd.config import ConfigError


def configure_torch(device: str = "cpu", threads: int = 2) -> torch.device:
    """Check ``device`` (cpu, cuda, cuda:N), set torch's CPU threads and deterministic algorithms."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"--device {device!r} is not a torch device: use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device here; use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {device}: koop runs its models on cpu or cuda")
    if not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"train.threads = {threads!r} must be an integer >= 1")
    torch.set_num_threads(threads)
    # warn_only: on CUDA a few kernels have no deterministic form; they warn instead of failing
    torch.use_deterministic_algorithms(True, warn_only=True)
    return dev
