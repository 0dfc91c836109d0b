"""The D2Q9 lattice Boltzmann solver for flow past a rotating cylinder.

One time step (populations stored post-collision, two buffers ping-pong):

    bulk:      for every interior node x:  f_i(x) <- C[ f*_i(x - c_i) ]        (pull + collide)
    boundary:  for every listed node: rebuild the streamed f from the boundary rules, collide,
               and record the momentum exchanged with the cylinder.

The bulk kernel has no branches; the few thousand listed nodes (sides, inlet, outlet,
cylinder) are handled by a small second kernel that overwrites what the bulk wrote there.
The input u = Omega D / U (counter-clockwise positive) is a scalar field: setting it
between any two steps costs one scalar write.
"""



import math

import numpy as np
import taichi as ti

from taichi_cfd.collision import bgk, equilibrium, moments, trt, trt_omegas
from taichi_cfd.config import Config
from taichi_cfd.errors import KoopError
from taichi_cfd.geometry import CellKind, Geometry, build_geometry
from taichi_cfd import lattice
from taichi_cfd.runtime import default_precision
from taichi_cfd.lattice import CX, CY, MIRROR_Y, OPP, Q, W


class SimulationDiverged(KoopError, RuntimeError):
    """The run blew up; the message gives the step, the cause and what to change."""


@ti.data_oriented
class Solver:
    """Advance the flow; ``set_input(u)`` and ``step(n)`` are all a controller needs."""

    def __init__(self, config: Config):
        from taichi_cfd.resources import check_memory

        check_memory(config)  # before the geometry or any field is allocated
        self.config = config
        flow, sol = config.flow, config.solver
        self.units = flow.units
        self.geometry: Geometry = build_geometry(flow)
        g = self.geometry
        self.nx, self.ny = g.nx, g.ny
        if default_precision() != sol.precision:
            raise RuntimeError(
                f"Taichi was initialised for {default_precision()} but solver.precision = "
                f"{sol.precision!r}: call init_taichi(precision={sol.precision!r}) first")
        self.dtype = ti.f32 if sol.precision == "fp32" else ti.f64
        self.np_dtype = np.float32 if sol.precision == "fp32" else np.float64
        tau = self.units.tau
        self.omega = 1.0 / tau
        self.omega_p, self.omega_m = trt_omegas(tau, sol.trt_magic)
        self.use_trt = sol.collision == "trt"
        self.inc = sol.equilibrium == "incompressible"
        self.freeslip = flow.case == "unconfined" and flow.lateral == "freeslip"
        self.convective = flow.outlet == "convective"
        self.u_lu = self.units.u_lu
        self.lanes = sol.lanes if sol.arch == "cpu" else 1  # SIMD blocks are a CPU matter

        self.f = [ti.field(self.dtype, shape=(Q, self.nx, self.ny)) for _ in range(2)]
        nb = len(g.nodes)
        self.nb = nb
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
        self.b_ij.from_numpy(g.nodes)
        self.b_kind.from_numpy(g.node_kind)
        self.b_q.from_numpy(g.q.astype(self.np_dtype))
        self.b_far.from_numpy(g.q_far.astype(np.int32))
        self.b_rw.from_numpy(g.r_wall.astype(self.np_dtype))
        self.inlet.from_numpy((g.inlet_profile * self.u_lu).astype(self.np_dtype))
        self.cur = 0
        self.it = 0
        self.u = 0.0
        self.fbar = None  # SFD filtered state, allocated by enable_sfd
        self._sfd: tuple[float, float] | None = None
        self._check_steps = self.units.steps(sol.check_every)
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
        """Everything needed to continue bit for bit: populations, step count, input, and the
        last step's wall momentum exchange (what ``forces()`` reports)."""
        return {"f": self.f[self.cur].to_numpy(), "it": self.it, "u": self.u, "force": self.b_force.to_numpy()}

    def set_state(self, state: dict) -> None:
        f = np.asarray(state["f"])
        if f.shape != (Q, self.nx, self.ny):
            raise ValueError(f"state has populations of shape {f.shape}, this grid needs {(Q, self.nx, self.ny)}")
        self.cur = 0
        self.f[0].from_numpy(f.astype(self.np_dtype))
        self.it = int(state["it"])
        self.set_input(float(state["u"]))
        if "force" in state:
            self.b_force.from_numpy(np.asarray(state["force"], dtype=np.float64))
        else:
            self.b_force.fill(0.0)
        self._next_check = self.it + self._check_steps

    def enable_sfd(self, chi: float, delta: float) -> None:
        """Damp unsteadiness towards the base flow: gain ``chi`` (U/D), filter width ``delta`` (D/U)."""
        if self.fbar is None:
            self.fbar = ti.field(self.dtype, shape=(Q, self.nx, self.ny))
        self.fbar.copy_from(self.f[self.cur])
        self._sfd = (chi / self.units.steps_per_tc, 1.0 / (delta * self.units.steps_per_tc))

    def set_input(self, u: float) -> None:
        """Set the rotation rate u = Omega D / U (counter-clockwise positive)."""
        self.u = float(u)
        self.omega_wall[None] = self.units.omega_lu(self.u)

    # ---------------------------------------------------------------- kernels
    @ti.func
    def _collide(self, f):
        out = f
        if ti.static(self.use_trt):
            out = trt(f, self.omega_p, self.omega_m, self.inc)
        else:
            out = bgk(f, self.omega, self.inc)
        return out

    @ti.func
    def _bulk(self, src: ti.template(), dst: ti.template()):
        # Blocks of ``lanes`` consecutive nodes along j (the contiguous axis), written out lane
        # by lane: identical straight-line code on consecutive addresses, which LLVM's SLP
        # vectoriser turns into SIMD (scalar Taichi code is not vectorised on the CPU); the
        # last ragged nodes of each column go one at a time.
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
        return ti.Vector([src[k, i, j] for k in ti.static(range(Q))])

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
                        fi = src[ib, i, j]
                        fo = fi + wall
                        if qv < 0.5:
                            if self.b_far[n, o] != 0:
                                fo = 2.0 * qv * fi + (1.0 - 2.0 * qv) * src[ib, i + CX[o], j + CY[o]] + wall
                        else:
                            fo = (fi + (2.0 * qv - 1.0) * src[o, i, j] + wall) / (2.0 * qv)
                        f[o] = fo
                        # Momentum given to the wall, Galilean invariant (Wen et al. 2014):
                        # F = f*_i (c_i - u_w) - f_o (c_o - u_w),  c_i = -c_o
                        fx = -(fi + fo) * CX[o] - (fi - fo) * uwx
                        fy = -(fi + fo) * CY[o] - (fi - fo) * uwy
                        force += ti.Vector([fx, fy, rw[0] * fy - rw[1] * fx], dt=ti.f64)
                    elif sj < 0 or sj >= self.ny:
                        if ti.static(self.freeslip):
                            f[o] = src[MIRROR_Y[o], si, j]  # specular reflection
                        else:
                            f[o] = src[OPP[o], i, j]  # half-way bounce-back
                    else:
                        f[o] = src[o, si, sj]
                out = self._collide(f)
            for k in ti.static(range(Q)):
                dst[k, i, j] = out[k]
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
        for k, i, j in f:
            d = f[k, i, j] - self.fbar[k, i, j]
            f[k, i, j] -= chi * d
            self.fbar[k, i, j] += rate * d

    @ti.kernel
    def _macroscopic(self, src: ti.template()):
        for i, j in self.rho:
            rho, ux, uy = moments(self._node(src, i, j), self.inc)
            self.rho[i, j] = rho
            self.ux[i, j] = ux
            self.uy[i, j] = uy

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
        rho = self.rho.to_numpy().astype(np.float64)
        ux = self.ux.to_numpy().astype(np.float64)
        uy = self.uy.to_numpy().astype(np.float64)
        solid = ~self.geometry.fluid
        rho[solid], ux[solid], uy[solid] = 1.0, 0.0, 0.0
        return rho, ux, uy

    def check(self) -> None:
        """Raise SimulationDiverged on NaN/Inf or density out of range."""
        self._next_check = self.it + self._check_steps
        rho, ux, uy = self.fields()
        dev = float(np.max(np.abs(rho - 1.0))) if np.isfinite(rho).all() else math.inf
        limit = self.config.solver.max_density_deviation
        if not (np.isfinite(ux).all() and np.isfinite(uy).all()) or dev > limit:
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
