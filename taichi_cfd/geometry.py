"""The lattice geometry: node kinds, the boundary-node list and the cylinder's wall links.

Node (i, j) sits at x = x0 + i h, y = y0 + (j + 1/2) h (in D, h = 1 / cells_per_d), so
the side walls lie half-way between the outer rows and the lattice nodes (where bounce-
back puts them). The inlet column i = 0 is at x0, the outlet column at x1.

Every node the plain streaming kernel cannot handle is listed once, with its kind:
inlet, outlet, side row, fluid next to the cylinder, or solid. For the cylinder, link
(n, o) stores the wall distance q in (0, 1]: the population f_o arriving at node x comes
from x - c_o, which is solid, and the wall crosses the link at x_w = x - q c_o
(Bouzidi, Firdaouss & Lallemand 2001).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from taichi_cfd.config import DFG_HEIGHT, FlowConfig
from taichi_cfd.lattice import CX, CY, Q


class CellKind(IntEnum):
    FLUID = 0  # plain streaming and collision (bulk kernel only)
    SOLID = 1  # inside the cylinder: held at rest
    INLET = 2  # velocity inlet (non-equilibrium extrapolation, Guo et al. 2002)
    OUTLET = 3  # outlet: pressure or convective
    EDGE = 4  # fluid node with at least one link to a wall (side walls or cylinder)


@dataclass(frozen=True)
class Geometry:
    nx: int
    ny: int
    h: float  # cell size in D
    x0: float  # x of node i = 0, in D (cylinder centre at 0)
    y0: float  # y of the lower side wall, in D
    centre_lu: tuple[float, float]  # cylinder centre in lattice coordinates
    radius_lu: float
    kind: np.ndarray  # (nx, ny) int32 CellKind
    nodes: np.ndarray  # (NB, 2) int32: the listed boundary nodes (i, j)
    node_kind: np.ndarray  # (NB,) int32
    q: np.ndarray  # (NB, Q) float64: wall distance of link (n, o), 0 where no cylinder link
    q_far: np.ndarray  # (NB, Q) bool: x + c_o is fluid (Bouzidi's second point exists)
    r_wall: np.ndarray  # (NB, Q, 2) float64: x_w - centre in lattice units
    inlet_profile: np.ndarray  # (ny,) inflow speed / U at each row

    @property
    def xs(self) -> np.ndarray:
        """(nx,) node x positions in D."""
        return self.x0 + self.h * np.arange(self.nx)

    @property
    def ys(self) -> np.ndarray:
        """(ny,) node y positions in D."""
        return self.y0 + self.h * (np.arange(self.ny) + 0.5)

    @property
    def fluid(self) -> np.ndarray:
        return self.kind != CellKind.SOLID

    @property
    def cells(self) -> int:
        return self.nx * self.ny

    def to_lattice(self, x: float, y: float) -> tuple[float, float]:
        """Physical (x, y) in D to fractional lattice coordinates (i, j)."""
        return (x - self.x0) / self.h, (y - self.y0) / self.h - 0.5


def build_geometry(flow: FlowConfig) -> Geometry:
    n = flow.cells_per_d
    h = 1.0 / n
    x0, x1, y0, y1 = flow.extent
    nx = round((x1 - x0) * n) + 1
    ny = round((y1 - y0) * n)
    xc, yc = (0.0 - x0) / h, (0.0 - y0) / h - 0.5
    r = 0.5 * n

    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    solid = ((ii - xc) ** 2 + (jj - yc) ** 2 <= r * r) & flow.cylinder
    kind = np.full((nx, ny), CellKind.FLUID, dtype=np.int32)
    kind[solid] = CellKind.SOLID
    # Fluid nodes with a link into the cylinder.
    near = np.zeros_like(solid)
    for o in range(1, Q):  # source x - c_o solid
        src = np.zeros_like(solid)
        src[max(CX[o], 0): nx + min(CX[o], 0), max(CY[o], 0): ny + min(CY[o], 0)] = \
            solid[max(-CX[o], 0): nx + min(-CX[o], 0), max(-CY[o], 0): ny + min(-CY[o], 0)]
        near |= src & ~solid
    kind[near] = CellKind.EDGE
    kind[:, 0] = kind[:, -1] = CellKind.EDGE
    kind[0, :] = CellKind.INLET
    kind[-1, :] = CellKind.OUTLET
    if solid[0].any() or solid[-1].any() or solid[:, 0].any() or solid[:, -1].any() or (near[:2].any()):
        raise ValueError("the cylinder touches the domain boundary: enlarge the domain")

    sel = kind != CellKind.FLUID
    nodes = np.argwhere(sel).astype(np.int32)  # (NB, 2), row-major order
    node_kind = kind[sel].astype(np.int32)
    nb = len(nodes)
    q = np.zeros((nb, Q))
    q_far = np.zeros((nb, Q), dtype=bool)
    r_wall = np.zeros((nb, Q, 2))
    for n_idx in np.flatnonzero(node_kind == CellKind.EDGE):
        i, j = nodes[n_idx]
        for o in range(1, Q):
            si, sj = i - CX[o], j - CY[o]
            if not (0 <= si < nx and 0 <= sj < ny) or not solid[si, sj]:
                continue
            # Wall along x - s c_o, s in (0, 1]: |d - s c|^2 = r^2 with d = x - centre.
            dx, dy = i - xc, j - yc
            cx, cy = -CX[o], -CY[o]
            cc, dc, dd = cx * cx + cy * cy, dx * cx + dy * cy, dx * dx + dy * dy
            s = (-dc - np.sqrt(dc * dc - cc * (dd - r * r))) / cc
            q[n_idx, o] = min(max(s, 1e-6), 1.0)
            fi, fj = i + CX[o], j + CY[o]
            q_far[n_idx, o] = 0 <= fi < nx and 0 <= fj < ny and not solid[fi, fj]
            r_wall[n_idx, o] = (dx + s * cx, dy + s * cy)

    ys = y0 + h * (np.arange(ny) + 0.5)
    if flow.case == "dfg":  # u(y) = 4 U_m y (H - y) / H^2, U_m = 1.5 U_mean (in D with H = 4.1)
        yw = ys - y0
        inlet = 1.5 * 4.0 * yw * (DFG_HEIGHT - yw) / DFG_HEIGHT**2
    else:
        inlet = np.ones(ny)
    return Geometry(nx=nx, ny=ny, h=h, x0=x0, y0=y0, centre_lu=(xc, yc), radius_lu=r,
                    kind=kind, nodes=nodes, node_kind=node_kind, q=q, q_far=q_far,
                    r_wall=r_wall, inlet_profile=inlet)
