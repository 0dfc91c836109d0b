"""Collision operators, as Taichi functions on one node's nine populations.

Both relax towards the second-order equilibrium and conserve mass and momentum.

BGK:  f* = f - (f - f^eq) / tau
TRT:  f* = f - w+ (f+ - f^eq+) - w- (f- - f^eq-),  f^(+/-)_i = (f_i +/- f_opp(i)) / 2,
      w+ = 1 / tau,  1 / w- = 1/2 + Lambda / (tau - 1/2)   (Ginzburg 2008)
"""



import taichi as ti

from taichi_cfd.lattice import CX, CY, OPP, Q, W


@ti.func
def equilibrium(rho, ux, uy):
    """f^eq_i = w_i rho (1 + 3 c.u + 9/2 (c.u)^2 - 3/2 u.u), a 9-vector."""
    usq = 1.5 * (ux * ux + uy * uy)
    return ti.Vector([W[k] * rho * (1.0 + 3.0 * (CX[k] * ux + CY[k] * uy)
                                    + 4.5 * (CX[k] * ux + CY[k] * uy) ** 2 - usq)
                      for k in ti.static(range(Q))])


@ti.func
def moments(f):
    """(rho, ux, uy) of a 9-vector of populations."""
    rho = f.sum()
    jx = f[1] - f[3] + f[5] - f[6] - f[7] + f[8]
    jy = f[2] - f[4] + f[5] + f[6] - f[7] - f[8]
    return rho, jx / rho, jy / rho


@ti.func
def bgk(f, omega):
    rho, ux, uy = moments(f)
    return f - omega * (f - equilibrium(rho, ux, uy))


@ti.func
def trt(f, omega_p, omega_m):
    rho, ux, uy = moments(f)
    feq = equilibrium(rho, ux, uy)
    fneq = f - feq
    return ti.Vector([f[k] - 0.5 * omega_p * (fneq[k] + fneq[OPP[k]])
                      - 0.5 * omega_m * (fneq[k] - fneq[OPP[k]]) for k in ti.static(range(Q))])


def trt_omegas(tau: float, magic: float) -> tuple[float, float]:
    """(w+, w-) for the TRT operator with relaxation time tau and magic parameter Lambda."""
    return 1.0 / tau, 1.0 / (0.5 + magic / (tau - 0.5))


COLLISIONS = {"bgk": bgk, "trt": trt}
