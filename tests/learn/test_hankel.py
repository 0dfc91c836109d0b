"""DMD on time-delay coordinates (``learn.hankel``): the delay state, an exact delayed linear system
recovered, and the MPC planning on the delay state."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from learn.config import ConfigError, LearnConfig, ModelConfig, TrainConfig
from learn.data import EpisodeArrays, Normaliser, split_windows
from learn.evaluate import control_predict, predict
from learn.dynamics import LinearDynamics
from learn.hankel import HankelDMDModel, augmented, clip_growing, delay_states, refine, roll, runs
from learn.linear import clip_spectral_radius
from learn.registry import load_model
from learn.dmd import DMDModel

R, N = 3, 400


def _delayed_episode(seed=0, gain=1.0):
    """Frames (N, 2, 4, 8) = mean + sum_i a_i(t) phi_i with a delayed linear system of order 2 in a
    and u: a_{t+1} = M0 a_t + M1 a_{t-1} + gain (b0 u_t + b1 u_{t-1}), random inputs, orthonormal modes."""
    rng, fixed = np.random.default_rng(seed), np.random.default_rng(0)  # inputs and start; the system and modes
    rot = lambda w: np.array([[np.cos(w), -np.sin(w), 0], [np.sin(w), np.cos(w), 0], [0, 0, 1]])
    m0, m1 = rot(0.3) @ np.diag([1.0, 1.0, 0.5]), -0.5 * np.eye(R)  # a damped oscillator in a_t, a_{t-1}
    b0, b1 = np.array([0.5, -0.2, 0.3]), np.array([-0.3, 0.4, 0.1])
    modes = np.linalg.qr(fixed.normal(size=(64, R)))[0].T  # (R, 64) orthonormal
    u = rng.uniform(-1, 1, N)
    a = np.zeros((N, R))
    a[:2] = rng.normal(size=(2, R))
    for t in range(1, N - 1):
        a[t + 1] = m0 @ a[t] + m1 @ a[t - 1] + gain * (b0 * u[t] + b1 * u[t - 1])
    frames = (a @ modes).reshape(N, 2, 4, 8) + 1.0
    return EpisodeArrays(path=None, frames=frames.astype(np.float32), u=u.astype(np.float32), channels=["a", "b"],
                         content_hash="x")


def _fit(kind, delays, eps):
    tc = TrainConfig(window=33, stride=1, fractions=(0.8, 0.2, 0.0), ridge=1e-9)
    cfg = LearnConfig(model=ModelConfig(kind=kind, latent=R, delays=delays, max_radius=0.0), train=tc)
    split = split_windows([N], window=33, stride=1, fractions=tc.fractions)
    norm = Normaliser(np.zeros((2, 4, 8), np.float32) + 1.0, np.ones(2, np.float32))  # the frames as they are
    meta = {"observation": {"channels": ["a", "b"], "nx": 8, "ny": 4}, "data": {"hashes": ["x"]}}
    cls = {"hdmd": HankelDMDModel, "dmd": DMDModel}[kind]
    return cls, cfg, split, norm, meta


def test_the_delay_state_shifts_by_one_under_its_augmented_system():
    r, d = 4, 3
    g = torch.Generator().manual_seed(0)
    m, b = torch.randn(r, r * (d + 1) + d, generator=g, dtype=torch.float64), torch.randn(r, 1, generator=g, dtype=torch.float64)
    c, u = torch.randn(20, r, generator=g, dtype=torch.float64), torch.randn(20, generator=g, dtype=torch.float64)
    s = delay_states(c, u, d)  # (20 - d, n_s): s_t for t = d..19
    assert s.shape == (20 - d, r * (d + 1) + d)
    torch.testing.assert_close(s[0], torch.cat([c[3], c[2], c[1], c[0], u[2:3], u[1:2], u[0:1]]))
    a_s, b_s = augmented(m, b, r, d)
    nxt = s[:-1] @ a_s.T + u[d:-1, None] @ b_s.T  # s_{t+1} from s_t and u_t
    torch.testing.assert_close(nxt[:, r:], s[1:, r:])  # every block but the newest latent is a shift
    torch.testing.assert_close(nxt[:, :r], s[:-1] @ m.T + u[d:-1, None] @ b.T)


def test_an_exact_delayed_linear_system_is_recovered_where_one_step_dmd_is_not(tmp_path):
    eps = [_delayed_episode()]
    test = _delayed_episode(seed=1)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])
    err, models = {}, {}
    for kind, d in (("hdmd", 1), ("dmd", 0)):
        cls, cfg, split, norm, meta = _fit(kind, d, eps)
        model = models[kind] = cls.fit_new(cfg, eps, split, norm, meta, tmp_path / kind)[0]
        pred = predict(model, frames, u, history=16, steps=64)  # frames 0..63 of the sequence
        err[kind] = float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum())
    assert err["hdmd"] < 1e-3 < 0.1 < err["dmd"], err
    assert models["hdmd"].last_seen(16) == 1 and models["dmd"].last_seen(16) == 0  # their initial states' frames
    loaded = load_model(tmp_path / "hdmd")  # saved and loaded: the same predictions
    torch.testing.assert_close(predict(loaded, frames, u, 16, 64), predict(models['hdmd'], frames, u, 16, 64))
    view = control_predict(loaded, frames, u, history=16, horizon=16)  # from the newest frame's delay state
    assert float((view - frames[:, 16:33]).abs().max()) < 1e-3


def test_an_episode_listed_twice_weighs_its_runs_twice_with_its_frames_in_memory_once(tmp_path):
    """Two episodes of different systems (the input gain 1 and 2): the fit on [e0, e1, e1], e1 the same arrays
    twice (``load_episodes`` of a file listed twice), predicts as the fit on [e0, e1, a copy of e1] (the frames
    twice in the POD, whose subspace is the same: three exact modes), and not as the unweighted [e0, e1]: the
    weight moves the compromise towards e1's system."""
    import copy

    e0, e1 = _delayed_episode(seed=0), _delayed_episode(seed=1, gain=2.0)
    test = _delayed_episode(seed=2, gain=2.0)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])

    def fitted(eps, name):
        cls, cfg, _, norm, meta = _fit("hdmd", 1, eps)
        split = split_windows([N] * len(eps), window=33, stride=1, fractions=cfg.train.fractions)
        cfg = replace(cfg, train=replace(cfg.train, ridge=1.0))  # a compromise between the systems, not exact
        model = cls.fit_new(cfg, eps, split, norm, meta, tmp_path / name)[0]
        pred = predict(model, frames, u, history=16, steps=64)
        return float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum())

    same, copied, once = fitted([e0, e1, e1], "same"), fitted([e0, e1, copy.deepcopy(e1)], "copy"), fitted([e0, e1], "once")
    assert abs(same - copied) < 1e-4 * copied, (same, copied)
    assert same < once - 1e-3, (same, once)  # twice e1's weight: nearer e1's system, the test's


def _scaled(ep, factor):
    """The same linear system at ``factor`` times the amplitude: deviation and inputs scaled alike."""
    return EpisodeArrays(path=None, frames=(1.0 + factor * (ep.frames - 1.0)).astype(np.float32),
                         u=(factor * ep.u).astype(np.float32), channels=ep.channels, content_hash=ep.content_hash)


def test_the_relative_fit_weighs_small_deviations_as_much_as_large_ones(tmp_path):
    """train.relative: rows weighted by 1 / (|a_t|^2 + f^2 mean|a|^2). An exact system is recovered all the same;
    on two systems, one (input gain 1) in one episode at full amplitude and one (gain 2) in three at 1 % of it, the
    plain fit is the large deviations' system (their squared errors 10^4 times the others'), the relative fit counts
    the small ones by their three times as many transitions and predicts the small system better."""
    cls, cfg, split, norm, meta = _fit("hdmd", 1, None)
    rel = replace(cfg, train=replace(cfg.train, relative=0.01))
    test = _delayed_episode(seed=1)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])
    exact = cls.fit_new(rel, [_delayed_episode()], split, norm, meta, tmp_path / "exact")[0]
    pred = predict(exact, frames, u, history=16, steps=64)
    assert float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum()) < 1e-3
    data = [_delayed_episode(seed=0)] + [_scaled(_delayed_episode(seed=3 + j, gain=2.0), 0.01) for j in range(3)]
    test = _scaled(_delayed_episode(seed=2, gain=2.0), 0.01)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])
    split4 = split_windows([N] * 4, window=33, stride=1, fractions=cfg.train.fractions)
    err = {}
    for name, c in (("plain", cfg), ("relative", rel)):
        c = replace(c, train=replace(c.train, ridge=1e-6))
        model = cls.fit_new(c, data, split4, norm, meta, tmp_path / name)[0]
        pred = predict(model, frames, u, history=16, steps=64)
        err[name] = float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum())
    assert err["relative"] < 0.75 * err["plain"], err  # measured: 0.32 against 0.47
    for bad in (-0.1, float("nan"), 2e3):
        with pytest.raises(ConfigError, match="train.relative"):
            TrainConfig(relative=bad)


def test_a_closed_form_fit_uses_the_validation_frames_unless_it_selects_on_them(tmp_path):
    """DMD and the delay model select nothing on the validation frames: fit_new fits on train + val (the same
    matrices as ``fit`` on those frames, not on the training frames alone) and says so; the rollout
    refinement picks its iterate on them, so they stay out of its fit."""
    import dataclasses
    eps = [_delayed_episode(seed=3), _delayed_episode(seed=4, gain=2.0)]
    for kind, d in (("dmd", 0), ("hdmd", 1)):
        cls, cfg, _, norm, meta = _fit(kind, d, eps)
        split = split_windows([N] * 2, window=33, stride=1, fractions=cfg.train.fractions)
        cfg = replace(cfg, train=replace(cfg.train, ridge=1.0))
        model = cls.fit_new(cfg, eps, split, norm, meta, tmp_path / kind)[0]
        frames = {k: {(e, i + j) for e, i in split[k] for j in range(33)} for k in ("train", "val")}
        full = cls.fit(cfg, eps, sorted(frames["train"] | frames["val"]), norm, {**meta, **model.meta})
        train = cls.fit(cfg, eps, sorted(frames["train"]), norm, {**meta, **model.meta})
        key = "m" if kind == "hdmd" else "a"
        torch.testing.assert_close(getattr(model, key), getattr(full, key))
        assert (getattr(model, key) - getattr(train, key)).abs().max() > 1e-4
        assert model.meta["fit_frames"] == "train + val" and load_model(tmp_path / kind).meta["fit_frames"] == "train + val"
    cfg = LearnConfig(model=dataclasses.replace(cfg.model, rollout=8, rollout_iters=2), train=cfg.train)
    model = HankelDMDModel.fit_new(cfg, eps, split, norm, meta, tmp_path / "rollout")[0]
    assert model.meta["fit_frames"] == "train" and model.meta["rollout_fit"]["runs"] > 0


def test_the_refinement_s_rollout_is_the_augmented_system_s_and_its_runs_are_consecutive_frames():
    r, d, k = 3, 2, 6
    g = torch.Generator().manual_seed(1)
    mb = 0.3 * torch.randn(r, r * (d + 1) + d + 1, generator=g, dtype=torch.float64)
    c = torch.randn(5, d + 1 + k, r, generator=g, dtype=torch.float64)
    u = torch.randn(5, d + k, generator=g, dtype=torch.float64)
    a_s, b_s = augmented(mb[:, :-1], mb[:, -1:], r, d)
    s0 = delay_states(c[:, : d + 1], u[:, :d], d)[:, 0]  # the true delay state at a_t
    ref = LinearDynamics(a_s.expand(5, -1, -1), b_s, s0).rollout(u[:, d:], k + 1)[:, 1:, :r]  # a_{t+1} .. a_{t+k}
    torch.testing.assert_close(roll(mb, c, u, d), ref)
    ep = _delayed_episode()
    frames = [(0, i) for i in range(10)] + [(0, i) for i in range(20, 23)]  # a gap: no run crosses it
    cr, ur = runs(torch.arange(13.0)[:, None].double(), [ep], frames, d=1, k=2)
    assert cr.shape == (7, 4, 1) and ur.shape == (7, 3)  # runs of 4 frames in 0..9; none in the 3 frames 20..22
    torch.testing.assert_close(cr[0, :, 0], torch.tensor([0.0, 1, 2, 3], dtype=torch.float64))
    torch.testing.assert_close(ur[-1], torch.from_numpy(ep.u[6:9]).double())


def test_the_rollout_refinement_lowers_the_long_range_error_of_a_fit_to_noisy_frames(tmp_path):
    """Measurement noise biases the one-step least squares (errors in the regressors); fitting 32-step
    rollouts instead lowers the 64-step error on clean data, and the objective falls at every L-BFGS step."""
    import dataclasses
    clean = _delayed_episode()
    rng = np.random.default_rng(5)
    noise = 0.3 * rng.normal(size=clean.frames.shape)
    noisy = dataclasses.replace(clean, frames=(clean.frames + noise).astype(np.float32))
    test = _delayed_episode(seed=1)
    frames, u = torch.from_numpy(test.frames[None, 100:165]), torch.from_numpy(test.u[None, 100:165])
    err = {}
    for k in (0, 32):
        cls, cfg, split, norm, meta = _fit("hdmd", 1, [noisy])
        cfg = LearnConfig(model=dataclasses.replace(cfg.model, rollout=k, rollout_iters=8), train=cfg.train)
        model = cls.fit_new(cfg, [noisy], split, norm, meta, tmp_path / str(k))[0]
        pred = predict(model, frames, u, history=16, steps=64)
        err[k] = float((pred - frames[:, :64]).abs().sum() / (frames[:, :64] - 1.0).abs().sum())
    hist = model.meta["rollout_fit"]
    assert all(b <= a + 1e-12 for a, b in zip(hist["train"], hist["train"][1:])), hist["train"]
    assert 0 < hist["best_iter"] <= 8 and hist["runs"] > 200
    assert err[32] < 0.85 * err[0], err
    assert load_model(tmp_path / "32").meta["rollout_fit"]["best_iter"] == hist["best_iter"]


def test_the_delays_are_refused_out_of_range_and_the_model_needs_inputs(tmp_path):
    with pytest.raises(ConfigError, match="model.delays"):
        ModelConfig(kind="hdmd", delays=-1)
    with pytest.raises(ConfigError, match="model.rollout"):
        ModelConfig(kind="hdmd", rollout=-1)
    eps = [_delayed_episode()]
    cls, cfg, split, norm, meta = _fit("hdmd", 1, eps)
    cfg = LearnConfig(model=ModelConfig(kind="hdmd", latent=R, delays=1, forced=False), train=cfg.train)
    with pytest.raises(ValueError, match="model.forced = true"):
        cls.fit_new(cfg, eps, split, norm, meta, tmp_path / "u")


def test_mpc_plans_on_the_delay_state_and_its_prediction_is_the_model_s(tmp_path):
    from mpc.config import MPCConfig
    from mpc.controller import MPCPolicy
    from mpc.qp import prediction_matrices

    eps = [_delayed_episode()]
    cls, cfg, split, norm, meta = _fit("hdmd", 1, eps)
    model, _ = cls.fit_new(cfg, eps, split, norm, meta, tmp_path / "m")
    goal = np.ones((2, 4, 8), np.float32)  # the mean: latent 0
    mc = MPCConfig(horizon=8, history=6, r=1.0, scale="step")
    pol = MPCPolicy(model, goal, mc)
    assert pol.delayed and pol.c_goal.shape == (2 * R + 1,) and pol.q.shape == (7, 7) and pol.q[R:, R:].sum() == 0
    test = _delayed_episode(seed=2)
    with torch.no_grad():
        c = model.encode(torch.from_numpy(test.frames[5:12])).double()  # the buffer at a plan: 7 latents
    pol.latents, pol.inputs = c.numpy(), test.u[5:11].astype(np.float64)  # and the 6 inputs after all but the newest
    s, u_after = pol.states()
    assert s.shape == (6, 2 * R + 1) and len(u_after) == 5
    torch.testing.assert_close(torch.from_numpy(s[-1]), model.state(c, torch.from_numpy(pol.inputs)).double())
    np.testing.assert_array_equal(pol.newest(), s[-1])  # the plain MPC's start, built alone: the same bits
    f, g = prediction_matrices(model.a_s.double().numpy(), pol.b, 8)  # the QP's stacked states from s_k
    uu = np.linspace(-0.3, 0.3, 8)
    planned = (f @ s[-1] + g @ uu).reshape(8, -1)[:, :R]
    dyn = model.fit_dynamics(c[None, -2:].float(), torch.from_numpy(pol.inputs[-1:])[None].float())
    rolled = model.rollout(dyn, torch.from_numpy(np.concatenate([pol.inputs[-1:], uu]))[None].float(), 10)[0, 2:]
    np.testing.assert_allclose(planned, rolled.double().numpy(), atol=1e-4)
    a = pol.refit(pol.latents, pol.inputs)
    sol = pol.plan(a)  # the QP on the delay state solves within the bound
    assert sol.ok and np.abs(sol.u).max() <= mc.u_max + 1e-9
    from mpc.qp import condense
    h, g = condense(a, pol.b, s[-1], pol.c_goal, mc.horizon, pol.weight, pol.q, mc.rate, mc.track)
    kept, lin, off, dist = pol._qp_of[1]  # the global A's QP, built once and kept: condense's matrices to the bit
    np.testing.assert_array_equal(kept, h)
    np.testing.assert_array_equal(lin @ s[-1] + off, g)
    assert np.array_equal(pol.plan(a).u, sol.u) and pol._qp_of[0] is a
    # the global A was formed and its QP condensed at construction: the model's A_s, the same as a fit on the buffer
    assert pol.setup_ms > 0 and a is pol._fixed_a and np.array_equal(a, model.a_s.double().numpy())
    np.testing.assert_array_equal(pol._fit(pol.latents, pol.inputs), a)
    # offset-free (mpc.disturbance): the same kept matrices, g moved by D d, as condense with the estimate d
    from dataclasses import replace

    from mpc.controller import disturbance_estimate
    from mpc.qp import BoxQP

    off_free = MPCPolicy(model, goal, replace(mc, disturbance=True))
    off_free.latents, off_free.inputs = pol.latents + 0.05, pol.inputs  # shifted: the model is off by a constant
    s_d, u_d = off_free.states()
    d = disturbance_estimate(s_d, u_d, a, pol.b)
    assert np.abs(d).max() > 1e-3  # a real offset to correct
    h_d, g_d = condense(a, pol.b, s_d[-1], pol.c_goal, mc.horizon, pol.weight, pol.q, mc.rate, mc.track, d)
    planned = off_free.plan(a)
    np.testing.assert_array_equal(off_free._qp_of[1][0], h_d)
    np.testing.assert_allclose(lin @ s_d[-1] + off + dist @ d, g_d, rtol=1e-12, atol=1e-12 * np.abs(g_d).max())
    np.testing.assert_allclose(planned.u, BoxQP(mc.horizon, mc.u_max).solve(h_d, g_d).u, atol=1e-9)


def test_the_clip_scales_only_the_growing_eigenvalues_even_of_a_defective_delay_system():
    g = torch.Generator().manual_seed(3)
    a = torch.randn(6, 6, generator=g, dtype=torch.float64)
    torch.testing.assert_close(clip_growing(a, 1.0), clip_spectral_radius(a[None], 1.0)[0])  # V invertible: the same
    r, d = 3, 4
    m = torch.randn(r, r * (d + 1) + d, generator=g, dtype=torch.float64)
    a_s, _ = augmented(m, torch.zeros(r, 1, dtype=torch.float64), r, d)  # the input chain: a nilpotent Jordan block
    lam = torch.linalg.eigvals(a_s)
    assert lam.abs().max() > 1.0
    clipped = torch.linalg.eigvals(clip_growing(a_s, 1.0))
    assert clipped.abs().max() <= 1.0 + 1e-6
    keep = lam[lam.abs() <= 1.0]  # every eigenvalue inside the circle stays where it was
    assert all((clipped - k).abs().min() < 1e-5 for k in keep if k.abs() > 1e-3)
