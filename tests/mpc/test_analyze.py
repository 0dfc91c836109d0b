"""The analysis of MPC inputs on synthetic runs with a known law, the cross-spectrum, the exact
law of the condensed QP, and the delayed-sensor P-law."""

import numpy as np
import pytest

from mpc.analyze import centreline, cross_spectrum, find_law, local_maxima
from mpc.law import affine_law
from taichi_cfd.errors import ControlError
from mpc.qp import BoxQP, condense
from taichi_cfd.policy import Observation, PPolicy

XS = np.linspace(-2.0, 9.0, 56)  # grid columns [D]; the rear surface at 0.5 D


def _smooth_noise(rng, n, w, width=3):
    """(n, 1, w) independent smooth random signals in time, one per column."""
    z = rng.standard_normal((n + 2 * width, w))
    k = np.hanning(2 * width + 1)
    return np.stack([np.convolve(z[:, j], k, "valid") for j in range(w)], 1)[:n, None, :]


def test_find_law_recovers_the_point_gain_and_lag_of_a_known_law():
    rng = np.random.default_rng(0)
    n, lag, j0, gain = 400, 3, 30, 0.4
    v = _smooth_noise(rng, n, len(XS))
    u = np.zeros(n)
    u[lag:] = gain * v[: n - lag, 0, j0]  # u_k = K v_{k-3}(x0)
    fits, ties = find_law(u[lag:], v[lag:], XS, 6, np.ones(n - lag, bool))
    assert ties[0] == [lag, 0, j0] and len(ties) == 1
    assert fits["gain"][lag, 0, j0] == pytest.approx(gain, rel=1e-9)
    assert fits["score"][lag, 0, j0] == pytest.approx(1.0, abs=1e-12)


def test_the_fit_leaves_out_intervals_on_the_bound():
    rng = np.random.default_rng(1)
    n, j0 = 300, 20
    v = _smooth_noise(rng, n, len(XS))
    u = np.clip(0.4 * v[:, 0, j0], -0.5, 0.5)  # saturates often
    free = np.abs(u) < 0.5 * (1 - 1e-6)
    assert 0.2 < free.mean() < 0.9
    fits, ties = find_law(u, v, XS, 0, free)
    assert ties[0] == [0, 0, j0] and fits["gain"][0, 0, j0] == pytest.approx(0.4, rel=1e-9)


def test_a_pure_travelling_wave_gives_near_ties_not_one_point():
    t = np.arange(400) * 0.5
    k, omega = 2 * np.pi / 5.0, 2 * np.pi * 0.13  # wavelength 5 D, St 0.13
    v = np.sin(k * XS[None, :] - omega * t[:, None])[:, None, :]  # (N, 1, W)
    j0 = int(np.argmin(np.abs(XS - 2.14)))
    u = 0.4 * v[:, 0, j0]
    fits, ties = find_law(u, v, XS, 4, np.ones(len(t), bool))
    assert len(ties) >= 4  # every half wavelength, at every lag
    assert [0, 0, j0] in ties and ties[0] == [0, 0, j0]  # the smallest lag, then the best fit
    same_lag = [tt for tt in ties if tt[0] == 0]
    gains = [fits["gain"][tuple(tt)] for tt in same_lag]
    assert min(gains) < 0 < max(gains)  # half a wavelength apart: the opposite sign


def test_local_maxima_and_the_centreline_interpolation():
    s = np.array([[[0.0, 1.0, 0.0, 2.0, 1.0]]])
    assert local_maxima(s)[0, 0].tolist() == [False, True, False, True, False]
    ys = np.array([-0.3, -0.1, 0.1, 0.3])
    v = np.arange(4.0)[None, :, None] * np.ones((2, 4, 3))  # v = row index
    assert np.allclose(centreline(v, ys), 1.5)


def test_cross_spectrum_finds_the_frequency_gain_and_phase():
    dt, f = 0.5, 0.13
    t = np.arange(600) * dt
    v = np.sin(2 * np.pi * f * t)
    u = -0.09 * v  # a negative gain: 180 degrees
    sp = cross_spectrum(u, v, dt)
    assert sp["frequency"] == pytest.approx(f, abs=2e-3)
    assert sp["amplitude_ratio"] == pytest.approx(0.09, rel=1e-6)
    assert abs(abs(sp["phase_deg"]) - 180) < 1e-6
    late = 0.2 * np.sin(2 * np.pi * f * t - np.pi / 2)  # u lags v by a quarter period
    assert cross_spectrum(late, v, dt)["phase_deg"] == pytest.approx(-90, abs=1.0)


def test_the_affine_law_is_the_unconstrained_qp_solution():
    rng = np.random.default_rng(2)
    k, horizon, r = 5, 8, 0.3
    a = 0.9 * np.linalg.qr(rng.standard_normal((k, k)))[0]
    b, c0, goal = rng.standard_normal(k), rng.standard_normal(k), rng.standard_normal(k)
    gain, k0 = affine_law(a, b, goal, horizon, r)
    h, g = condense(a, b, c0, goal, horizon, r)
    sol = BoxQP(horizon, 1e3).solve(h, g)  # a bound far away: inactive
    assert sol.ok and sol.u[0] == pytest.approx(gain @ c0 + k0, rel=1e-8, abs=1e-10)
    q = np.diag(rng.uniform(0.5, 2.0, k))  # a state weight (mpc.scale = "field")
    gain, k0 = affine_law(a, b, goal, horizon, r, q)
    sol = BoxQP(horizon, 1e3).solve(*condense(a, b, c0, goal, horizon, r, q))
    assert sol.ok and sol.u[0] == pytest.approx(gain @ c0 + k0, rel=1e-8, abs=1e-10)
    d = 0.1 * rng.standard_normal(k)  # offset-free: a disturbance moves k_0 only
    gain_d, k0_d = affine_law(a, b, goal, horizon, r, q, d=d)
    sol = BoxQP(horizon, 1e3).solve(*condense(a, b, c0, goal, horizon, r, q, d=d))
    assert np.array_equal(gain_d, affine_law(a, b, goal, horizon, r, q)[0])
    assert sol.ok and sol.u[0] == pytest.approx(gain_d @ c0 + k0_d, rel=1e-8, abs=1e-10)
    gain, k0 = affine_law(a, b, goal, horizon, r, q, rate=0.5, track=0.2)  # with the unsteadiness cost
    sol = BoxQP(horizon, 1e3).solve(*condense(a, b, c0, goal, horizon, r, q, rate=0.5, track=0.2))
    assert sol.ok and sol.u[0] == pytest.approx(gain @ c0 + k0, rel=1e-8, abs=1e-10)


def test_the_decoder_metric_is_the_jacobian_gram_matrix():
    """decoder_metric(model, c) = J'J with J the autograd Jacobian of the normalised decoder."""
    import torch

    from learn.config import LearnConfig
    from learn.data import Normaliser
    from learn.koopman import KoopmanModel
    from mpc.controller import decoder_metric

    cfg = LearnConfig.from_dict({"model": {"widths": [4, 8], "latent": 6, "forced": True}})
    torch.manual_seed(0)
    norm = Normaliser(np.full((2, 1, 1), 1.0, np.float32), np.array([0.5, 2.0], np.float32))
    model = KoopmanModel.build(cfg, ["rho", "my"], (16, 16), {"channels": ["rho", "my"], "grid": [16, 16]}, norm)
    c = np.random.default_rng(3).standard_normal(6)
    model.net.eval()  # as decode runs it
    jac = torch.autograd.functional.jacobian(lambda z: model.net.decoder(z[None]).reshape(-1), torch.tensor(c).float())
    q = decoder_metric(model, c)
    assert q.shape == (6, 6) and np.allclose(q, q.T)
    assert np.allclose(q, (jac.T @ jac).double().numpy(), rtol=1e-2, atol=2e-3 * np.abs(q).max())  # fp32 differences
    # the wake's metric (mpc.metric_x_min): only the columns behind x = 1 of a grid over x in [-2, 6]
    from mpc.controller import wake_columns

    cols = wake_columns(-2.0, 6.0, 16, 1.0)
    assert cols.sum() == 10 and not cols[:6].any()  # x = -2 + 8 j / 15 >= 1 from j = 6
    jw = jac.reshape(2, 16, 16, 6)[:, :, cols].reshape(-1, 6)
    qw = decoder_metric(model, c, columns=cols)
    assert np.allclose(qw, (jw.T @ jw).double().numpy(), rtol=1e-2, atol=2e-3 * np.abs(qw).max())
    assert wake_columns(-2.0, 6.0, 16, -3.0) is None  # at or before the window: every column
    with pytest.raises(ControlError, match="beyond the observation window"):
        wake_columns(-2.0, 6.0, 16, 7.0)


def test_the_delayed_sensor_acts_on_v_lag_intervals_old_and_resumes():
    p = PPolicy(0, (2.14, 0.0), gain=0.5, u_max=0.42, lag=2)
    vs = [0.1, -0.2, 0.3, 0.05, -0.4]
    obs = [Observation(k, 0.5 * k, None, np.array([[1.0, v]]), 0.0, 0.0, None) for k, v in enumerate(vs)]
    us = [p.act(o)[0] for o in obs[:3]]
    assert us == [0.0, 0.0, pytest.approx(0.05)]  # u = 0 until the sensor has seen two intervals
    q = PPolicy(0, (2.14, 0.0), gain=0.5, u_max=0.42, lag=2)
    q.set_state(p.state())  # a resumed loop continues with the same delayed values
    assert [q.act(o)[0] for o in obs[3:]] == [p.act(o)[0] for o in obs[3:]] == [pytest.approx(-0.1), pytest.approx(0.15)]
    with pytest.raises(ValueError, match="lag"):
        PPolicy(0, (2.14, 0.0), 0.4, 0.42, substeps=4, lag=1)


def test_the_exact_law_is_built_on_the_mpcs_own_condensed_qp():
    """affine_law takes H, L, l from mpc.qp.qp_matrices (one construction): with Q = I and no rate
    term they are the module docstring's H = 2 (G'G + R I), L = 2 G'F, l = -2 G'(1 (x) c_goal)."""
    from mpc.qp import prediction_matrices, qp_matrices

    rng = np.random.default_rng(5)
    k, horizon, r = 4, 6, 0.7
    a = 0.8 * np.linalg.qr(rng.standard_normal((k, k)))[0]
    b, c0, goal = rng.standard_normal(k), rng.standard_normal(k), rng.standard_normal(k)
    f, g_mat = prediction_matrices(a, b, horizon)
    h, lin, off = qp_matrices(a, b, goal, horizon, r)
    assert np.allclose(h, 2 * (g_mat.T @ g_mat + r * np.eye(horizon)), rtol=1e-13, atol=1e-13)
    assert np.allclose(lin, 2 * g_mat.T @ f, rtol=1e-13, atol=1e-13)
    assert np.allclose(off, -2 * g_mat.T @ np.tile(goal, horizon), rtol=1e-13, atol=1e-13)
    h_mpc, g_mpc = condense(a, b, c0, goal, horizon, r)  # what the MPC hands the QP solver
    assert np.array_equal(h_mpc, h)
    gain, k0 = affine_law(a, b, goal, horizon, r)
    assert gain @ c0 + k0 == pytest.approx(-np.linalg.solve(h_mpc, g_mpc)[0], rel=1e-12, abs=1e-14)


def test_the_sensitivity_maps_channel_is_the_velocity_one_or_refused():
    from mpc.law import velocity_channel
    from taichi_cfd.datafile import DataFileError

    assert velocity_channel(["rho", "mx", "my"]) == 2  # v = my / rho: the map shows d u_0 / d my
    assert velocity_channel(["rho", "ux", "uy", "my"]) == 2  # uy itself first, as observation.velocity
    with pytest.raises(DataFileError, match="no y-velocity"):  # was: silently channel 0 (rho)
        velocity_channel(["rho", "mx", "p"])
