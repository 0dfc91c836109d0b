"""Taichi initialisation: called once by the CLI or a test fixture, never at import."""

from __future__ import annotations

import taichi as ti

_ARCHS = {"cpu": "cpu", "cuda": "cuda", "vulkan": "vulkan", "metal": "metal"}


def init_taichi(arch: str = "cpu", threads: int = 2, debug: bool = False) -> None:
    """(Re)initialise Taichi on ``arch`` with ``threads`` CPU threads."""
    if arch not in _ARCHS:
        raise ValueError(f"unknown Taichi arch {arch!r}; choose from {', '.join(_ARCHS)}")
    ti.init(arch=getattr(ti, _ARCHS[arch]), cpu_max_num_threads=threads, debug=debug,
            log_level=ti.WARN, offline_cache=True)
