"""The solver's update written in plain numpy: the oracle for the Taichi kernels and the
baseline for ``koop bench solver``.

Same geometry, same boundary rules, same collision as ``taichi_cfd.solver.Solver``, with
whole-array numpy operations (slice-shift streaming) instead of kernels.
"""

from __future__ import annotations

import numpy as np

from taichi_cfd.collision import trt_omegas
from taichi_cfd.config import Config
from taichi_cfd.geometry import CellKind, build_geometry
from taichi_cfd.lattice import CX, CY, MIRROR_Y, OPP, Q, W


def _equilibrium(rho, ux, uy, inc):
    usq = 1.5 * (ux * ux + uy * uy)
    if inc:  # He & Luo (1997)
        return np.stack([W[k] * (rho + 3 * (CX[k] * ux + CY[k] * uy)
                                 + 4.5 * (CX[k] * ux + CY[k] * uy) ** 2 - usq) for k in range(Q)])
    return np.stack([W[k] * rho * (1 + 3 * (CX[k] * ux + CY[k] * uy)
                                   + 4.5 * (CX[k] * ux + CY[k] * uy) ** 2 - usq) for k in range(Q)])


def _moments(f, inc):
    rho = f.sum(axis=0)
    jx = f[1] - f[3] + f[5] - f[6] - f[7] + f[8]
    jy = f[2] - f[4] + f[5] + f[6] - f[7] - f[8]
    return (rho, jx, jy) if inc else (rho, jx / rho, jy / rho)


class NumpyLBM:
    """Plain numpy D2Q9 solver; ``step()``, ``set_input(u)``, ``f`` as (Q, nx, ny)."""

    def __init__(self, config: Config, f0: np.ndarray | None = None):
        self.config, self.units = config, config.flow.units
        g = self.geometry = build_geometry(config.flow)
        self.dtype = np.float32 if config.solver.precision == "fp32" else np.float64
        tau = self.units.tau
        self.trt = config.solver.collision == "trt"
        self.inc = config.solver.equilibrium == "incompressible"
        self.omega = 1.0 / tau
        self.omega_p, self.omega_m = trt_omegas(tau, config.solver.trt_magic)
        self.freeslip = config.flow.case == "unconfined" and config.flow.lateral == "freeslip"
        self.convective = config.flow.outlet == "convective"
        self.u_lu = self.units.u_lu
        self.inlet = (g.inlet_profile * self.u_lu).astype(self.dtype)
        self.f = (f0 if f0 is not None else np.zeros((Q, g.nx, g.ny))).astype(self.dtype)
        self.it, self.omega_wall = 0, 0.0
        nk = g.node_kind
        self.solid = g.nodes[nk == CellKind.SOLID]
        self.inl = g.nodes[nk == CellKind.INLET]
        self.outl = g.nodes[nk == CellKind.OUTLET]
        e = nk == CellKind.EDGE
        self.edge, self.q, self.far, self.rw = g.nodes[e], g.q[e].astype(self.dtype), g.q_far[e], g.r_wall[e].astype(self.dtype)
        self.force = np.zeros(3)

    def set_input(self, u: float) -> None:
        self.omega_wall = self.units.omega_lu(u)

    def collide(self, f):
        rho, ux, uy = _moments(f, self.inc)
        fneq = f - _equilibrium(rho, ux, uy, self.inc)
        if not self.trt:
            return f - self.omega * fneq
        fo = fneq[list(OPP)]
        return f - 0.5 * self.omega_p * (fneq + fo) - 0.5 * self.omega_m * (fneq - fo)

    def step(self) -> None:
        src, (nx, ny) = self.f, self.f.shape[1:]
        dst = np.empty_like(src)
        pulled = np.stack([src[k, 1 - CX[k]: nx - 1 - CX[k], 1 - CY[k]: ny - 1 - CY[k]] for k in range(Q)])
        dst[:, 1:-1, 1:-1] = self.collide(pulled)
        # solid nodes at rest
        dst[:, self.solid[:, 0], self.solid[:, 1]] = np.array(W, dtype=self.dtype)[:, None]
        # inlet: Guo non-equilibrium extrapolation from the neighbour
        j = self.inl[:, 1]
        fn = src[:, 1, j]
        rho, ux, uy = _moments(fn, self.inc)
        dst[:, 0, j] = _equilibrium(rho, self.inlet[j], 0 * rho, self.inc) + fn - _equilibrium(rho, ux, uy, self.inc)
        # outlet
        j = self.outl[:, 1]
        fn = src[:, nx - 2, j]
        if self.convective:
            dst[:, nx - 1, j] = (1 - self.u_lu) * src[:, nx - 1, j] + self.u_lu * fn
        else:
            rho, ux, uy = _moments(fn, self.inc)
            dst[:, nx - 1, j] = _equilibrium(1 + 0 * rho, ux, uy, self.inc) + fn - _equilibrium(rho, ux, uy, self.inc)
        # edge nodes: pull, side walls, Bouzidi on the cylinder
        i, j = self.edge[:, 0], self.edge[:, 1]
        f = np.zeros((Q, len(i)), dtype=self.dtype)
        fx = np.zeros(len(i))
        fy = np.zeros(len(i))
        tz = np.zeros(len(i))
        for o in range(Q):
            si, sj = i - CX[o], j - CY[o]
            q = self.q[:, o]
            wall = q > 0
            side = ~wall & ((sj < 0) | (sj >= ny))
            plain = ~wall & ~side
            f[o, plain] = src[o, si[plain], sj[plain]]
            if self.freeslip:
                f[o, side] = src[MIRROR_Y[o], si[side], j[side]]
            else:
                f[o, side] = src[OPP[o], i[side], j[side]]
            if wall.any():
                n = np.flatnonzero(wall)
                ib, qv = OPP[o], q[n]
                rwx, rwy = self.rw[n, o, 0], self.rw[n, o, 1]
                uwx, uwy = -self.omega_wall * rwy, self.omega_wall * rwx
                wt = 6.0 * W[o] * (CX[o] * uwx + CY[o] * uwy)
                fi = src[ib, i[n], j[n]]
                fo = fi + wt
                lo = (qv < 0.5) & self.far[n, o]
                nl = n[lo]
                fo[lo] = 2 * qv[lo] * fi[lo] + (1 - 2 * qv[lo]) * src[ib, i[nl] + CX[o], j[nl] + CY[o]] + wt[lo]
                hi = qv >= 0.5
                fo[hi] = (fi[hi] + (2 * qv[hi] - 1) * src[o, i[n[hi]], j[n[hi]]] + wt[hi]) / (2 * qv[hi])
                f[o, n] = fo
                Fx = -(fi + fo) * CX[o] - (fi - fo) * uwx
                Fy = -(fi + fo) * CY[o] - (fi - fo) * uwy
                fx[n] += Fx
                fy[n] += Fy
                tz[n] += rwx * Fy - rwy * Fx
        dst[:, i, j] = self.collide(f)
        self.force = np.array([fx.sum(), fy.sum(), tz.sum()])
        self.f = dst
        self.it += 1
