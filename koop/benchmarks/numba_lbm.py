"""The solver's bulk update as a plain numba loop nest: the compiled-code reference of
``koop bench solver`` (an optional benchmark dependency: ``pip install -e ".[bench]"``).

Pull streaming and collision of every interior node, the same operator as the Taichi bulk
kernel (TRT or BGK, incompressible or standard equilibrium), written the way one would in
C: a parallel loop over x (``prange``), a serial inner loop over the contiguous y axis that
LLVM's loop vectoriser turns into SIMD code, fast-math. No boundary pass: it is the bound
the Taichi bulk kernel is measured against.

    f_k(i, j) <- C[ f*_k(i - cx_k, j - cy_k) ]    for 1 <= i < nx - 1, 1 <= j < ny - 1
"""

from __future__ import annotations

import numpy as np

from taichi_cfd.collision import trt_omegas
from taichi_cfd.config import Config

# numba is imported where it is used: an optional dependency (the [bench] extra), and slow to import


def numba_available() -> str | None:
    """None when numba imports, else the reason it does not."""
    try:
        import numba  # noqa: F401
    except ImportError as e:
        return f"numba is not installed ({e}); pip install -e \".[bench]\""
    return None


def make_bulk(trt: bool, inc: bool):
    """A compiled ``bulk(src, dst, w1, w2)`` for (Q, nx, ny) float arrays; ``w1, w2`` are
    (w+, w-) for TRT, (omega, unused) for BGK. The flags are compile-time constants."""
    import numba as nb

    @nb.njit(inline="always", fastmath=True)
    def pair(fa, fb, cu, w, rho, r, usq, w1, w2):
        # the populations of one pair (k, opp k) with c_k . u = cu after collision
        t = fa.dtype.type if hasattr(fa, "dtype") else type(fa)
        even = w * (rho + r * (t(4.5) * cu * cu - usq))  # f^eq+ ; f^eq- = w r 3 cu
        odd = w * r * t(3.0) * cu
        if trt:
            dp = w1 * (t(0.5) * (fa + fb) - even)
            dm = w2 * (t(0.5) * (fa - fb) - odd)
            return fa - dp - dm, fb - dp + dm
        return fa - w1 * (fa - even - odd), fb - w1 * (fb - even + odd)

    @nb.njit(parallel=True, fastmath=True)
    def bulk(src, dst, w1, w2):
        nx, ny = src.shape[1], src.shape[2]
        one = src.dtype.type(1.0)
        w0, ws, wd = src.dtype.type(4.0 / 9.0), src.dtype.type(1.0 / 9.0), src.dtype.type(1.0 / 36.0)
        c15 = src.dtype.type(1.5)
        for i in nb.prange(1, nx - 1):
            for j in range(1, ny - 1):
                f0 = src[0, i, j]
                f1 = src[1, i - 1, j]
                f2 = src[2, i, j - 1]
                f3 = src[3, i + 1, j]
                f4 = src[4, i, j + 1]
                f5 = src[5, i - 1, j - 1]
                f6 = src[6, i + 1, j - 1]
                f7 = src[7, i + 1, j + 1]
                f8 = src[8, i - 1, j + 1]
                rho = f0 + f1 + f2 + f3 + f4 + f5 + f6 + f7 + f8
                ux = f1 - f3 + f5 - f6 - f7 + f8
                uy = f2 - f4 + f5 + f6 - f7 - f8
                r = one
                if not inc:
                    ux = ux / rho
                    uy = uy / rho
                    r = rho
                usq = c15 * (ux * ux + uy * uy)
                dst[0, i, j] = f0 - w1 * (f0 - w0 * (rho - r * usq))
                dst[1, i, j], dst[3, i, j] = pair(f1, f3, ux, ws, rho, r, usq, w1, w2)
                dst[2, i, j], dst[4, i, j] = pair(f2, f4, uy, ws, rho, r, usq, w1, w2)
                dst[5, i, j], dst[7, i, j] = pair(f5, f7, ux + uy, wd, rho, r, usq, w1, w2)
                dst[6, i, j], dst[8, i, j] = pair(f6, f8, uy - ux, wd, rho, r, usq, w1, w2)
    return bulk


class NumbaBulk:
    """``step()`` advances the interior of ``f`` (Q, nx, ny) once, ping-pong between two arrays."""

    def __init__(self, config: Config, f0: np.ndarray):
        sol = config.solver
        dtype = np.float32 if sol.precision == "fp32" else np.float64
        tau = config.flow.units.tau
        trt = sol.collision == "trt"
        w1, w2 = trt_omegas(tau, sol.trt_magic) if trt else (1.0 / tau, 0.0)
        self.w1, self.w2 = dtype(w1), dtype(w2)
        self.bulk = make_bulk(trt, sol.equilibrium == "incompressible")
        self.a = np.ascontiguousarray(f0, dtype=dtype)
        self.b = self.a.copy()
        self.step()  # compile

    def step(self) -> None:
        self.bulk(self.a, self.b, self.w1, self.w2)
        self.a, self.b = self.b, self.a

    @property
    def f(self) -> np.ndarray:
        return self.a
