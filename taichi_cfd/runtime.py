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
    global _GENERATION
    if arch not in ARCHS:
        raise ValueError(f"unknown Taichi arch {arch!r}; choose from {', '.join(ARCHS)}")
    _GENERATION += 1  # every field and kernel made before this call is gone
    ti.init(arch=getattr(ti, arch), cpu_max_num_threads=threads, debug=debug,
            default_fp=ti.f64 if precision == "fp64" else ti.f32, log_level=ti.ERROR if arch != "cpu" else ti.WARN)
    got = running_arch()
    if arch != "cpu" and got != arch:  # Taichi falls back to the CPU; say so once, in one line
        import sys

        print(f"warning: solver.arch = {arch!r} is not available on this machine; Taichi runs on the {got} "
              f"backend instead (set solver.arch = 'cpu' to silence this)", file=sys.stderr)


_GENERATION = 0  # how many times this process has (re)initialised Taichi


def generation() -> int:
    """Counts ``init_taichi`` calls: a solver made in an earlier generation has lost its fields."""
    return _GENERATION


def running_arch() -> str:
    """The backend Taichi actually runs on: 'cpu' for x64 / arm64, else its name."""
    from taichi.lang import impl

    name = impl.current_cfg().arch.name
    return "cpu" if name in ("x64", "arm64") else name


def default_precision() -> str:
    """The precision Taichi was initialised with ('fp32' or 'fp64')."""
    from taichi.lang import impl

    return "fp64" if impl.get_runtime().default_fp == ti.f64 else "fp32"


_CURRENT: tuple | None = None  # the settings this process's runtime was initialised with by ensure_taichi


def ensure_taichi(arch: str = "cpu", threads: int = 2, precision: str = "fp32") -> None:
    """Initialise Taichi once per process for these settings (a Dask worker, a Gymnasium env);
    re-initialising would free the fields of solvers that already exist, so it happens only
    when the settings change."""
    global _CURRENT
    settings = (arch, threads, precision)
    if _CURRENT != settings:
        init_taichi(*settings)
        _CURRENT = settings
