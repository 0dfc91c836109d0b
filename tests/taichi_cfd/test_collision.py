"""Collision invariants and the viscosity they produce (Taylor-Green decay)."""

import math

import numpy as np
import pytest
import taichi as ti

from taichi_cfd.collision import bgk, trt, trt_omegas
from taichi_cfd.lattice import CX, CY, Q, equilibrium


def _collide_all(f_np, op, tau, inc):
    """Apply a collision operator to every column of f (Q, N) in a Taichi kernel."""
    n = f_np.shape[1]
    f = ti.field(ti.f32, shape=(Q, n))
    f.from_numpy(f_np.astype(np.float32))
    wp, wm = trt_omegas(tau, 3 / 16)

    @ti.kernel
    def run():
        for m in range(n):
            v = ti.Vector([f[k, m] for k in ti.static(range(Q))])
            out = v
            if ti.static(op == "trt"):
                out = trt(v, wp, wm, inc)
            else:
                out = bgk(v, 1.0 / tau, inc)
            for k in ti.static(range(Q)):
                f[k, m] = out[k]

    run()
    return f.to_numpy().astype(np.float64)


@pytest.mark.parametrize("op", ["bgk", "trt"])
@pytest.mark.parametrize("inc", [False, True])
def test_collision_conserves_mass_and_momentum(taichi, op, inc):
    rng = np.random.default_rng(1)
    n = 256
    f0 = equilibrium(1 + 0.02 * rng.standard_normal(n), 0.1 * rng.standard_normal(n), 0.1 * rng.standard_normal(n))
    f0 = f0 * (1 + 0.05 * rng.standard_normal(f0.shape))  # off equilibrium
    f1 = _collide_all(f0, op, 0.7, inc)
    c = np.array([np.ones(Q), CX, CY], float)
    np.testing.assert_allclose(c @ f1, c @ f0.astype(np.float32), atol=2e-6)
    assert np.abs(f1 - f0).max() > 1e-3  # it did relax


def _taylor_green_decay(op: str, tau: float, n: int = 64, steps: int = 600) -> float:
    """Measured kinematic viscosity from the decay of a periodic Taylor-Green vortex."""
    k = 2 * math.pi / n
    x = np.arange(n)
    xx, yy = np.meshgrid(x, x, indexing="ij")
    u0 = 0.02
    ux = -u0 * np.cos(k * xx) * np.sin(k * yy)
    uy = u0 * np.sin(k * xx) * np.cos(k * yy)
    rho = 1 - 3 * u0**2 / 4 * (np.cos(2 * k * xx) + np.cos(2 * k * yy))
    fa = ti.field(ti.f32, shape=(Q, n, n))
    fb = ti.field(ti.f32, shape=(Q, n, n))
    fa.from_numpy(equilibrium(rho, ux, uy).astype(np.float32))
    wp, wm = trt_omegas(tau, 3 / 16)

    @ti.kernel
    def step(src: ti.template(), dst: ti.template()):
        for i, j in ti.ndrange(n, n):
            v = ti.Vector([src[q, (i - CX[q]) % n, (j - CY[q]) % n] for q in ti.static(range(Q))])
            out = v
            if ti.static(op == "trt"):
                out = trt(v, wp, wm, True)
            else:
                out = bgk(v, 1.0 / tau, True)
            for q in ti.static(range(Q)):
                dst[q, i, j] = out[q]

    def amplitude(f):
        fn = f.to_numpy().astype(np.float64)
        jx = np.tensordot(np.array(CX, float), fn, 1)
        return np.sum(jx * -np.cos(k * xx) * np.sin(k * yy)) / np.sum((np.cos(k * xx) * np.sin(k * yy)) ** 2)

    a0 = amplitude(fa)
    for _ in range(steps // 2):
        step(fa, fb)
        step(fb, fa)
    a1 = amplitude(fa)
    # u ~ exp(-2 nu k^2 t)
    return -math.log(a1 / a0) / (2 * k * k * steps)


@pytest.mark.parametrize("op,tau", [("bgk", 0.8), ("trt", 0.8), ("trt", 0.56)])
def test_taylor_green_decay_gives_configured_viscosity(taichi, op, tau):
    nu = (tau - 0.5) / 3
    assert _taylor_green_decay(op, tau) == pytest.approx(nu, rel=0.01)
