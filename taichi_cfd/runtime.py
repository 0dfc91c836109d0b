"""Taichi initialisation: called once by the CLI or a test fixture, never at import."""

from __future__ import annotations

import atexit
import os
import sys
from contextlib import contextmanager
from pathlib import Path

import taichi as ti
from filelock import FileLock, Timeout
from taichi.lang import impl

ARCHS = ("cpu", "cuda", "vulkan", "metal")


def init_taichi(arch: str = "cpu", threads: int = 2, precision: str = "fp32", debug: bool = False) -> None:
    """(Re)initialise Taichi on ``arch`` with ``threads`` CPU threads.

    ``precision`` sets Taichi's default float type, which types the literals and
    constants (lattice weights, relaxation rates) inside the kernels; it must match the
    solver's population precision.

    ``fast_math=False``: LLVM keeps every float operation as written (no contraction into FMAs, no
    reassociation), so a kernel's rounding does not depend on how its loops are fused or launched:
    one serial launch per interval (``Kernels.step_pairs``, one thread) and a launch per pair of
    steps (more threads) give the same bits. The one-thread step is as fast as with fast math; the
    per-pair path may be ~10 % slower (noisy runs, docs/solver.md).
    """
    global _GENERATION
    if arch not in ARCHS:
        raise ValueError(f"unknown Taichi arch {arch!r}; choose from {', '.join(ARCHS)}")
    _GENERATION += 1  # every field and kernel made before this call is gone
    _memoize_source_positions()
    _memoize_source_lookups()
    with cache_lock():  # ti.init writes the previous program's kernels to the cache, then reads its index
        ti.init(arch=getattr(ti, arch), cpu_max_num_threads=threads, debug=debug, fast_math=False,
                default_fp=ti.f64 if precision == "fp64" else ti.f32, log_level=ti.ERROR if arch != "cpu" else ti.WARN)
    _finish_at_exit()
    global _CURRENT
    _CURRENT = None if debug else (arch, threads, precision)  # what ensure_taichi compares with
    got = running_arch()
    if arch != "cpu" and got != arch:  # Taichi falls back to the CPU; say so once, in one line
        print(f"warning: solver.arch = {arch!r} is not available on this machine; Taichi runs on the {got} "
              f"backend instead (set solver.arch = 'cpu' to silence this)", file=sys.stderr)


def _memoize_source_positions() -> None:
    """Taichi's front end formats a source excerpt (``get_pos_info``: the line, a caret hint,
    textwrap) for every AST node it transforms, kept for error messages: half the time of building
    a kernel (cProfile, the tiny grid: 5.1 of 9.8 s). The excerpt depends only on the node's place
    in its function's source, and the static unrolls (``ti.static(range(Q))``) and inlined
    functions transform the same nodes many times, so it is formatted once per place: the same
    strings, the same kernels. (Taichi 1.7's ``ASTTransformerContext.get_pos_info``; left as it
    is where a Taichi version lacks it.)"""
    from taichi.lang.ast import ast_transformer_utils as utils

    ctx = getattr(utils, "ASTTransformerContext", None)
    original = getattr(ctx, "get_pos_info", None)
    if original is None or getattr(original, "memoized", False):
        return
    excerpts: dict[tuple, str] = {}

    def get_pos_info(self, node) -> str:
        body = getattr(node, "body", None)
        key = (self.file, self.func.func.__qualname__, self.lineno_offset, self.indent, type(node).__name__,
               node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
               body[0].lineno if isinstance(body, list) and body else None)
        if key not in excerpts:
            excerpts[key] = original(self, node)
        return excerpts[key]

    get_pos_info.memoized, get_pos_info.original = True, original
    ctx.get_pos_info = get_pos_info


def _memoize_source_lookups() -> None:
    """The front end also asks ``inspect`` for a function's source file and lines each time it
    transforms the function (a tokenize of the file: 0.5 of 3.6 s of the tiny grid's first
    solver, cProfile), again for every kernel that inlines it. A function's source does not change
    while the process runs, so each is looked up once (``kernel_impl``'s two names; the same lines)."""
    from taichi.lang import kernel_impl

    for name in ("getsourcefile", "getsourcelines"):
        original = getattr(kernel_impl, name, None)
        if original is None or getattr(original, "memoized", False):
            continue
        setattr(kernel_impl, name, _memo(original))


def _memo(lookup):
    found: dict = {}

    def memoized(obj):
        if obj not in found:
            found[obj] = lookup(obj)
        got = found[obj]
        return (list(got[0]), got[1]) if isinstance(got, tuple) else got  # a fresh list of lines each time

    memoized.memoized, memoized.original = True, lookup
    return memoized


_GENERATION = 0  # how many times this process has (re)initialised Taichi
_AT_EXIT = False  # _finish is registered with atexit

CACHE_WAIT_S = 120.0  # longest wait for another process's cache I/O; then Taichi goes ahead unguarded


def cache_path() -> Path:
    """Taichi's offline cache folder (TI_OFFLINE_CACHE_FILE_PATH, else Taichi's default ~/.cache/taichi/ticache)."""
    return Path(os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") or impl.default_cfg().offline_cache_file_path)


@contextmanager
def cache_lock():
    """Hold ``<cache>.koop.lock`` (beside Taichi's offline cache) while Taichi reads or writes the
    cache. Taichi guards the cache with a lock file of its own that it gives up on after 5 x 50 ms,
    printing "Lock .../ticache.lock failed. You can run 'ti cache clean' ..." and skipping the cache:
    that happened when two Dask workers started or finished at once. koop's processes take turns
    here instead (an flock: released when its process dies), so Taichi's lock is always free."""
    path = cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(path) + ".koop.lock", timeout=CACHE_WAIT_S)
        lock.acquire()
    except (OSError, Timeout):  # a read-only home, a stuck holder: no worse than without the lock
        lock = None
    try:
        yield
    finally:
        if lock is not None:
            lock.release()


def _finish() -> None:
    """At exit: end the Taichi program inside ``cache_lock``; ending it writes its new kernels to the cache."""
    with cache_lock():
        ti.reset()


def _finish_at_exit() -> None:
    global _AT_EXIT
    if not _AT_EXIT:
        atexit.register(_finish)
        _AT_EXIT = True


def generation() -> int:
    """Counts ``init_taichi`` calls: a solver made in an earlier generation has lost its fields."""
    return _GENERATION


def running_arch() -> str:
    """The backend Taichi actually runs on: 'cpu' for x64 / arm64, else its name."""
    name = impl.current_cfg().arch.name
    return "cpu" if name in ("x64", "arm64") else name


def default_precision() -> str:
    """The precision Taichi was initialised with ('fp32' or 'fp64')."""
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
