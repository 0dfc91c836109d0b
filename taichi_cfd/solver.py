"""The D2Q9 lattice Boltzmann solver for flow past a rotating cylinder: its state and its API.

A ``Solver`` holds one buffer set (two population buffers, ping-pong; the wall speed; the wall's
momentum exchange; the SFD filtered state) of its flow's ``Kernels`` (taichi_cfd/kernels.py: the
step, the boundary rules, the layouts), shared by every solver of that flow in the process; the
set goes back to the ``Kernels`` when the solver is garbage-collected, so the next solver of the
flow reuses its compiled kernels. The input u = Omega D / U (counter-clockwise positive) is a
scalar field: setting it between any two steps costs one scalar write.
"""

import math
import weakref

import numpy as np

from taichi_cfd.config import Config
from taichi_cfd.errors import SimulationDiverged
from taichi_cfd.kernels import Kernels, kernels_for
from taichi_cfd import lattice
from taichi_cfd.lattice import Q, W
from taichi_cfd.resources import check_memory


class Solver:
    """Advance the flow; ``set_input(u)`` and ``step(n)`` are all a controller needs."""

    def __init__(self, config: Config):
        check_memory(config)  # before the geometry or any field is allocated
        self.config = config
        self.kernels: Kernels = kernels_for(config)
        k = self.kernels
        self.units, self.geometry = k.units, k.geometry
        self.nx, self.ny, self.lanes, self.nblk, self.blocked = k.nx, k.ny, k.lanes, k.nblk, k.blocked
        self.dtype, self.np_dtype, self.u_lu = k.dtype, k.np_dtype, k.u_lu
        self.buffers = k.acquire()
        weakref.finalize(self, k.release, self.buffers)  # back to the pool when this solver is gone
        self.f, self.b_force = self.buffers.f, self.buffers.force
        self._start_counters(config.solver)
        self.reset()

    def _start_counters(self, sol) -> None:
        """Buffer index, step count, input, no SFD, the divergence check's period."""
        self.cur = 0
        self.it = 0
        self.u = 0.0
        self._sfd: tuple[float, float] | None = None
        self._check_steps = self.units.steps(sol.check_every)
        # one CPU thread: all the steps between two checks in one serial launch (Kernels.step_pairs)
        self.serial = sol.arch == "cpu" and sol.threads == 1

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
        b = self.buffers
        if b.fbar is None:
            b.fbar = self.kernels.populations()
        b.fbar.copy_from(self.f[self.cur])
        self._sfd = (chi / self.units.steps_per_tc, 1.0 / (delta * self.units.steps_per_tc))

    def set_input(self, u: float) -> None:
        """Set the rotation rate u = Omega D / U (counter-clockwise positive)."""
        self.u = float(u)
        self.buffers.wall[None] = self.units.omega_lu(self.u)

    # ------------------------------------------------------------------ steps
    def step(self, n: int = 1) -> None:
        """Advance ``n`` time steps with the current input; checks for divergence."""
        while n > 0:
            # Pairs of steps from buffer 0 in one launch (half the launch overhead), or on one CPU
            # thread every pair up to the next divergence check.
            if self._sfd is not None:
                self.kernels.step_one(self.f[self.cur], self.f[1 - self.cur], self.b_force, self.buffers.wall)
                self.cur = 1 - self.cur
                self.kernels.sfd(self.f[self.cur], self.buffers.fbar, *self._sfd)
                self.it += 1
                n -= 1
            elif n >= 2 and self.cur == 0 and self.serial:  # every pair up to the next check, one launch
                pairs = max(1, min(n, self._next_check - self.it) // 2)
                self.kernels.step_pairs(self.f[0], self.f[1], self.b_force, self.buffers.wall, pairs)
                self.it += 2 * pairs
                n -= 2 * pairs
            elif n >= 2 and self.cur == 0:
                self.kernels.step_two(self.f[0], self.f[1], self.b_force, self.buffers.wall)
                self.it += 2
                n -= 2
            else:
                self.kernels.step_one(self.f[self.cur], self.f[1 - self.cur], self.b_force, self.buffers.wall)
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
        k = self.kernels
        k.macroscopic(self.f[self.cur])
        if self.blocked:
            m = k.moments_blk.to_numpy().reshape(3, self.nx, self.nblk * self.lanes)[:, :, : self.ny]
            rho, ux, uy = (a.astype(np.float64) for a in m)
        else:
            rho = k.rho.to_numpy().astype(np.float64)
            ux = k.ux.to_numpy().astype(np.float64)
            uy = k.uy.to_numpy().astype(np.float64)
        solid = ~self.geometry.fluid
        rho[solid], ux[solid], uy[solid] = 1.0, 0.0, 0.0
        return rho, ux, uy

    def check(self) -> None:
        """Raise SimulationDiverged on NaN/Inf or density out of range."""
        self._next_check = self.it + self._check_steps
        k = self.kernels
        k.deviation(self.f[self.cur])
        dev = float(k.max_dev[None]) if k.n_bad[None] == 0 else math.nan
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
