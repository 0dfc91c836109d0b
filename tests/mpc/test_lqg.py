"""The LQG baseline on a known linear system: Riccati solutions, stable closed-loop and filter poles, and the
policy (filter + clipped LQR) driving an unstable oscillator to its equilibrium from measurements alone."""

import numpy as np
import pytest

from mpc.config import LQGConfig
from mpc.lqg import LinearModel, LQGPolicy, design
from taichi_cfd.config import build_section
from taichi_cfd.config import ConfigError
from taichi_cfd.policy import Observation

# an unstable oscillator, as the shedding mode is at its onset: eigenvalues 1.05 exp(+-0.3 i)
RHO, OMEGA = 1.05, 0.3
A = RHO * np.array([[np.cos(OMEGA), -np.sin(OMEGA)], [np.sin(OMEGA), np.cos(OMEGA)]])
B = np.array([[0.0], [1.0]])
C = np.array([[1.0, 0.0]])  # one sensor on the first state
Q, R, W, V = np.eye(2), np.array([[0.5]]), 1e-3 * np.eye(2), np.array([[1e-2]])


def test_lqg_gains_solve_their_riccati_equations_and_stabilise():
    d = design(A, B, C, Q, R, W, V)
    assert max(abs(np.linalg.eigvals(A))) == pytest.approx(RHO)  # open loop: unstable
    assert max(abs(d.poles_control)) < 1 and max(abs(d.poles_filter)) < 1
    rs, rp = d.residuals(A, B, C, Q, R, W, V)
    assert rs < 1e-10 and rp < 1e-10
    # the separation principle: the LQG loop's poles are those of A - B K and A - L C together
    big = np.block([[A, -B @ d.k], [d.l @ C, A - B @ d.k - d.l @ C]])
    both = np.sort_complex(np.concatenate([d.poles_control, d.poles_filter]))
    assert np.allclose(np.sort_complex(np.linalg.eigvals(big)), both, atol=1e-9)


def _toy_model(c: np.ndarray) -> LinearModel:
    """The oscillator as a LinearModel whose 'snapshot' (1, 1, 2) is the state (field sensor: C = I) or whose one
    probe value reads its first entry (C = [1, 0])."""
    return LinearModel(A, B, c, W, 1e-2 * np.eye(len(c)), modes=np.eye(2), scale=np.ones(1),
                       base=np.zeros((1, 1, 2)), probe_base=np.zeros(1), energy=1.0)


@pytest.mark.parametrize("sensor", ["field", "probes"])
def test_the_policy_drives_the_unstable_oscillator_to_rest(sensor):
    m = _toy_model(np.eye(2) if sensor == "field" else C)
    lc = LQGConfig(modes=2, r=0.5, sensor=sensor, u_max=0.42)
    policy = LQGPolicy(m, design(A, B, m.c, Q, R, W, m.v), lc)
    rng = np.random.default_rng(0)
    x, us = np.array([0.3, -0.2]), []
    for k in range(200):
        noisy = x + 1e-3 * rng.standard_normal(2)
        obs = Observation(k, 0.1 * k, noisy.reshape(1, 1, 2), noisy[:1].reshape(1, 1), 0.0, 0.0, None)
        u, cols = policy.act(obs)
        assert abs(u) <= 0.42 and cols["controller_ms"] >= 0
        us.append(u)
        x = A @ x + B[:, 0] * u
    assert np.linalg.norm(x) < 1e-2  # at rest, up to the sensor noise
    without = np.linalg.matrix_power(A, 200) @ np.array([0.3, -0.2])
    assert np.linalg.norm(without) > 1e3  # uncontrolled it grows by 1.05^200


def test_the_policy_state_resumes_bit_for_bit():
    m, lc = _toy_model(np.eye(2)), LQGConfig(modes=2)
    p = LQGPolicy(m, design(A, B, m.c, Q, R, W, m.v), lc)
    p.act(Observation(0, 0.0, np.array([[[0.1, 0.2]]]), np.zeros((1, 1)), 0.0, 0.0, None))
    q = LQGPolicy(m, design(A, B, m.c, Q, R, W, m.v), lc)
    q.set_state(p.state())
    obs = Observation(1, 0.1, np.array([[[0.05, 0.1]]]), np.zeros((1, 1)), 0.0, 0.0, None)
    assert p.act(obs)[0] == q.act(obs)[0]


@pytest.mark.parametrize("bad, match", [({"modes": 0}, "lqg.modes"), ({"modes": True}, "lqg.modes"),
                                        ({"r": -1.0}, "lqg.r"), ({"sensor": "lidar"}, "lqg.sensor"),
                                        ({"u_max": float("nan")}, "lqg.u_max"), ({"steps": 0}, "lqg.steps")])
def test_lqg_config_refuses_bad_values(bad, match):
    with pytest.raises(ConfigError, match=match):
        LQGConfig(**bad)
    with pytest.raises(ConfigError, match="unknown|lqg"):
        build_section(LQGConfig, {"gain": 1}, "lqg")


@pytest.mark.slow
def test_near_base_episodes_start_at_the_base_flow_and_the_lqg_loop_reports_drag(tmp_path):
    """The tiny config through the CLI: the SFD base flow, an identification episode from it (small chirp), the LQG
    identified on it in closed loop from a developed start, with the drag share against the base flow."""
    import json

    from typer.testing import CliRunner

    from cli import app
    from taichi_cfd.datafile import DataFileError, open_episode
    from taichi_cfd.episode import near_base

    import koop

    runner, tiny = CliRunner(), ["--config", "configs/tiny.toml"]
    base, near, start = tmp_path / "base.h5", tmp_path / "near.h5", tmp_path / "start.h5"
    for args in (["sim", "--base-flow", "--out", str(base)],
                 ["sim", "--near-base", str(base), "--snapshots", "40", "--out", str(near)],
                 ["sim", "--snapshots", "16", "--out", str(start)]):
        r = runner.invoke(app, [*args, *tiny, "--quiet"])
        assert r.exit_code == 0, r.output
    with open_episode(base) as b, open_episode(near) as e, open_episode(start) as s:
        xb = b.snapshots[-1]
        dev = np.abs(e.snapshots[:] - xb).max(axis=(1, 2, 3))  # (N,) the largest deviation from the base flow
        shedding = np.abs(s.snapshots[:] - xb).max()
        assert dev[0] < 1e-5 * np.abs(xb).max()  # it starts at the base flow
        assert dev.max() < 0.1 * shedding  # and stays near it, a tenth of the limit cycle's distance
        assert np.abs(e.u).max() == pytest.approx(0.02, rel=0.05) and e.attrs["kind"] != "base_flow"
    with pytest.raises(DataFileError, match="not a base flow"):
        near_base(koop.load_config("configs/tiny.toml").sim, start)
    r = runner.invoke(app, ["lqg", "--data", str(near), "--base", str(base), "--start", str(start), *tiny,
                            "--set", "lqg.modes=4", "--set", "lqg.steps=20", "--out", str(tmp_path / "lqg"),
                            "--quiet", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "lqg" / "summary.json").read_text())
    with open_episode(base) as b:
        assert s["cd_base"] == pytest.approx(float(b.cd[0]))
    share = (s["cd_mean_reference"] - s["cd_mean"]) / (s["cd_mean_reference"] - s["cd_base"])
    assert s["drag_share"] == pytest.approx(share) and 0 <= s["bound_fraction"] <= 1 and s["u2_mean"] >= 0
    assert s["spectral_radius_closed"] < 1 and s["verdict"]
