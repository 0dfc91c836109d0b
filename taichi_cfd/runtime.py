"""Taichi initialisation: called once by the CLI or a test fixture, never at import."""

from __future__ import annotations

import taichi as ti

ARCHS = ("cpu", "cuda", "vulkan", "metal")


def init_taichi(arch: str = "cpu", threads: int = 2, precision: str = "fp32", debug: bool = False) -> None:
    """(Re)initialise Taichi on ``arch`` with ``threads`` CPU threads.

    ``precision`` sets Taichi's default float type, which types the literals and
    constants (lattice weights, relaxation rates) inside the kernels; it must match the
    solver's population precision.
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown Taichi arch {arch!r}; choose from {', '.join(ARCHS)}")
    ti.init(arch=getattr(ti, arch), cpu_max_num_threads=threads, debug=debug,
            default_fp=ti.f64 if precision == "fp64" else ti.f32, log_level=ti.WARN)


def default_precision() -> str:
    """The precision Taichi was initialised with ('fp32' or 'fp64')."""
    from taichi.lang import impl

    return "fp64" if impl.get_runtime().default_fp == ti.f64 else "fp32"
