"""Collision operators, as Taichi functions on one node's nine populations.

Both relax towards the second-order equilibrium and conserve mass and momentum. The
equilibrium is the standard (compressible) one, or He & Luo's (1997) incompressible
form in which the velocity terms carry the reference density rho_0 = 1:

    standard:       f^eq_i = w_i rho (1 + 3 c.u + 9/2 (c.u)^2 - 3/2 u.u),   u = j / rho
    incompressible: f^eq_i = w_i (rho + 3 c.u + 9/2 (c.u)^2 - 3/2 u.u),     u = j

With the standard form the density rise of a few per cent ahead of a body (the pressure
p = rho c_s^2 it carries) also raises its momentum and stresses; the DFG drag then
comes out ~2 % high at U = 0.05. The incompressible form removes that O(Ma^2) error.

Each operator takes the nine populations of one node (a ti.Vector) or of a block of nodes
(a list of nine lane vectors, what the solver's bulk kernel passes) and returns the same form.

BGK:  f* = f - (f - f^eq) / tau
TRT:  f* = f - w+ (f+ - f^eq+) - w- (f- - f^eq-),  f^(+/-)_i = (f_i +/- f_opp(i)) / 2,
      w+ = 1 / tau,  1 / w- = 1/2 + Lambda / (tau - 1/2)   (Ginzburg 2008)
"""



import taichi as ti

from taichi_cfd.lattice import CX, CY, OPP, Q, W


@ti.func
def _like(f: ti.template(), out: ti.template()):
    """``out`` (a list of nine populations) in the form ``f`` came in: a ti.Vector for one
    node, the list itself for a block of nodes (nine vectors of lanes)."""
    if ti.static(isinstance(f, list)):
        return out
    else:
        return ti.Vector(out)


@ti.func
def _velocity_density(rho, inc: ti.template()):
    # the density the velocity terms of f^eq carry: rho_0 = 1 (incompressible) or rho
    if ti.static(inc):
        return 1.0
    else:
        return rho


@ti.func
def _equilibria(rho, ux, uy, inc: ti.template()):
    # the nine f^eq_i as a list; rho, ux, uy scalars or lane vectors alike
    usq = 1.5 * (ux * ux + uy * uy)
    r = _velocity_density(rho, inc)
    return [W[k] * (rho + r * (3.0 * (CX[k] * ux + CY[k] * uy) + 4.5 * (CX[k] * ux + CY[k] * uy) ** 2 - usq))
            for k in ti.static(range(Q))]


@ti.func
def equilibrium(rho, ux, uy, inc: ti.template()):
    """The 9-vector f^eq(rho, u) at one node; ``inc`` selects the incompressible form."""
    return ti.Vector(_equilibria(rho, ux, uy, inc))


@ti.func
def moments(f, inc: ti.template()):
    """(rho, ux, uy) of nine populations (a 9-vector, or a list of nine lane vectors)."""
    rho = f[0] + f[1] + f[2] + f[3] + f[4] + f[5] + f[6] + f[7] + f[8]
    jx = f[1] - f[3] + f[5] - f[6] - f[7] + f[8]
    jy = f[2] - f[4] + f[5] + f[6] - f[7] - f[8]
    ux, uy = jx, jy
    if ti.static(not inc):
        ux, uy = jx / rho, jy / rho
    return rho, ux, uy


@ti.func
def bgk(f, omega, inc: ti.template()):
    rho, ux, uy = moments(f, inc)
    eq = _equilibria(rho, ux, uy, inc)
    return _like(f, [f[k] - omega * (f[k] - eq[k]) for k in ti.static(range(Q))])


@ti.func
def trt(f, omega_p, omega_m, inc: ti.template()):
    # Pairwise form: for each pair (k, opp(k)) with c.u = cu,
    #   e+ = w (rho + 9/2 cu^2 - 3/2 u.u) [x rho for u-terms if compressible],  e- = 3 w rho cu
    #   f*_k = f_k - w+ (f+ - e+) - w- (f- - e-),  f*_opp = f_opp - w+ (f+ - e+) + w- (f- - e-)
    rho, ux, uy = moments(f, inc)
    usq = 1.5 * (ux * ux + uy * uy)
    r = _velocity_density(rho, inc)
    out = [f[k] for k in ti.static(range(Q))]
    out[0] = f[0] - omega_p * (f[0] - W[0] * (rho - r * usq))
    for k in ti.static((1, 2, 5, 6)):
        cu = CX[k] * ux + CY[k] * uy
        ep = W[k] * (rho + r * (4.5 * cu * cu - usq))
        em = W[k] * r * 3.0 * cu
        dp = omega_p * (0.5 * (f[k] + f[OPP[k]]) - ep)
        dm = omega_m * (0.5 * (f[k] - f[OPP[k]]) - em)
        out[k] = f[k] - dp - dm
        out[OPP[k]] = f[OPP[k]] - dp + dm
    return _like(f, out)


def trt_omegas(tau: float, magic: float) -> tuple[float, float]:
    """(w+, w-) for the TRT operator with relaxation time tau and magic parameter Lambda."""
    return 1.0 / tau, 1.0 / (0.5 + magic / (tau - 0.5))


COLLISIONS = {"bgk": bgk, "trt": trt}
