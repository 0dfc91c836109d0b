"""The D2Q9 lattice Boltzmann solver for flow past a rotating cylinder.

One time step (populations stored post-collision, two buffers ping-pong):

    bulk:      for every interior node x:  f_i(x) <- C[ f*_i(x - c_i) ]        (pull + collide)
    boundary:  for every listed node: rebuild the streamed f from the boundary rules, collide,
               and record the momentum exchanged with the cylinder.

The bulk kernel has no branches; the few thousand listed nodes (sides, inlet, outlet,
cylinder) are handled by a small second kernel that overwrites what the bulk wrote there.

Memory layout (``solver.kernel = "blocked"``, the default): population k of the nodes
(i, b L .. b L + L-1) is one Taichi vector of L = ``solver.lanes`` lanes, ``f[k, i, b]``, the
same bytes as a (Q, nx, nb L) array. The bulk kernel loads, collides and stores whole
blocks, so its arithmetic is L-wide vector code (AVX-512 / AVX2 on the CPU). A pull along y
needs the block shifted by one node: two neighbouring blocks and one lane shuffle. The
last block's lanes past ny are padding, held at the rest state. ``"reference"`` is the
earlier scalar (Q, nx, ny) layout, kept for ``koop bench solver``; both give the same
populations to round-off (tests/taichi_cfd/test_solver.py).
The input u = Omega D / U (counter-clockwise positive) is a scalar field: setting it
between any two steps costs one scalar write.
"""



import json
import math
from contextlib import contextmanager
from dataclasses import asdict

import numpy as np
import taichi as ti

from taichi_cfd.collision import _equilibria, bgk, equilibrium, moments, trt, trt_omegas
from taichi_cfd.config import Config
from taichi_cfd.errors import SimulationDiverged
from taichi_cfd.geometry import CellKind, Geometry, build_geometry
from taichi_cfd import lattice
from taichi_cfd.runtime import default_precision, generation
from taichi_cfd.lattice import CX, CY, MIRROR_Y, OPP, Q, W
from taichi_cfd.resources import check_memory



@ti.data_oriented
class Solver:
    """Advance the flow; ``set_input(u)`` and ``step(n)`` are all a controller needs."""

    def __init__(self, config: Config):
        check_memory(config)  # before the geometry or any field is allocated
        self.config = config
        self.units = config.flow.units
        self.geometry: Geometry = build_geometry(config.flow)
        self.nx, self.ny = self.geometry.nx, self.geometry.ny
        self._set_precision(config.solver)
        self._set_rules(config)
        self._allocate_populations(config.solver)
        listed = self._listed_nodes()
        self._allocate_fields(len(listed[0]))
        inlet = self._upload_boundary(listed)
        self._allocate_blocks(inlet)
        self._start_counters(config.solver)
        self.reset()

    def _set_precision(self, sol) -> None:
        """The population precision, which must be the one Taichi was initialised with."""
        if default_precision() != sol.precision:
            raise RuntimeError(
                f"Taichi was initialised for {default_precision()} but solver.precision = "
                f"{sol.precision!r}: call init_taichi(precision={sol.precision!r}) first")
        self.dtype = ti.f32 if sol.precision == "fp32" else ti.f64
        self.np_dtype = np.float32 if sol.precision == "fp32" else np.float64

    def _set_rules(self, config: Config) -> None:
        """Relaxation rates (omega = 1 / tau; TRT's pair from the magic number) and the boundary
        rules, fixed at compile time: collision, equilibrium, lateral walls, outlet."""
        flow, sol = config.flow, config.solver
        tau = self.units.tau
        self.omega = 1.0 / tau
        self.omega_p, self.omega_m = trt_omegas(tau, sol.trt_magic)
        self.use_trt = sol.collision == "trt"
        self.inc = sol.equilibrium == "incompressible"
        self.freeslip = flow.case == "unconfined" and flow.lateral == "freeslip"
        self.convective = flow.outlet == "convective"
        self.u_lu = self.units.u_lu

    def _allocate_populations(self, sol) -> None:
        """The two population buffers: (Q, nx, nblk) vectors of ``lanes`` (blocked) or (Q, nx, ny)."""
        self.lanes = sol.lanes if sol.arch == "cpu" else 1  # SIMD blocks are a CPU matter
        self.blocked = sol.kernel == "blocked"
        self.nblk = -(-self.ny // self.lanes)  # blocks per column, the last one padded
        if self.blocked:
            self.f = [ti.Vector.field(self.lanes, self.dtype, shape=(Q, self.nx, self.nblk)) for _ in range(2)]
        else:
            self.f = [ti.field(self.dtype, shape=(Q, self.nx, self.ny)) for _ in range(2)]

    def _listed_nodes(self) -> tuple[np.ndarray, ...]:
        """(nodes, node_kind, q, q_far, r_wall) of the nodes the boundary kernel handles, at least
        one row; sets ``nb``, its loop count."""
        g = self.geometry
        listed = np.ones(len(g.nodes), dtype=bool)
        if self.blocked:
            # the blocked kernels do the inlet and outlet columns and the side rows themselves
            # (as blocks); the list keeps the cylinder: its wall links and the nodes inside
            j = g.nodes[:, 1]
            kind = g.node_kind
            listed = (kind != CellKind.INLET) & (kind != CellKind.OUTLET) & \
                ~((kind == CellKind.EDGE) & ((j == 0) | (j == self.ny - 1)) & (g.q.max(axis=1) <= 0))
        arrays = tuple(a[listed] for a in (g.nodes, g.node_kind, g.q, g.q_far, g.r_wall))
        self.nb = len(arrays[0])  # the boundary kernel's loop count
        if self.nb == 0:  # no cylinder (a channel test): one unused row, Taichi fields are not empty
            arrays = tuple(np.zeros((1, *a.shape[1:]), a.dtype) for a in arrays)
        return arrays

    def _allocate_fields(self, nb: int) -> None:
        """The boundary list's fields (nb rows), the inflow profile, the wall speed and (rho, ux, uy)."""
        self.b_ij = ti.Vector.field(2, ti.i32, shape=nb)
        self.b_kind = ti.field(ti.i32, shape=nb)
        self.b_q = ti.field(self.dtype, shape=(nb, Q))
        self.b_far = ti.field(ti.i32, shape=(nb, Q))
        self.b_rw = ti.Vector.field(2, self.dtype, shape=(nb, Q))
        self.b_force = ti.Vector.field(3, ti.f64, shape=nb)  # (Fx, Fy, torque) per node
        self.inlet = ti.field(self.dtype, shape=self.ny)  # inflow speed in lattice units
        self.omega_wall = ti.field(self.dtype, shape=())  # angular velocity, lattice units
        self.rho = ti.field(self.dtype, shape=(self.nx, self.ny))
        self.ux = ti.field(self.dtype, shape=(self.nx, self.ny))
        self.uy = ti.field(self.dtype, shape=(self.nx, self.ny))

    def _upload_boundary(self, listed: tuple[np.ndarray, ...]) -> np.ndarray:
        """Copy the boundary list and the inflow profile (ny,) to the device; returns the profile."""
        nodes, node_kind, q, q_far, r_wall = listed
        self.b_ij.from_numpy(nodes)
        self.b_kind.from_numpy(node_kind)
        self.b_q.from_numpy(q.astype(self.np_dtype))
        self.b_far.from_numpy(q_far.astype(np.int32))
        self.b_rw.from_numpy(r_wall.astype(self.np_dtype))
        inlet = (self.geometry.inlet_profile * self.u_lu).astype(self.np_dtype)
        self.inlet.from_numpy(inlet)
        return inlet

    def _allocate_blocks(self, inlet: np.ndarray) -> None:
        """Block forms of the inflow profile (nblk, L) and of (rho, ux, uy), and the divergence check's sums."""
        L, nbk = self.lanes, self.nblk
        self.inlet_blk = ti.Vector.field(L, self.dtype, shape=nbk)
        self.inlet_blk.from_numpy(np.pad(inlet, (0, nbk * L - self.ny)).reshape(nbk, L))  # padding: no inflow
        self.moments_blk = ti.Vector.field(L, self.dtype, shape=(3, self.nx, nbk)) if self.blocked else None
        self.max_dev = ti.field(self.dtype, shape=())  # max |rho - 1| over the grid
        self.n_bad = ti.field(ti.i32, shape=())  # nodes whose density is NaN or Inf

    def _start_counters(self, sol) -> None:
        """Buffer index, step count, input, no SFD, the divergence check's period, the Taichi generation."""
        self.cur = 0
        self.it = 0
        self.u = 0.0
        self.fbar = None  # SFD filtered state, allocated by enable_sfd
        self._sfd: tuple[float, float] | None = None
        self._check_steps = self.units.steps(sol.check_every)
        self.generation = generation()

    def renew(self, config: Config) -> None:
        """The state of a new ``Solver(config)`` for a config with the same flow and solver
        sections: the second buffer zeroed as allocated, no SFD, then ``reset()``."""
        self.config = config
        self.f[1].fill(0)
        self._sfd = None
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Time in convective units D/U."""
        return self.it / self.units.steps_per_tc

    def reset(self) -> None:
        """Impulsive start: the inflow profile everywhere, the cylinder at rest.

        (Ramping the inflow up from rest instead launches a compression wave of amplitude
        ~ U / c_s = Ma that then sloshes between inlet and outlet.)
        """
        g = self.geometry
        ux = np.broadcast_to(g.inlet_profile * self.u_lu, (g.nx, g.ny))
        f = lattice.equilibrium(np.ones((g.nx, g.ny)), ux, np.zeros((g.nx, g.ny)))  # rho = 1: both forms agree
        f[:, ~g.fluid] = np.array(W)[:, None]
        self.set_state({"f": f, "it": 0, "u": 0.0})

    def get_state(self) -> dict:
        """Everything needed to continue bit for bit: populations (Q, nx, ny), step count, input,
        and the last step's wall momentum exchange, summed (what ``forces()`` reports)."""
        return {"f": self._to_host(self.f[self.cur]), "it": self.it, "u": self.u, "force": self.b_force.to_numpy().sum(axis=0)}

    def _to_host(self, field) -> np.ndarray:
        """The populations as a (Q, nx, ny) array, whatever the layout."""
        a = field.to_numpy()
        if self.blocked:  # (Q, nx, nb, L) -> (Q, nx, nb L), padding dropped
            a = a.reshape(Q, self.nx, self.nblk * self.lanes)[:, :, : self.ny]
        return np.ascontiguousarray(a)

    def _from_host(self, field, f: np.ndarray) -> None:
        f = f.astype(self.np_dtype)
        if self.blocked:  # padding lanes at rest: f = w
            pad = np.empty((Q, self.nx, self.nblk * self.lanes), dtype=self.np_dtype)
            pad[:] = np.asarray(W, dtype=self.np_dtype)[:, None, None]
            pad[:, :, : self.ny] = f
            f = pad.reshape(Q, self.nx, self.nblk, self.lanes)
        field.from_numpy(f)

    def set_state(self, state: dict) -> None:
        f = np.asarray(state["f"])
        if f.shape != (Q, self.nx, self.ny):
            raise ValueError(f"state has populations of shape {f.shape}, this grid needs {(Q, self.nx, self.ny)}")
        self.cur = 0
        self._from_host(self.f[0], f)
        self.it = int(state["it"])
        self.set_input(float(state["u"]))
        # the momentum exchange as its total (Fx, Fy, torque) on the first listed node: what
        # forces() sums, whatever list the state was written with (older files hold every node's)
        force = np.zeros((self.b_force.shape[0], 3))
        if "force" in state:
            force[0] = np.asarray(state["force"], dtype=np.float64).reshape(-1, 3).sum(axis=0)
        self.b_force.from_numpy(force)
        self._next_check = self.it + self._check_steps

    def enable_sfd(self, chi: float, delta: float) -> None:
        """Damp unsteadiness towards the base flow: gain ``chi`` (U/D), filter width ``delta`` (D/U)."""
        if self.fbar is None:
            self.fbar = ti.Vector.field(self.lanes, self.dtype, shape=(Q, self.nx, self.nblk)) if self.blocked \
                else ti.field(self.dtype, shape=(Q, self.nx, self.ny))
        self.fbar.copy_from(self.f[self.cur])
        self._sfd = (chi / self.units.steps_per_tc, 1.0 / (delta * self.units.steps_per_tc))

    def set_input(self, u: float) -> None:
        """Set the rotation rate u = Omega D / U (counter-clockwise positive)."""
        self.u = float(u)
        self.omega_wall[None] = self.units.omega_lu(self.u)

    # ---------------------------------------------------------------- kernels
    @ti.func
    def _collide(self, f):
        if ti.static(self.use_trt):
            return trt(f, self.omega_p, self.omega_m, self.inc)
        else:
            return bgk(f, self.omega, self.inc)

    @ti.func
    def _get(self, f: ti.template(), k: ti.template(), i, j):
        """Population k at node (i, j), in either layout."""
        v = ti.cast(0.0, self.dtype)
        if ti.static(self.blocked):
            v = f[k, i, j // self.lanes][j % self.lanes]
        else:
            v = f[k, i, j]
        return v

    @ti.func
    def _set(self, f: ti.template(), k: ti.template(), i, j, v):
        if ti.static(self.blocked):
            f[k, i, j // self.lanes][j % self.lanes] = v
        else:
            f[k, i, j] = v

    @ti.func
    def _bulk(self, src: ti.template(), dst: ti.template()):
        if ti.static(self.blocked):
            self._bulk_blocked(src, dst)
            self._columns_blocked(src, dst)
        else:
            self._bulk_reference(src, dst)

    @ti.func
    def _side(self, src: ti.template(), k: ti.template(), i, ii, j):
        # f_k at a side-row node (i, j) whose pull source lies outside: the specular reflection
        # f*_{mirror k}(i - cx_k, j) (free slip) or the half-way bounce-back f*_{opp k}(i, j)
        v = ti.cast(0.0, self.dtype)
        if ti.static(self.freeslip):
            v = self._get(src, MIRROR_Y[k], ii, j)
        else:
            v = self._get(src, OPP[k], i, j)
        return v

    @ti.func
    def _pull_block(self, src: ti.template(), k: ti.template(), i, b):
        # f_k at nodes (i, jb .. jb + L-1), jb = b L, after streaming: f*_k(i - cx_k, j - cy_k).
        # Along y that is the block shifted by one node: lanes of two neighbouring blocks. The
        # side rows j = 0 and ny - 1 take their outside sources from the wall rule (_side).
        L = ti.static(self.lanes)
        top = ti.static(self.ny - 1 - (self.nblk - 1) * self.lanes)  # lane of j = ny - 1 in the last block
        ii = i - CX[k]
        c = src[k, ii, b]
        out = c
        if ti.static(CY[k] == 1):  # (j - 1): the previous block's last lane, then c[0 .. L-2]
            p = src[k, ii, ti.max(b - 1, 0)]
            first = p[L - 1]
            if b == 0:
                first = self._side(src, k, i, ii, 0)
            out = ti.Vector([first] + [c[m] for m in ti.static(range(L - 1))])
        elif ti.static(CY[k] == -1):  # (j + 1): c[1 .. L-1], then the next block's first lane
            n = src[k, ii, ti.min(b + 1, self.nblk - 1)]
            out = ti.Vector([c[m + 1] for m in ti.static(range(L - 1))] + [n[0]])
            if b == self.nblk - 1:
                out[top] = self._side(src, k, i, ii, self.ny - 1)
        return out

    @ti.func
    def _bulk_blocked(self, src: ti.template(), dst: ti.template()):
        # Every block of every interior column, side rows included.
        L = ti.static(self.lanes)
        pad = ti.static(self.nblk * self.lanes - self.ny)
        for i, b in ti.ndrange((1, self.nx - 1), self.nblk):
            f = [self._pull_block(src, k, i, b) for k in ti.static(range(Q))]  # 9 x (L,)
            fc = self._collide(f)
            for k in ti.static(range(Q)):
                dst[k, i, b] = fc[k]
            if ti.static(pad > 0):
                if b == self.nblk - 1:  # padding lanes stay at rest
                    for k in ti.static(range(Q)):
                        for m in ti.static(range(L - pad, L)):
                            dst[k, i, b][m] = W[k]

    @ti.func
    def _columns_blocked(self, src: ti.template(), dst: ti.template()):
        # The inlet (i = 0) and outlet (i = nx - 1) columns, a block at a time; see _boundary
        # for the rules. Padding lanes see rest-state neighbours and no inflow: they stay at rest.
        for b in range(self.nblk):
            fn = [src[k, 1, b] for k in ti.static(range(Q))]
            rho, ux, uy = moments(fn, self.inc)
            e_in = _equilibria(rho, self.inlet_blk[b], 0.0 * rho, self.inc)
            e_nb = _equilibria(rho, ux, uy, self.inc)
            for k in ti.static(range(Q)):
                dst[k, 0, b] = e_in[k] + fn[k] - e_nb[k]
        for b in range(self.nblk):
            fn = [src[k, self.nx - 2, b] for k in ti.static(range(Q))]
            if ti.static(self.convective):
                for k in ti.static(range(Q)):
                    dst[k, self.nx - 1, b] = (1.0 - self.u_lu) * src[k, self.nx - 1, b] + self.u_lu * fn[k]
            else:
                rho, ux, uy = moments(fn, self.inc)
                e_out = _equilibria(1.0 + 0.0 * rho, ux, uy, self.inc)
                e_nb = _equilibria(rho, ux, uy, self.inc)
                for k in ti.static(range(Q)):
                    dst[k, self.nx - 1, b] = e_out[k] + fn[k] - e_nb[k]

    @ti.func
    def _bulk_reference(self, src: ti.template(), dst: ti.template()):
        # The earlier kernel: blocks of ``lanes`` consecutive nodes along j written out lane by
        # lane (load, collide, store per node); the last ragged nodes of each column one by one.
        nb = (self.ny - 2) // self.lanes
        for i, b in ti.ndrange((1, self.nx - 1), nb):
            for lane in ti.static(range(self.lanes)):
                self._pull_collide(src, dst, i, 1 + b * self.lanes + lane)
        for i, j in ti.ndrange((1, self.nx - 1), (1 + nb * self.lanes, self.ny - 1)):
            self._pull_collide(src, dst, i, j)

    @ti.func
    def _pull_collide(self, src: ti.template(), dst: ti.template(), i, j):
        f = ti.Vector([src[k, i - CX[k], j - CY[k]] for k in ti.static(range(Q))])
        fc = self._collide(f)
        for k in ti.static(range(Q)):
            dst[k, i, j] = fc[k]

    @ti.func
    def _node(self, src: ti.template(), i, j):
        return ti.Vector([self._get(src, k, i, j) for k in ti.static(range(Q))])

    @ti.func
    def _boundary(self, src: ti.template(), dst: ti.template()):
        for n in range(self.nb):
            i, j = self.b_ij[n][0], self.b_ij[n][1]
            kind = self.b_kind[n]
            out = ti.Vector([ti.cast(W[k], self.dtype) for k in ti.static(range(Q))])
            force = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
            if kind == CellKind.INLET:
                # Guo's non-equilibrium extrapolation: f = f^eq(rho_nb, u_in) + (f_nb - f^eq_nb)
                fn = self._node(src, 1, j)
                rho, ux, uy = moments(fn, self.inc)
                out = equilibrium(rho, self.inlet[j], 0.0, self.inc) + fn - equilibrium(rho, ux, uy, self.inc)
            elif kind == CellKind.OUTLET:
                fn = self._node(src, self.nx - 2, j)
                if ti.static(self.convective):
                    # upwind d f/dt + U d f/dx = 0 with CFL number U_lu
                    out = (1.0 - self.u_lu) * self._node(src, i, j) + self.u_lu * fn
                else:
                    rho, ux, uy = moments(fn, self.inc)
                    out = equilibrium(1.0, ux, uy, self.inc) + fn - equilibrium(rho, ux, uy, self.inc)
            elif kind == CellKind.EDGE:
                f = ti.Vector([ti.cast(0.0, self.dtype) for _ in ti.static(range(Q))])
                wz = self.omega_wall[None]
                for o in ti.static(range(Q)):
                    si, sj = i - CX[o], j - CY[o]
                    qv = self.b_q[n, o]
                    if qv > 0.0:
                        # Bouzidi interpolated bounce-back with the moving-wall term
                        # 2 w rho_0 (c_o . u_w) / c_s^2, u_w = Omega z x r_w.
                        ib = OPP[o]
                        rw = self.b_rw[n, o]
                        uwx, uwy = -wz * rw[1], wz * rw[0]
                        wall = 6.0 * W[o] * (CX[o] * uwx + CY[o] * uwy)
                        fi = self._get(src, ib, i, j)
                        fo = fi + wall
                        if qv < 0.5:
                            if self.b_far[n, o] != 0:
                                fo = 2.0 * qv * fi + (1.0 - 2.0 * qv) * self._get(src, ib, i + CX[o], j + CY[o]) + wall
                        else:
                            fo = (fi + (2.0 * qv - 1.0) * self._get(src, o, i, j) + wall) / (2.0 * qv)
                        f[o] = fo
                        # Momentum given to the wall, Galilean invariant (Wen et al. 2014):
                        # F = f*_i (c_i - u_w) - f_o (c_o - u_w),  c_i = -c_o
                        fx = -(fi + fo) * CX[o] - (fi - fo) * uwx
                        fy = -(fi + fo) * CY[o] - (fi - fo) * uwy
                        force += ti.Vector([fx, fy, rw[0] * fy - rw[1] * fx], dt=ti.f64)
                    elif sj < 0 or sj >= self.ny:
                        if ti.static(self.freeslip):
                            f[o] = self._get(src, MIRROR_Y[o], si, j)  # specular reflection
                        else:
                            f[o] = self._get(src, OPP[o], i, j)  # half-way bounce-back
                    else:
                        f[o] = self._get(src, o, si, sj)
                out = self._collide(f)
            for k in ti.static(range(Q)):
                self._set(dst, k, i, j, out[k])
            self.b_force[n] = force

    @ti.kernel
    def _step_one(self, src: ti.template(), dst: ti.template()):
        self._bulk(src, dst)
        self._boundary(src, dst)

    @ti.kernel
    def _step_two(self):
        # two steps in one launch: f[0] -> f[1] -> f[0]
        self._bulk(self.f[0], self.f[1])
        self._boundary(self.f[0], self.f[1])
        self._bulk(self.f[1], self.f[0])
        self._boundary(self.f[1], self.f[0])

    @ti.kernel
    def _sfd_kernel(self, f: ti.template(), chi: float, rate: float):
        # Selective frequency damping (Akervik et al. 2006) on the populations, explicit Euler:
        #   f <- f - chi (f - fbar),  fbar <- fbar + (f - fbar) / Delta   (per step, lattice units)
        for I in ti.grouped(f):  # a node or a block of nodes (padding included: it is at rest)
            d = f[I] - self.fbar[I]
            f[I] -= chi * d
            self.fbar[I] += rate * d

    @ti.kernel
    def _macroscopic(self, src: ti.template()):
        if ti.static(self.blocked):
            for i, b in ti.ndrange(self.nx, self.nblk):
                rho, ux, uy = moments([src[k, i, b] for k in ti.static(range(Q))], self.inc)
                self.moments_blk[0, i, b] = rho
                self.moments_blk[1, i, b] = ux
                self.moments_blk[2, i, b] = uy
        else:
            for i, j in self.rho:
                rho, ux, uy = moments(self._node(src, i, j), self.inc)
                self.rho[i, j] = rho
                self.ux[i, j] = ux
                self.uy[i, j] = uy

    @ti.func
    def _tally(self, dev):
        # finite <=> the exponent bits are not all set; read from the bits, since fast math
        # may fold a NaN test such as dev != dev away
        finite = False
        if ti.static(self.dtype == ti.f32):
            finite = (ti.bit_cast(dev, ti.i32) & 0x7FFFFFFF) < 0x7F800000
        else:
            finite = (ti.bit_cast(dev, ti.i64) & ti.i64(0x7FFFFFFFFFFFFFFF)) < ti.i64(0x7FF0000000000000)
        if finite:
            ti.atomic_max(self.max_dev[None], dev)
        else:
            self.n_bad[None] += 1

    @ti.kernel
    def _deviation(self, src: ti.template()):
        # max over the grid of |rho - 1| and the count of non-finite densities (solid and padding
        # nodes sit at rest, rho = 1); a NaN or Inf anywhere in a node's populations makes
        # its rho NaN or infinite
        self.max_dev[None] = 0.0
        self.n_bad[None] = 0
        if ti.static(self.blocked):
            for i, b in ti.ndrange(self.nx, self.nblk):
                rho = src[0, i, b]
                for k in ti.static(range(1, Q)):
                    rho += src[k, i, b]
                dev = ti.abs(rho - 1.0)
                for m in ti.static(range(self.lanes)):
                    self._tally(dev[m])
        else:
            for i, j in ti.ndrange(self.nx, self.ny):
                self._tally(ti.abs(self._node(src, i, j).sum() - 1.0))

    # ------------------------------------------------------------------ steps
    def step(self, n: int = 1) -> None:
        """Advance ``n`` time steps with the current input; checks for divergence."""
        while n > 0:
            # Pairs of steps from buffer 0 in one launch (half the launch overhead).
            if self._sfd is not None:
                self._step_one(self.f[self.cur], self.f[1 - self.cur])
                self.cur = 1 - self.cur
                self._sfd_kernel(self.f[self.cur], *self._sfd)
                self.it += 1
                n -= 1
            elif n >= 2 and self.cur == 0:
                self._step_two()
                self.it += 2
                n -= 2
            else:
                self._step_one(self.f[self.cur], self.f[1 - self.cur])
                self.cur = 1 - self.cur
                self.it += 1
                n -= 1
            if self.it >= self._next_check:
                self.check()

    def advance(self, t_conv: float) -> None:
        """Advance by ``t_conv`` convective times."""
        self.step(self.units.steps(t_conv))

    def fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rho, ux, uy), each (nx, ny) float64, lattice units; solid nodes hold rho=1, u=0."""
        self._macroscopic(self.f[self.cur])
        if self.blocked:
            m = self.moments_blk.to_numpy().reshape(3, self.nx, self.nblk * self.lanes)[:, :, : self.ny]
            rho, ux, uy = (a.astype(np.float64) for a in m)
        else:
            rho = self.rho.to_numpy().astype(np.float64)
            ux = self.ux.to_numpy().astype(np.float64)
            uy = self.uy.to_numpy().astype(np.float64)
        solid = ~self.geometry.fluid
        rho[solid], ux[solid], uy[solid] = 1.0, 0.0, 0.0
        return rho, ux, uy

    def check(self) -> None:
        """Raise SimulationDiverged on NaN/Inf or density out of range."""
        self._next_check = self.it + self._check_steps
        self._deviation(self.f[self.cur])
        dev = float(self.max_dev[None]) if self.n_bad[None] == 0 else math.nan
        limit = self.config.solver.max_density_deviation
        if not math.isfinite(dev) or dev > limit:
            cause = "NaN/Inf in the populations" if not math.isfinite(dev) else \
                f"density deviation |rho - 1| = {dev:.3g} > {limit}"
            raise SimulationDiverged(
                f"simulation diverged at step {self.it} (t = {self.t:.2f} D/U): {cause}. "
                f"tau = {self.units.tau:.4f}, Ma = {self.units.mach:.3f}: raise flow.cells_per_d, "
                "lower flow.u_lattice, use solver.collision = 'trt', "
                "or reduce the input amplitude")

    def forces(self) -> tuple[float, float, float]:
        """(C_D, C_L, C_M) on the cylinder from the last step's momentum exchange."""
        fx, fy, tz = self.b_force.to_numpy().sum(axis=0)
        u = self.units
        return u.force_coefficient(fx), u.force_coefficient(fy), u.torque_coefficient(tz)


# Idle solvers of this process, by their flow and solver sections. Every new ``Solver`` pays
# seconds of Taichi's Python front end (the kernels of a data-oriented instance are built per
# instance, docs/solver.md), so runs one after another in one process (a Dask worker, the
# demo) lease one and give it back.
_IDLE: dict[str, list[Solver]] = {}
_KEEP = 2  # idle solvers kept per key


def _solver_key(config: Config) -> str:
    return json.dumps({"flow": asdict(config.flow), "solver": asdict(config.solver)}, sort_keys=True, default=str)


@contextmanager
def leased_solver(config: Config):
    """A solver for ``config`` in the state of a new one: an idle one of this process renewed,
    or a new one; it goes back to the idle set when the block ends, however it ends."""
    now = generation()
    for key in list(_IDLE):  # a Taichi re-initialisation freed every older solver's fields
        _IDLE[key] = [s for s in _IDLE[key] if s.generation == now]
    key = _solver_key(config)
    idle = _IDLE.setdefault(key, [])
    if idle:
        s = idle.pop()
        s.renew(config)
    else:
        s = Solver(config)
    try:
        yield s
    finally:
        if s.generation == generation() and len(_IDLE.setdefault(key, [])) < _KEEP:
            _IDLE[key].append(s)
