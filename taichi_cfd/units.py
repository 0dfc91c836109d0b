"""Conversion between physical (convective) units and lattice units.

Physical units: lengths in cylinder diameters D, speeds in U, times in D/U.
Lattice units (suffix ``_lu``): dx = dt = 1, c_s^2 = 1/3.

    nu_lu = U_lu D_lu / Re,   tau = 3 nu_lu + 1/2,   one D/U = D_lu / U_lu steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Units:
    re: float
    u_lu: float
    cells_per_d: int

    @property
    def d_lu(self) -> float:
        return float(self.cells_per_d)

    @property
    def nu_lu(self) -> float:
        return self.u_lu * self.d_lu / self.re

    @property
    def tau(self) -> float:
        return 3.0 * self.nu_lu + 0.5

    @property
    def mach(self) -> float:
        return self.u_lu / math.sqrt(1.0 / 3.0)

    @property
    def steps_per_tc(self) -> float:
        """Time steps per convective time D/U."""
        return self.d_lu / self.u_lu

    def steps(self, t_conv: float) -> int:
        """Number of whole steps covering ``t_conv`` convective times."""
        return max(1, round(t_conv * self.steps_per_tc))

    def force_coefficient(self, force_lu: float, rho: float = 1.0) -> float:
        """C = 2 F / (rho U^2 D), F per unit span in lattice units."""
        return 2.0 * force_lu / (rho * self.u_lu**2 * self.d_lu)

    def torque_coefficient(self, torque_lu: float, rho: float = 1.0) -> float:
        """C_M = 2 T / (rho U^2 D^2)."""
        return 2.0 * torque_lu / (rho * self.u_lu**2 * self.d_lu**2)

    def pressure_coefficient(self, rho_lu, rho_inf: float = 1.0):
        """C_p = (p - p_inf) / (rho_0 U^2 / 2) from the lattice density: p = c_s^2 rho, c_s^2 = 1/3,
        p_inf = c_s^2 rho_inf (rho_inf = rho_0 = 1, the reference density of the inflow and the
        pressure outlet), so C_p = 2 c_s^2 (rho - rho_inf) / U_lu^2."""
        return 2.0 * (rho_lu - rho_inf) / (3.0 * self.u_lu**2)

    def omega_lu(self, u: float) -> float:
        """Angular velocity in lattice units from the input u = Omega D / U."""
        return u * self.u_lu / self.d_lu
