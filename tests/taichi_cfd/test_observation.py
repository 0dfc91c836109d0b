import numpy as np
import pytest

from taichi_cfd.config import load_config
from taichi_cfd.geometry import CellKind, build_geometry
from taichi_cfd.observation import Observer


@pytest.fixture
def setup():
    cfg = load_config("configs/quick.toml")
    g = build_geometry(cfg.flow)
    return cfg, g, Observer(g, cfg.observation, cfg.flow.units)


def test_geometry_wall_links_lie_on_the_circle(setup):
    cfg, g, _ = setup
    q, rw = g.q, g.r_wall
    links = q > 0
    assert links.sum() > 4 * cfg.flow.cells_per_d
    assert np.all((q[links] > 0) & (q[links] <= 1))
    np.testing.assert_allclose(np.hypot(rw[links][:, 0], rw[links][:, 1]), g.radius_lu, atol=1e-9)
    # every fluid node next to the cylinder is listed as an edge node
    assert np.all(g.node_kind[links.any(axis=1)] == CellKind.EDGE)


def test_geometry_is_symmetric_about_the_centre_line(setup):
    _, g, _ = setup
    assert np.array_equal(g.kind, g.kind[:, ::-1])


def test_bilinear_sampling_is_exact_for_linear_fields(setup):
    cfg, g, obs = setup
    xx, yy = np.meshgrid(g.xs, g.ys, indexing="ij")
    field = 2.0 * xx - 3.0 * yy + 1.0
    ox, oy = np.meshgrid(obs.x, obs.y)
    np.testing.assert_allclose(obs.grid(field), 2.0 * ox - 3.0 * oy + 1.0, atol=1e-10)


def test_points_inside_the_cylinder_get_free_stream_values_and_the_rest_the_flow(setup):
    # a non-uniform flow (a uniform stream would look right whatever the fill did)
    cfg, g, obs = setup
    u = cfg.flow.units.u_lu
    xx, yy = np.meshgrid(np.arange(g.nx), np.arange(g.ny), indexing="ij")
    rho = 1.0 + 1e-3 * np.sin(0.05 * xx) * np.cos(0.07 * yy)
    ux, uy = u * (0.5 + 0.1 * np.sin(0.05 * yy)), u * 0.2 * np.cos(0.03 * xx)  # lattice velocities
    snap = obs.snapshot(rho, ux, uy)
    inside = obs.inside
    assert 0 < inside.sum() < 0.05 * inside.size
    np.testing.assert_allclose(snap[0][inside], 1.0)
    np.testing.assert_allclose(snap[1][inside], 1.0, rtol=1e-6)
    np.testing.assert_allclose(snap[2][inside], 0.0)
    # outside: the sampled flow, far from free stream (x-momentum 0.4 - 0.6, not 1)
    assert np.abs(snap[1][~inside] - 1.0).min() > 0.1 and np.abs(snap[2][~inside]).max() > 0.1


def test_snapshot_channels_and_free_stream_inside_cylinder(setup):
    cfg, g, obs = setup
    u = cfg.flow.units.u_lu
    rho = np.ones((g.nx, g.ny))
    snap = obs.snapshot(rho, np.full_like(rho, u), np.zeros_like(rho))
    assert snap.shape == (4, 64, 128) and snap.dtype == np.float32
    np.testing.assert_allclose(snap[0], 1.0)
    np.testing.assert_allclose(snap[1], 1.0, rtol=1e-6)  # x-momentum in rho_0 U
    np.testing.assert_allclose(snap[2], 0.0)
    p = 1.0 / 3.0 / u**2
    np.testing.assert_allclose(snap[3], p / 0.4 + 0.5, rtol=1e-6)  # E = p/(gamma-1) + rho u^2/2


def test_residual_is_pyfr_definition(setup):
    _, g, obs = setup
    u = obs.units.u_lu
    rho = np.ones((g.nx, g.ny))
    a, b = np.zeros_like(rho), np.zeros_like(rho)
    assert np.isnan(obs.residual(0.0, rho, a, b)).all()
    b2 = b.copy()
    b2[10, 10] = 3 * u  # a single change of my by 3 over dt = 0.5
    np.testing.assert_allclose(obs.residual(0.5, rho, a, b2), [0.0, 6.0])


def test_probes_interpolate_velocity(setup):
    cfg, g, obs = setup
    u = cfg.flow.units.u_lu
    xx, yy = np.meshgrid(g.xs, g.ys, indexing="ij")
    p = obs.probes(u * xx, u * yy)
    np.testing.assert_allclose(p, np.array(cfg.observation.probes), atol=1e-10)


def test_bilinear_is_exact_between_nodes_for_a_bilinear_field(setup):
    # f = a + b x + c y + d x y: bilinear interpolation reproduces it inside every cell, not only at nodes
    from taichi_cfd.observation import Bilinear

    _, g, _ = setup
    xx, yy = np.meshgrid(g.xs, g.ys, indexing="ij")
    f = lambda x, y: 0.7 + 2.0 * x - 3.0 * y + 0.5 * x * y  # noqa: E731
    rng = np.random.default_rng(0)
    px = rng.uniform(g.xs[1], g.xs[-2], 200)
    py = rng.uniform(g.ys[1], g.ys[-2], 200)
    np.testing.assert_allclose(Bilinear(g, px, py)(f(xx, yy)), f(px, py), rtol=0, atol=1e-10)
    # a cell's centre is the mean of its 4 nodes; a node is the node's own value
    i, j = 30, 20
    cx, cy = g.xs[i] + g.h / 2, g.ys[j] + g.h / 2
    field = f(xx, yy)
    assert Bilinear(g, np.array([cx]), np.array([cy]))(field)[0] == pytest.approx(field[i:i + 2, j:j + 2].mean(), abs=1e-12)
    assert Bilinear(g, np.array([g.xs[i]]), np.array([g.ys[j]]))(field)[0] == pytest.approx(field[i, j], abs=1e-12)


def test_surface_pressure_points_are_in_the_fluid_and_give_cp(setup):
    import dataclasses

    from taichi_cfd.observation import PRESSURE_OFFSET_CELLS

    cfg, g, _ = setup
    o = dataclasses.replace(cfg.observation, pressure=(0.0, 90.0, 180.0, 270.0, 33.3))
    obs = Observer(g, o, cfg.flow.units)
    r = 0.5 + PRESSURE_OFFSET_CELLS * g.h
    np.testing.assert_allclose(np.hypot(*obs.pressure_xy.T), r)
    np.testing.assert_allclose(obs.pressure_xy[:4], [[r, 0], [0, r], [-r, 0], [0, -r]], atol=1e-12)  # 0 = rear
    s = obs.surface  # every node of every stencil is fluid, never inside the cylinder
    for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
        assert (g.kind[s.i0 + di, s.j0 + dj] != CellKind.SOLID).all()
    u = cfg.flow.units.u_lu
    rho = np.ones((g.nx, g.ny))
    np.testing.assert_allclose(obs.pressure(rho), 0.0, atol=1e-12)  # p = p_inf
    xx, _ = np.meshgrid(g.xs, g.ys, indexing="ij")
    eps = 1e-3
    # C_p = (p - p_inf) / (rho_0 U^2 / 2) with p = rho / 3: exact for a density linear in x
    np.testing.assert_allclose(obs.pressure(1.0 + eps * xx), 2 * eps * obs.pressure_xy[:, 0] / (3 * u**2), atol=1e-9)


def test_measurement_noise_has_the_configured_snr_and_is_seeded():
    from taichi_cfd.observation import MeasurementNoise, snr

    rng = np.random.default_rng(5)
    clean = np.sin(np.linspace(0, 40, 20000))[:, None, None] * rng.uniform(0.1, 1, (1, 3, 2))  # (N, P, 2)
    noise = MeasurementNoise(8.0, seed=11)
    noisy = np.stack([noise(c, 0, 0, k) for k, c in enumerate(clean)])
    np.testing.assert_allclose(snr(clean, noisy), 8.0, rtol=0.03)  # every channel, over 20000 samples
    assert abs(np.mean(noisy - clean)) < 5 * noise.sigma / np.sqrt(noisy.size)  # zero mean
    # the signal-relative SNR std(s) / std(n) of the same record, for reports
    np.testing.assert_allclose(snr(clean, noisy, reference=None), clean.std(0) / (noisy - clean).std(0))
    again = np.stack([MeasurementNoise(8.0, seed=11)(c, 0, 0, k) for k, c in enumerate(clean[:50])])
    assert np.array_equal(again, noisy[:50])  # same seed, same bits
    other = np.stack([MeasurementNoise(8.0, seed=12)(c, 0, 0, k) for k, c in enumerate(clean[:50])])
    assert not np.any(other == noisy[:50])
    assert not np.array_equal(noise.draw((3, 2), 1, 0, 0), noise.draw((3, 2), 0, 0, 0))  # streams differ
    assert np.array_equal(MeasurementNoise(0.0)(clean[0], 0, 1), clean[0]) and not MeasurementNoise(0).active
