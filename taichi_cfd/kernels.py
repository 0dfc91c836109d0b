"""The solver's Taichi kernels, built once per process for each set of compile-time constants.

A ``Kernels`` object holds what a flow and its solver rules fix: the grid, the relaxation rates,
the boundary rules (all compile-time constants of the kernels, ``ti.static``), the list of nodes
the boundary kernel handles and the inflow profile, the scratch fields the moments and the
divergence check write, and the solvers' buffers (``Buffers``: two population buffers, the wall
speed, the momentum exchange, the SFD state). Taichi builds a kernel once per set of field
arguments - seconds of its Python front end per kernel and buffer set, with a warm offline
cache - so a solver takes a free buffer set of its flow's ``Kernels`` (``acquire``) and gives it
back when it is garbage-collected: solvers made one after another in a process (tests, a Dask
worker's episodes, the demo) build each kernel once. (Taichi ndarrays would need no such pool,
but the bulk kernel on ndarrays of lane vectors ran 6x slower on the CPU.)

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
"""

import json
from dataclasses import asdict, dataclass

import numpy as np
import taichi as ti

from taichi_cfd.collision import _equilibria, bgk, equilibrium, moments, trt, trt_omegas
from taichi_cfd.config import Config
from taichi_cfd.geometry import CellKind, Geometry, build_geometry
from taichi_cfd.lattice import CX, CY, MIRROR_Y, OPP, Q, W
from taichi_cfd.runtime import default_precision, generation


@dataclass
class Buffers:
    """One solver's fields: populations ``f`` (two buffers, ping-pong), the wall's angular velocity
    ``wall`` () in lattice units, the listed nodes' momentum exchange ``force`` (nb,) of (Fx, Fy,
    torque), and the SFD filtered state ``fbar`` (allocated by the first ``enable_sfd``)."""

    f: list
    wall: object
    force: object
    fbar: object = None


@ti.data_oriented
class Kernels:
    """The kernels of one flow (``config.flow``) under one set of solver rules; see the module docstring."""

    def __init__(self, config: Config):
        self.units = config.flow.units
        self.geometry: Geometry = build_geometry(config.flow)
        self.nx, self.ny = self.geometry.nx, self.geometry.ny
        self._set_precision(config.solver)
        self._set_rules(config)
        self.lanes = config.solver.lanes if config.solver.arch == "cpu" else 1  # SIMD blocks are a CPU matter
        self.blocked = config.solver.kernel == "blocked"
        self.nblk = -(-self.ny // self.lanes)  # blocks per column, the last one padded
        listed = self._listed_nodes()
        self._allocate_fields(len(listed[0]))
        self._upload_boundary(listed)
        self.generation = generation()
        self._free: list[Buffers] = []  # buffer sets released by solvers that are gone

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

    def populations(self):
        """A population buffer: (Q, nx, nblk) vectors of ``lanes`` (blocked) or (Q, nx, ny)."""
        if self.blocked:
            return ti.Vector.field(self.lanes, self.dtype, shape=(Q, self.nx, self.nblk))
        return ti.field(self.dtype, shape=(Q, self.nx, self.ny))

    def acquire(self) -> "Buffers":
        """A buffer set no live solver holds: a released one (its second buffer zeroed, as allocated)
        or a new one."""
        if self._free:
            b = self._free.pop()
            b.f[1].fill(0)
            return b
        return Buffers(f=[self.populations() for _ in range(2)], wall=ti.field(self.dtype, shape=()),
                       force=ti.Vector.field(3, ti.f64, shape=self.b_kind.shape[0]))

    def release(self, b: "Buffers") -> None:
        """Take ``b`` back (a solver's finaliser); a set from before a Taichi re-initialisation is dropped."""
        if self.generation == generation():
            self._free.append(b)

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
        """The boundary list (nb rows), the inflow profile (ny,) and its blocks (nblk, L), and the
        scratch the moments and the divergence check write."""
        L, nbk = self.lanes, self.nblk
        self.b_ij = ti.Vector.field(2, ti.i32, shape=nb)
        self.b_kind = ti.field(ti.i32, shape=nb)
        self.b_q = ti.field(self.dtype, shape=(nb, Q))
        self.b_far = ti.field(ti.i32, shape=(nb, Q))
        self.b_rw = ti.Vector.field(2, self.dtype, shape=(nb, Q))
        self.inlet = ti.field(self.dtype, shape=self.ny)  # inflow speed in lattice units
        self.inlet_blk = ti.Vector.field(L, self.dtype, shape=nbk)
        self.rho = ti.field(self.dtype, shape=(self.nx, self.ny))
        self.ux = ti.field(self.dtype, shape=(self.nx, self.ny))
        self.uy = ti.field(self.dtype, shape=(self.nx, self.ny))
        self.moments_blk = ti.Vector.field(L, self.dtype, shape=(3, self.nx, nbk)) if self.blocked else None
        self.max_dev = ti.field(self.dtype, shape=())  # max |rho - 1| over the grid
        self.n_bad = ti.field(ti.i32, shape=())  # nodes whose density is NaN or Inf

    def _upload_boundary(self, listed: tuple[np.ndarray, ...]) -> None:
        """Copy the boundary list and the inflow profile to the device."""
        nodes, node_kind, q, q_far, r_wall = listed
        self.b_ij.from_numpy(nodes)
        self.b_kind.from_numpy(node_kind)
        self.b_q.from_numpy(q.astype(self.np_dtype))
        self.b_far.from_numpy(q_far.astype(np.int32))
        self.b_rw.from_numpy(r_wall.astype(self.np_dtype))
        inlet = (self.geometry.inlet_profile * self.u_lu).astype(self.np_dtype)
        self.inlet.from_numpy(inlet)
        self.inlet_blk.from_numpy(np.pad(inlet, (0, self.nblk * self.lanes - self.ny)).reshape(self.nblk, self.lanes))  # padding: no inflow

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
    def _boundary(self, src: ti.template(), dst: ti.template(), force_out: ti.template(), omega_wall: ti.template()):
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
                wz = omega_wall[None]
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
            force_out[n] = force

    @ti.kernel
    def step_one(self, src: ti.template(), dst: ti.template(), force: ti.template(), wall: ti.template()):
        """One step src -> dst; ``force`` (nb,) gets each listed node's (Fx, Fy, torque); ``wall`` () holds
        the cylinder's angular velocity in lattice units."""
        self._bulk(src, dst)
        self._boundary(src, dst, force, wall)

    @ti.kernel
    def step_two(self, f0: ti.template(), f1: ti.template(), force: ti.template(), wall: ti.template()):
        """Two steps in one launch: f0 -> f1 -> f0."""
        self._bulk(f0, f1)
        self._boundary(f0, f1, force, wall)
        self._bulk(f1, f0)
        self._boundary(f1, f0, force, wall)

    @ti.kernel
    def step_pairs(self, f0: ti.template(), f1: ti.template(), force: ti.template(), wall: ti.template(),
                   pairs: ti.i32):
        """``pairs`` times step_two's f0 -> f1 -> f0 in one launch, on one thread: the outer loop is
        serial, so Taichi runs the node loops inside it serially too. The path of a solver on one CPU
        thread (``Solver.step``; a Dask worker's episodes): one launch per interval instead of one per two
        steps, each of which costs ~0.3-0.8 ms of Python and of starting its eight parallel tasks
        (a fifth to a third of a step on the quick grid; docs/solver.md). The same arithmetic in the same order
        (Taichi runs without fast math, ``init_taichi``): the same bits as step_two's launches."""
        ti.loop_config(serialize=True)
        for _ in range(pairs):
            self._bulk(f0, f1)
            self._boundary(f0, f1, force, wall)
            self._bulk(f1, f0)
            self._boundary(f1, f0, force, wall)

    @ti.kernel
    def sfd(self, f: ti.template(), fbar: ti.template(), chi: float, rate: float):
        # Selective frequency damping (Akervik et al. 2006) on the populations, explicit Euler:
        #   f <- f - chi (f - fbar),  fbar <- fbar + (f - fbar) / Delta   (per step, lattice units)
        for I in ti.grouped(f):  # a node or a block of nodes (padding included: it is at rest)
            d = f[I] - fbar[I]
            f[I] -= chi * d
            fbar[I] += rate * d

    @ti.kernel
    def macroscopic(self, src: ti.template()):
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
    def deviation(self, src: ti.template()):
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


# The kernels of this process, by the config sections they depend on; a Taichi
# re-initialisation frees their fields, so an older generation's are dropped.
_BUILT: dict[str, Kernels] = {}


def _kernels_key(config: Config) -> str:
    sol = asdict(config.solver)
    for runtime_only in ("threads", "check_every", "max_density_deviation"):  # no kernel reads these
        sol.pop(runtime_only)
    return json.dumps({"flow": asdict(config.flow), "solver": sol}, sort_keys=True, default=str)


def kernels_for(config: Config) -> Kernels:
    """The ``Kernels`` of this flow and solver rules, built once per Taichi runtime."""
    now = generation()
    for key in [k for k, v in _BUILT.items() if v.generation != now]:
        del _BUILT[key]
    key = _kernels_key(config)
    if key not in _BUILT:
        _BUILT[key] = Kernels(config)
    return _BUILT[key]
