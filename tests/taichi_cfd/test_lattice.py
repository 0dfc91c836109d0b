import numpy as np

from taichi_cfd.lattice import CS2, CX, CY, OPP, MIRROR_Y, Q, WEIGHTS, equilibrium, moments


def test_weights_and_velocities_are_isotropic():
    c = np.array([CX, CY], float)
    assert abs(WEIGHTS.sum() - 1) < 1e-15
    np.testing.assert_allclose(c @ WEIGHTS, 0, atol=1e-15)
    np.testing.assert_allclose((c * WEIGHTS) @ c.T, CS2 * np.eye(2), atol=1e-15)
    assert all(CX[OPP[k]] == -CX[k] and CY[OPP[k]] == -CY[k] for k in range(Q))
    assert all(CX[MIRROR_Y[k]] == CX[k] and CY[MIRROR_Y[k]] == -CY[k] for k in range(Q))


def test_equilibrium_moments():
    rng = np.random.default_rng(0)
    rho = 1 + 0.05 * rng.standard_normal(50)
    ux, uy = 0.1 * rng.standard_normal(50), 0.1 * rng.standard_normal(50)
    f = equilibrium(rho, ux, uy)
    r, vx, vy = moments(f)
    np.testing.assert_allclose(r, rho, rtol=1e-13)
    np.testing.assert_allclose(vx, ux, atol=1e-13)
    np.testing.assert_allclose(vy, uy, atol=1e-13)
    # second moment: Pi = rho c_s^2 I + rho u u
    pxx = np.tensordot(np.array(CX, float) ** 2, f, 1)
    pxy = np.tensordot(np.array(CX, float) * np.array(CY, float), f, 1)
    np.testing.assert_allclose(pxx, rho * CS2 + rho * ux * ux, rtol=1e-12)
    np.testing.assert_allclose(pxy, rho * ux * uy, atol=1e-13)
