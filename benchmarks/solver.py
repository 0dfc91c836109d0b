"""Throughput of the full cylinder step (boundaries included), Taichi against plain numpy.

Both run the same update on the same grid in the same process; MLUPS = cells x steps /
seconds / 1e6, timed after a warm-up that compiles the kernels.
"""

from __future__ import annotations

import time

import taichi as ti

from benchmarks.numpy_lbm import NumpyLBM
from taichi_cfd.config import Config
from taichi_cfd.solver import Solver


def bench_solver(config: Config, steps: int = 2000, numpy_steps: int = 40, repeats: int = 5) -> dict:
    """Best-of-``repeats`` MLUPS of ``Solver.step`` and of the numpy oracle (the same update).

    The repeats alternate Taichi, numpy, Taichi, ... so that a slow phase of the machine
    (other load, clock changes) falls on both sides rather than on one.
    """
    s = Solver(config)
    s.set_input(0.5)
    s.step(20)  # compile
    ti.sync()
    cells = s.geometry.cells
    ref = NumpyLBM(config, s.get_state()["f"])
    ref.set_input(0.5)
    ref.step()
    best, t_np = float("inf"), float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        s.step(steps)
        ti.sync()
        best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(numpy_steps):
            ref.step()
        t_np = min(t_np, time.perf_counter() - t0)
    mlups = cells * steps / best / 1e6
    numpy_mlups = cells * numpy_steps / t_np / 1e6
    return {"mlups": mlups, "numpy_mlups": numpy_mlups, "speedup": mlups / numpy_mlups, "cells": cells,
            "grid": [s.nx, s.ny], "steps": steps, "numpy_steps": numpy_steps, "repeats": repeats, "threads": config.solver.threads,
            "collision": config.solver.collision, "precision": config.solver.precision, "arch": config.solver.arch}
