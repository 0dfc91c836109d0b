"""The D2Q9 lattice: velocities, weights and the second-order equilibrium.

Ordering (x right, y up)::

    6 2 5
    3 0 1
    7 4 8

Lattice units throughout: dx = dt = 1, c_s^2 = 1/3.
"""

from __future__ import annotations

import numpy as np

Q = 9
CX = (0, 1, 0, -1, 0, 1, -1, -1, 1)
CY = (0, 0, 1, 0, -1, 1, 1, -1, -1)
W = (4 / 9, 1 / 9, 1 / 9, 1 / 9, 1 / 9, 1 / 36, 1 / 36, 1 / 36, 1 / 36)
OPP = (0, 3, 4, 1, 2, 7, 8, 5, 6)  # c_opp(i) = -c_i
MIRROR_Y = (0, 1, 4, 3, 2, 8, 7, 6, 5)  # (cx, cy) -> (cx, -cy), for free-slip walls
CS2 = 1.0 / 3.0

C = np.array([CX, CY], dtype=np.int64).T  # (Q, 2)
WEIGHTS = np.array(W)


def equilibrium(rho: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
    """f_i^eq = w_i rho (1 + 3 c.u + 9/2 (c.u)^2 - 3/2 u.u); returns shape (Q, *rho.shape)."""
    dtype = np.result_type(rho, ux, uy)
    usq = ux * ux + uy * uy
    feq = np.empty((Q, *np.shape(rho)), dtype=dtype)
    for i in range(Q):
        cu = CX[i] * ux + CY[i] * uy
        feq[i] = W[i] * rho * (1 + 3 * cu + 4.5 * cu * cu - 1.5 * usq)
    return feq


def moments(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho = sum_i f_i, rho u = sum_i c_i f_i for f of shape (Q, ...)."""
    rho = f.sum(axis=0)
    jx = np.tensordot(np.array(CX, dtype=f.dtype), f, axes=1)
    jy = np.tensordot(np.array(CY, dtype=f.dtype), f, axes=1)
    return rho, jx / rho, jy / rho
