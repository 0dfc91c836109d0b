"""Throughput of the full cylinder step (boundaries included) beside its references, in one run.

For each grid (the config's, and the same domain at ``scale`` times the resolution each way,
``scale^2`` times the cells) and each CPU thread count, timed in the same process with the
repeats interleaved (a slow phase of the machine falls on every implementation alike):

- ``taichi``: ``Solver.step`` with the default blocked SIMD kernel (``solver.kernel = "blocked"``) and
  ``solver.threads`` = the thread count: at one thread the steps between two divergence checks run as one
  serial launch (``Kernels.step_pairs``), at more a launch per two steps;
- ``taichi_pairs`` (one thread): the same solver with a launch per two steps, what the serial launch saves;
- ``taichi_reference``: the same with the earlier scalar-layout kernel (``"reference"``);
- ``numba``: the bulk update alone (interior nodes, no boundary pass) as a plain numba loop
  nest, the compiled-code reference (skipped, with the reason, when numba is absent);
- ``numpy``: the numpy oracle of the whole step (``koop/benchmarks/numpy_lbm.py``);
- ``copy``: a Taichi kernel that copies one population buffer into the other, the memory
  bandwidth line: an update reads and writes Q values per cell (72 B in fp32), so
  ``MLUPS x 72 B`` against the copy's GB/s is the fraction of the bandwidth a kernel uses.

MLUPS = cells x steps / seconds / 1e6, best of ``repeats``, after a warm-up that compiles.
"""


import dataclasses
import math
import time

import numpy as np
import taichi as ti

from koop.benchmarks.numba_lbm import NumbaBulk, numba_available
from koop.benchmarks.numpy_lbm import NumpyLBM
from taichi_cfd.config import Config
from taichi_cfd.errors import ConfigError
from taichi_cfd.lattice import Q
from taichi_cfd.runtime import init_taichi
from taichi_cfd.solver import Solver

# numba is imported in _runs, once numba_available() says it is installed (an optional dependency)


def scaled(config: Config, scale: int) -> Config:
    """The same flow at ``scale`` times the cells per diameter (``scale^2`` times the cells)."""
    flow = dataclasses.replace(config.flow, cells_per_d=config.flow.cells_per_d * scale)
    return dataclasses.replace(config, flow=flow)


@ti.kernel
def _copy(src: ti.template(), dst: ti.template()):
    for I in ti.grouped(src):
        dst[I] = src[I]


def _timed(fn, n_steps: int, times: list[float]) -> None:
    t0 = time.perf_counter()
    fn(n_steps)
    ti.sync()
    times.append(time.perf_counter() - t0)


def _time_grid(config: Config, threads: int, steps: int, numpy_steps: int, repeats: int,
               reference: bool, numba_note: str | None) -> dict:
    """MLUPS of every implementation on one grid with ``threads`` threads (Taichi re-initialised)."""
    init_taichi(config.solver.arch, threads, config.solver.precision)
    kernels = _compiled_kernels(dataclasses.replace(config, solver=dataclasses.replace(config.solver, threads=threads)),
                                reference)
    s0 = kernels["taichi"]
    runs = _runs(config, kernels, threads, steps, numpy_steps, numba_note)
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(repeats):
        for name, (fn, n, _) in runs.items():
            _timed(fn, n, times[name])
    itemsize = 4 if config.solver.precision == "fp32" else 8
    out: dict = {"threads": threads, "grid": [s0.nx, s0.ny], "cells": s0.geometry.cells}
    for name, (fn, n, c) in runs.items():
        t = min(times[name])
        if name == "copy":
            a = s0.f[0]
            nbytes = 2 * int(np.prod(a.shape)) * getattr(a, "n", 1) * itemsize  # read one buffer, write the other
            out["copy_gbs"] = nbytes * n / t / 1e9
        else:
            out[name] = c * n / t / 1e6
        out.setdefault("steps", {})[name] = n
    if numba_note is not None:
        out["numba"] = None
    return out


def _compiled_kernels(config: Config, reference: bool) -> dict:
    """The blocked solver at the config's thread count (at one thread also with a launch per pair of steps,
    the many-thread path) and the reference kernel's, every kernel compiled before any timing."""
    kernels = {"taichi": Solver(config)}
    if kernels["taichi"].serial:  # one thread: beside the serial launch, the same steps a launch per pair
        kernels["taichi_pairs"] = Solver(config)
        kernels["taichi_pairs"].serial = False
    if reference:
        kernels["taichi_reference"] = Solver(dataclasses.replace(
            config, solver=dataclasses.replace(config.solver, kernel="reference")))
    for s in kernels.values():
        s.set_input(0.5)
        s.step(2)  # compiles the paired-step kernel, then the single step twice (back to buffer 0)
        s.step(1)
        s.step(1)
        ti.sync()
    return kernels


def _runs(config: Config, kernels: dict, threads: int, steps: int, numpy_steps: int,
          numba_note: str | None) -> dict[str, tuple]:
    """name -> (advance(n), steps, cells per step): the Taichi kernels, numba's bulk loop nest (when
    installed), the numpy oracle (``numpy_steps`` > 0) and the copy kernel, all from one state."""
    s0 = kernels["taichi"]
    cells, interior = s0.geometry.cells, (s0.nx - 2) * (s0.ny - 2)
    f0 = s0.get_state()["f"]
    runs = {name: (s.step, steps, cells) for name, s in kernels.items()}
    if numba_note is None:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        nb = NumbaBulk(config, f0)
        runs["numba"] = (lambda n: [nb.step() for _ in range(n)], steps, interior)
    if numpy_steps:
        ref = NumpyLBM(config, f0)
        ref.set_input(0.5)
        runs["numpy"] = (lambda n: [ref.step() for _ in range(n)], numpy_steps, cells)
    a, b = s0.f[0], s0.f[1]
    _copy(a, b)
    runs["copy"] = (lambda n: [_copy(a, b) for _ in range(n)], steps, cells)
    return runs


def bench_solver(config: Config, threads: tuple[int, ...] = (1, 2), scales: tuple[int, ...] = (1, 4),
                 steps: int = 400, numpy_steps: int = 10, repeats: int = 5, reference: bool = True) -> dict:
    """Every implementation on every grid and thread count; see the module docstring.

    ``steps`` and ``numpy_steps`` are per repeat on the config's grid; a grid with ``s^2``
    times the cells runs ``s^2`` times fewer (at least 2), the same work per repeat.
    """
    if steps < 2 or numpy_steps < 1 or repeats < 1 or not threads or not scales or min(threads) < 1 or min(scales) < 1:
        raise ConfigError(f"bench_solver needs steps >= 2, numpy_steps >= 1, repeats >= 1 and thread counts and "
                         f"scales >= 1; got steps={steps}, numpy_steps={numpy_steps}, repeats={repeats}, "
                         f"threads={threads}, scales={scales}")
    if config.solver.arch != "cpu":
        threads = threads[:1]  # one GPU: the thread count is a CPU matter
    numba_note = numba_available()
    itemsize = 4 if config.solver.precision == "fp32" else 8
    bytes_per_update = 2 * Q * itemsize
    grids = []
    for scale in scales:
        cfg = scaled(config, scale)
        div = scale * scale
        st = max(2, 2 * math.ceil(steps / div / 2))
        nst = max(1, math.ceil(numpy_steps / div))
        per = {str(t): _time_grid(cfg, t, st, nst, repeats, reference, numba_note) for t in threads}
        first, last = per[str(threads[0])], per[str(threads[-1])]
        r = {"scale": scale, "grid": first.pop("grid"), "cells": first.pop("cells"), "cells_per_d": cfg.flow.cells_per_d,
             "threads": per, "ratios": {}}
        for d in per.values():
            d.pop("grid", None), d.pop("cells", None)
        rat = r["ratios"]
        for t, d in per.items():
            if "taichi_pairs" in d:
                rat[f"serial_vs_pairs_{t}t"] = d["taichi"] / d["taichi_pairs"]
            if "taichi_reference" in d:
                rat[f"taichi_vs_reference_{t}t"] = d["taichi"] / d["taichi_reference"]
            if d.get("numba"):
                rat[f"taichi_vs_numba_{t}t"] = d["taichi"] / d["numba"]
            # the share of the copy kernel's bandwidth each update stream uses
            rat[f"bandwidth_fraction_{t}t"] = d["taichi"] * 1e6 * bytes_per_update / 1e9 / d["copy_gbs"]
            if d.get("numba"):
                rat[f"bandwidth_fraction_numba_{t}t"] = d["numba"] * 1e6 * bytes_per_update / 1e9 / d["copy_gbs"]
        if len(threads) > 1:
            rat["scaling_taichi"] = last["taichi"] / first["taichi"]
            if first.get("numba"):
                rat["scaling_numba"] = last["numba"] / first["numba"]
        grids.append(r)
    sol = config.solver
    return {"grids": grids, "threads": list(threads), "scales": list(scales), "repeats": repeats,
            "bytes_per_update": bytes_per_update, "numba": numba_note or "ok",
            "collision": sol.collision, "equilibrium": sol.equilibrium, "precision": sol.precision,
            "arch": sol.arch, "lanes": sol.lanes}


def rows(r: dict) -> list[tuple[str, ...]]:
    """Table rows (grid, threads, implementation, MLUPS or GB/s, against Taichi) for the CLI."""
    out = []
    names = {"taichi": "Taichi, blocked SIMD kernel (full step)",
             "taichi_pairs": "the same, a launch per two steps (the path of threads > 1)",
             "taichi_reference": "Taichi, reference kernel (full step)",
             "numba": "numba loop nest (bulk only)", "numpy": "numpy oracle (full step)"}
    for g in r["grids"]:
        grid = f"{g['grid'][0]} x {g['grid'][1]}"
        for t, d in g["threads"].items():
            for k, label in names.items():
                if k not in d:
                    continue
                v = d[k]
                if v is None:
                    out.append((grid, t, label, "skipped: " + r["numba"], ""))
                    continue
                out.append((grid, t, label, f"{v:.1f} MLUPS", "" if k == "taichi" else f"{d['taichi'] / v:.2f} x"))
            frac = g["ratios"][f"bandwidth_fraction_{t}t"]
            out.append((grid, t, "memory copy (bandwidth line)", f"{d['copy_gbs']:.1f} GB/s",
                        f"Taichi uses {100 * frac:.0f} %"))
        if "scaling_taichi" in g["ratios"]:
            sn = g["ratios"].get("scaling_numba")
            ts = list(g["threads"])
            out.append((grid, f"{ts[0]} -> {ts[-1]}", "thread scaling", f"Taichi {g['ratios']['scaling_taichi']:.2f} x",
                        "" if sn is None else f"numba {sn:.2f} x"))
    return out


COLUMNS = ("grid", "threads", "implementation", "throughput", "Taichi against it")


def title(r: dict) -> str:
    return f"koop bench solver: {r['precision']}, {r['collision']}, {r['arch']}, lanes {r['lanes']}, best of {r['repeats']}"
