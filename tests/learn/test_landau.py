"""The delay model with mean-field terms (``model.landau``, ``learn.hankel``): an exact Stuart-Landau map
with a bilinear input recovered where the linear delay model is not, its linearisation against finite
differences, and MPC on the linearisation."""

import numpy as np
import pytest
import torch

from learn.config import ConfigError, LearnConfig, ModelConfig, TrainConfig
from learn.data import EpisodeArrays, Normaliser, split_windows
from learn.evaluate import control_predict, predict
from learn.hankel import HankelDMDModel, landau_features, landau_jacobian
from learn.registry import load_model

R, N = 2, 400


def _landau_episode(seed=0):
    """Frames (N, 2, 4, 8) = 1 + a_1 phi_1 + a_2 phi_2 with the shedding pair's map of order 1 in a and u,

        a_{t+1} = (1.05 - 0.05 rho^2 + 0.1 u_t) Rot(0.3) a_t - 0.1 a_{t-1} + b0 u_t + b1 u_{t-1},

    rho^2 = |a_t|^2 (a limit cycle near rho = 1 whose growth the input modulates), random inputs in
    [-0.5, 0.5], orthonormal modes: exactly the delay model with mean-field terms of q = 2 and d = 1."""
    rng, fixed = np.random.default_rng(seed), np.random.default_rng(0)
    rot = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    b0, b1 = np.array([0.2, -0.1]), np.array([-0.05, 0.1])
    modes = np.linalg.qr(fixed.normal(size=(64, R)))[0].T  # (R, 64)
    u = rng.uniform(-0.5, 0.5, N)
    a = np.zeros((N, R))
    a[:2] = rng.normal(size=(2, R))
    for t in range(1, N - 1):
        rho2 = a[t] @ a[t]
        a[t + 1] = (1.05 - 0.05 * rho2 + 0.1 * u[t]) * (rot @ a[t]) - 0.1 * a[t - 1] + b0 * u[t] + b1 * u[t - 1]
    frames = (a @ modes).reshape(N, 2, 4, 8) + 1.0
    return EpisodeArrays(path=None, frames=frames.astype(np.float32), u=u.astype(np.float32), channels=["a", "b"],
                         content_hash="x")


def _fitted(tmp_path, landau, delays=1, name="m"):
    eps = [_landau_episode()]
    tc = TrainConfig(window=33, stride=1, fractions=(0.8, 0.2, 0.0), ridge=1e-9)
    cfg = LearnConfig(model=ModelConfig(kind="hdmd", latent=R, delays=delays, landau=landau, max_radius=0.0), train=tc)
    split = split_windows([N], window=33, stride=1, fractions=tc.fractions)
    norm = Normaliser(np.zeros((2, 4, 8), np.float32) + 1.0, np.ones(2, np.float32))  # the frames as they are
    meta = {"observation": {"channels": ["a", "b"], "nx": 8, "ny": 4}, "data": {"hashes": ["x"]}}
    return HankelDMDModel.fit_new(cfg, eps, split, norm, meta, tmp_path / name)[0]


def test_an_exact_landau_map_is_recovered_where_the_linear_delay_model_is_not(tmp_path):
    test = _landau_episode(seed=1)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])
    err = {}
    for q in (2, 0):
        model = _fitted(tmp_path, q, name=f"q{q}")
        pred = predict(model, frames, u, history=16, steps=64)
        err[q] = float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum())
    assert err[2] < 1e-3 < 0.1 < err[0], err
    model = load_model(tmp_path / "q2")  # saved and loaded: W with it, the same predictions, no clip
    assert model.w.shape == (R, 5) and not model.linear_dynamics and not model.fixed_dynamics and model.max_radius == 0
    torch.testing.assert_close(predict(model, frames, u, 16, 64), predict(_fitted(tmp_path, 2, name="again"),
                                                                        frames, u, 16, 64))
    view = control_predict(model, frames, u, history=16, horizon=16)  # the map restarted at the newest frame
    assert float((view - frames[:, 16:33]).abs().max()) < 1e-3


def test_the_features_and_their_jacobian_against_finite_differences():
    g = torch.Generator().manual_seed(1)
    a, u, q, h = torch.randn(6, generator=g, dtype=torch.float64), 0.37, 4, 1e-6
    phi = landau_features(a, torch.tensor(u, dtype=torch.float64), q)
    rho2 = float(a[0] ** 2 + a[1] ** 2)
    torch.testing.assert_close(phi, torch.cat([torch.tensor([rho2]), rho2 * a[:q], u * a[:q]]).double())
    ja, ju = landau_jacobian(a, u, q)
    f = lambda aa, uu: landau_features(aa, torch.tensor(uu, dtype=torch.float64), q)
    num_a = torch.stack([(f(a + h * e, u) - f(a - h * e, u)) / (2 * h) for e in torch.eye(6, dtype=torch.float64)], 1)
    torch.testing.assert_close(ja, num_a, atol=1e-8, rtol=1e-7)
    torch.testing.assert_close(ju, (f(a, u + h) - f(a, u - h)) / (2 * h), atol=1e-8, rtol=1e-7)


def test_the_model_s_linearisation_is_its_step_s_jacobian(tmp_path):
    model = _fitted(tmp_path, 2, delays=2)
    rng = np.random.default_rng(3)
    s, u, h = rng.normal(size=3 * R + 2), 0.2, 1e-6
    a, b, nxt = model.linearise(s, u)
    step = lambda ss, uu: model.step(torch.from_numpy(ss)[None], torch.tensor([uu], dtype=torch.float64))[0].numpy()
    np.testing.assert_array_equal(nxt, step(s, u))
    num = np.stack([(step(s + h * e, u) - step(s - h * e, u)) / (2 * h) for e in np.eye(len(s))], 1)
    np.testing.assert_allclose(a, num, atol=1e-7)
    np.testing.assert_allclose(b, (step(s, u + h) - step(s, u - h)) / (2 * h), atol=1e-7)
    assert np.abs(a[:R, :R] - model.a_s.double().numpy()[:R, :R]).max() > 1e-2  # the terms move the Jacobian


def test_mpc_plans_on_the_linearisation_and_without_the_terms_it_is_the_linear_delay_model_s_qp(tmp_path):
    from dataclasses import replace

    from mpc.config import MPCConfig
    from mpc.controller import MPCPolicy
    from mpc.qp import condense

    model = _fitted(tmp_path, 2)
    goal = np.ones((2, 4, 8), np.float32)
    mc = MPCConfig(horizon=8, history=6, r=1.0, scale="step")
    pol = MPCPolicy(model, goal, mc)
    assert pol.nonlinear and pol.delayed and pol._fixed_a is None
    test = _landau_episode(seed=2)
    with torch.no_grad():
        c = model.encode(torch.from_numpy(test.frames[50:57])).double()
    pol.latents, pol.inputs = c.numpy(), test.u[50:56].astype(np.float64)
    sol = pol.plan(None)
    assert sol.ok and np.abs(sol.u).max() <= mc.u_max + 1e-9
    # the linearisation's one-step prediction at the last input is the map's own
    s0 = pol.newest()
    a, b, nxt = model.linearise(s0, pol.inputs[-1])
    h, g = pol.linearised()
    e = nxt - a @ s0 - b * pol.inputs[-1]
    np.testing.assert_allclose(a @ s0 + b * pol.inputs[-1] + e, nxt, atol=1e-12)
    h_ref, g_ref = condense(a, b, s0, pol.c_goal, mc.horizon, pol.weight, pol.q, mc.rate, mc.track, e)
    np.testing.assert_allclose(h, h_ref, rtol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-12 * np.abs(g_ref).max())
    # with W = 0 the map is the linear delay model: its linearisation is A_s, B_s and no offset
    model.w = torch.zeros_like(model.w)
    flat = MPCPolicy(model, goal, mc)
    flat.latents, flat.inputs = pol.latents, pol.inputs
    h0, g0 = flat.linearised()
    h_lin, g_lin = condense(model.a_s.double().numpy(), flat.b, s0, flat.c_goal, mc.horizon, flat.weight, flat.q,
                            mc.rate, mc.track)
    np.testing.assert_allclose(h0, h_lin, rtol=1e-6)
    np.testing.assert_allclose(g0, g_lin, rtol=1e-5, atol=1e-6 * np.abs(g_lin).max())
    off_free = MPCPolicy(model, goal, replace(mc, disturbance=True))  # runs on the same buffer
    off_free.latents, off_free.inputs = pol.latents, pol.inputs
    assert off_free.plan(None).ok


def test_the_terms_are_refused_out_of_range_and_beside_the_rollout_refinement():
    for q in (1, -1, 33):
        with pytest.raises(ConfigError, match="model.landau"):
            ModelConfig(kind="hdmd", latent=32, landau=q)
    with pytest.raises(ConfigError, match="model.landau and model.rollout"):
        ModelConfig(kind="hdmd", landau=4, rollout=8)
