"""Known answers for the evaluation's per-kind tables, the MPC's view, the lift read-out and the limits."""

import numpy as np
import pytest
import torch

from learn.config import EvalConfig, LearnConfig, ModelConfig
from learn.data import EpisodeArrays, Normaliser
from learn.dmd import DMDModel
from learn.evaluate import evaluate, table_markdown
from learn.limits import GlobalA, global_a, oracles
from taichi_cfd.config import ConfigError

R = 4


def _system(seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((R, R)))
    return 0.97 * q, rng.standard_normal(R), rng.standard_normal((R, 2 * 6 * 8)), rng.standard_normal(2 * 6 * 8)


def _episode(kind, n, seed, system):
    """z_t = Phi^T a_t, a_{t+1} = A a_t + B u_t; C_L = w . z_t + 0.3 u_{t-1} exactly (a linear read-out)."""
    a, b, phi, w = system
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, n)
    coef = np.zeros((n, R))
    coef[0] = rng.standard_normal(R)
    for t in range(n - 1):
        coef[t + 1] = a @ coef[t] + b * u[t]
    z = coef @ phi
    cl = z @ w + 0.3 * np.r_[0.0, u[:-1]]
    return EpisodeArrays(f"{kind}.h5", z.reshape(n, 2, 6, 8).astype(np.float32), u.astype(np.float32), ["a", "b"],
                         f"h{seed}", signal=kind, cl=cl)


def _dmd(system):
    train = _episode("chirp", 120, 0, system)
    cfg = LearnConfig(model=ModelConfig(kind="dmd", latent=R, max_radius=0.0))
    norm = Normaliser(np.zeros(2, np.float32), np.ones(2, np.float32))
    m = DMDModel.fit(cfg, [train], [(0, i) for i in range(120)], norm, {"channels": ["a", "b"], "grid": [6, 8]})
    m.meta["data"] = {}
    return m, train


CFG = EvalConfig(sequences=12, history=4, horizons=(8, 16), table_steps=(4, 8), control_horizon=8)


def test_per_kind_tables_mpc_view_and_lift_readout_on_an_exact_linear_system():
    system = _system()
    m, _ = _dmd(system)
    test = [_episode("steps", 60, 1, system), _episode("feedback", 60, 2, system)]
    r = evaluate({"dmd": m}, test, CFG, oracles=oracles("dmd", m, ridge=0.0))
    # an exact model predicts exactly, in the paper's protocol and in the MPC's view
    assert r.summary["dmd"]["16"]["fluct_err_mean"] < 1e-3
    assert r.control_protocol["lift_readout_r2"] > 0.999999
    assert r.control["dmd"]["lift_err_mean"] < 1e-3
    # the references do not: the newest frame held, the mean field
    assert r.control["persistence"]["lift_err_mean"] > 0.1 and r.control["mean_field"]["lift_err_mean"] > 0.1
    # oracles: the reconstruction of a rank-R field in R POD modes and the hindsight A are exact too
    assert r.summary["dmd:recon"]["16"]["fluct_err_mean"] < 1e-3
    assert r.summary["dmd:hindsight"]["16"]["fluct_err_mean"] < 1e-3
    # per kind: the sequences split by the episode's signal, each kind's numbers are its rows' means
    assert set(r.by_kind) == {"steps", "feedback"} and r.kinds.count("steps") == r.by_kind["steps"]["sequences"]
    assert sum(k["sequences"] for k in r.by_kind.values()) == r.sequences
    rows = np.array([k == "steps" for k in r.kinds])
    want = r.errors["persistence"]["fluct"][rows].mean(0)[1:9].mean()
    assert r.by_kind["steps"]["summary"]["persistence"]["8"]["fluct_err_mean"] == pytest.approx(want)
    want = np.nanmean(r.control_errors["persistence"]["lift"][rows])
    assert r.by_kind["steps"]["control"]["persistence"]["lift_err_mean"] == pytest.approx(want)
    md = table_markdown(r)
    assert "## steps" in md and "## feedback" in md and "MPC's view" in md and "dmd off" in md


def test_global_a_recovers_the_system_and_predicts_like_dmd():
    system = _system(5)
    m, train = _dmd(system)
    a = global_a(m, [train], ridge=0.0)
    torch.testing.assert_close(a, m.a, atol=1e-4, rtol=1e-4)
    g = GlobalA(m, a)
    test = [_episode("steps", 60, 1, system)]
    r = evaluate({"dmd": m, "dmd+globalA": g}, test, CFG)
    assert r.summary["dmd+globalA"]["16"]["fluct_err_mean"] < 1e-3
    assert r.control["dmd+globalA"]["lift_err_mean"] < 1e-3


def test_max_radius_is_an_argument_of_the_evaluation_not_a_change_to_the_models():
    system = _system(5)
    m, train = _dmd(system)  # fitted with model.max_radius = 0 (A as fitted)
    g = GlobalA(m, global_a(m, [train], ridge=0.0))
    test = [_episode("steps", 60, 1, system)]
    exact = evaluate({"dmd": m, "dmd+globalA": g}, test, CFG, oracles=oracles("dmd", m, ridge=0.0))
    clipped = evaluate({"dmd": m, "dmd+globalA": g}, test, CFG, oracles=oracles("dmd", m, ridge=0.0, max_radius=0.5),
                       max_radius=0.5)
    assert m.max_radius == 0.0 and g.max_radius == 0.0  # the models are as they were
    assert exact.max_radius == {"dmd": 0.0, "dmd+globalA": 0.0} and clipped.max_radius == {"dmd": 0.5, "dmd+globalA": 0.5}
    for name in ("dmd", "dmd+globalA", "dmd:hindsight"):  # every linear predictor clips: its error grows
        assert clipped.summary[name]["16"]["fluct_err_mean"] > 10 * exact.summary[name]["16"]["fluct_err_mean"] + 1e-2
    np.testing.assert_array_equal(clipped.errors["dmd:recon"]["fluct"], exact.errors["dmd:recon"]["fluct"])  # no A
    # the same numbers as a model whose own clip is 0.5
    m.max_radius = g.max_radius = 0.5
    own = evaluate({"dmd": m, "dmd+globalA": g}, test, CFG, oracles=oracles("dmd", m, ridge=0.0))
    for name in ("dmd", "dmd+globalA", "dmd:hindsight"):
        np.testing.assert_array_equal(own.errors[name]["fluct"], clipped.errors[name]["fluct"])
    with pytest.raises(ConfigError, match="finite number >= 0"):
        evaluate({"dmd": m}, test, CFG, max_radius=float("nan"))
