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
