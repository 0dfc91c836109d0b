"""MPC from probes on a known system: the delay model recovers an ARX system exactly, its companion form predicts
what the system does, and the receding-horizon QP brings an unstable oscillator's output to its goal."""

import numpy as np
import pytest

from mpc.config import ProbeMPCConfig
from mpc.probe_mpc import ProbeMPCPolicy, companion, delay_rows, fit_arrays, measure
from taichi_cfd.config import ConfigError
from taichi_cfd.policy import Observation

RHO, OMEGA = 1.05, 0.3  # the shedding mode at its onset: unstable, oscillating
A = RHO * np.array([[np.cos(OMEGA), -np.sin(OMEGA)], [np.sin(OMEGA), np.cos(OMEGA)]])
B = np.array([0.0, 1.0])
C = np.array([1.0, 0.3])  # one "probe" sees a mix of both states


def simulate(x0, us):
    """y_t = C x_t (N,) of x_{t+1} = A x_t + B u_t."""
    x, ys = np.asarray(x0, float), []
    for u in us:
        ys.append(C @ x)
        x = A @ x + B * u
    return np.array(ys)


def test_the_delay_model_recovers_an_arx_system_and_predicts_it():
    rng = np.random.default_rng(0)
    us = [rng.uniform(-0.4, 0.4, 300) for _ in range(2)]
    ys = [simulate(rng.standard_normal(2), u)[:, None] for u in us]
    pc = ProbeMPCConfig(delays=2, ridge=1e-14)
    m = fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc)
    # a 2-state system's output obeys y_{t+1} = tr(A) y_t - det(A) y_{t-1} + C B u_t + (C A B - tr(A) C B) u_{t-1}
    tr, det = np.trace(A), np.linalg.det(A)
    want = [tr, -det, C @ B, C @ A @ B - tr * (C @ B)]
    assert np.allclose(m.theta[0, [0, 1, 3, 2]], want, atol=1e-8) and abs(m.theta[0, 4]) < 1e-8  # no offset
    assert m.one_step_error < 1e-8
    a, b, c = companion(m.theta, 1, 2)  # s = [y_t, y_{t-1}, u_{t-1}]
    u = rng.uniform(-0.4, 0.4, 40)
    y = simulate([0.3, -0.1], u)
    s = np.array([y[1], y[0], u[0]])
    for t in range(1, 39):  # the companion form follows the system step by step
        assert s[0] == pytest.approx(y[t], abs=1e-6)  # values of order 0.1 - 1
        s = a @ s + b * u[t] + c


def test_delay_rows_line_up_the_state_with_the_next_output():
    y = np.arange(10.0)[:, None] * 10  # y_t = 10 t
    u = np.arange(10.0)  # u_t = t
    x, t = delay_rows(y, u, 3)
    assert x.shape == (7, 3 + 2 + 2) and t[0, 0] == 30  # the first row: t = 2
    assert x[0].tolist() == [20, 10, 0, 1, 0, 2, 1]  # y_2 y_1 y_0, u_1 u_0, u_2, 1


@pytest.mark.parametrize("channel, shape", [("v", (3,)), ("uv", (6,))])
def test_measure_takes_v_or_both_components(channel, shape):
    probes = np.arange(6.0).reshape(3, 2)  # (u, v) at three probes
    y = measure(probes, channel)
    assert y.shape == shape and (channel == "uv" or y.tolist() == [1, 3, 5])


def test_the_probe_mpc_brings_an_unstable_oscillator_to_its_goal():
    rng = np.random.default_rng(1)
    us = [rng.uniform(-0.4, 0.4, 400)]
    ys = [simulate(rng.standard_normal(2), us[0])[:, None]]
    pc = ProbeMPCConfig(delays=2, horizon=15, r=1e-3, ridge=1e-12, u_max=0.42)
    policy = ProbeMPCPolicy(fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc), np.zeros(1), pc)
    x, out = np.array([0.5, -0.3]), []
    for k in range(150):
        obs = Observation(k, 0.5 * k, None, np.array([[0.0, C @ x]]), 0.0, 0.0, None)
        u, cols = policy.act(obs)
        assert abs(u) <= 0.42 + 1e-12 and cols["qp_ok"] == 1.0
        out.append(C @ x)
        x = A @ x + B * u
    assert abs(out[0]) > 0.3 and abs(out[-1]) < 1e-4 and np.abs(out[-20:]).max() < 1e-3  # from 0.41 to rest
    assert abs(np.linalg.matrix_power(A, 150) @ [0.5, -0.3] @ C) > 10  # uncontrolled it grows


def test_the_centred_fit_makes_the_base_values_a_fixed_point():
    """``probe_mpc.centre``: data of the oscillator about an equilibrium y_b = 0.7 (y = 0.7 + C x); the centred fit
    (no free offset) gives the model y_b -> y_b under u = 0 exactly, and predicts the data as well as the affine fit."""
    from mpc.probe_mpc import companion

    rng = np.random.default_rng(2)
    us = [rng.uniform(-0.4, 0.4, 300) for _ in range(2)]
    ys = [0.7 + simulate(rng.standard_normal(2), u)[:, None] for u in us]
    pc = ProbeMPCConfig(delays=2, ridge=1e-12)
    centred = fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc, y_base=np.array([0.7]))
    affine = fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc)
    a, b, c = companion(centred.theta, 1, 2)
    sb = np.array([0.7, 0.7, 0.0])  # y_t, y_{t-1}, u_{t-1}
    np.testing.assert_allclose(a @ sb + c, sb, atol=1e-9)  # the base values stay put under u = 0
    assert centred.one_step_error < 1e-6 and affine.one_step_error < 1e-6
    with pytest.raises(ConfigError, match="give --base"):
        from mpc.probe_mpc import run_probe_mpc
        from taichi_cfd.config import load_config

        run_probe_mpc(load_config("configs/tiny.toml"), ProbeMPCConfig(centre=True), ["x.h5"], "s.h5", "out")


@pytest.mark.parametrize("bad, match", [({"delays": 0}, "delays"), ({"r": 0.0}, "probe_mpc.r"),
                                        ({"channel": "p"}, "channel"), ({"plugin": "hpipm"}, "plugin"),
                                        ({"horizon": True}, "horizon")])
def test_probe_mpc_config_refuses_bad_values(bad, match):
    with pytest.raises(ConfigError, match=match):
        ProbeMPCConfig(**bad)


def test_koop_mpc_probes_runs_from_one_probe_on_the_tiny_config(tmp_path):
    """The CLI end to end: a start and a forced episode on the tiny config, the model fitted on the episode's probe
    at d*, MPC in closed loop seeing that probe only (the episode's probes are the loop's), every QP solved."""
    import json

    from typer.testing import CliRunner

    from cli import app
    from taichi_cfd.datafile import open_episode

    runner, tiny = CliRunner(), ["--config", "configs/tiny.toml", "--quiet"]
    start, data, out = tmp_path / "start.h5", tmp_path / "chirp.h5", tmp_path / "probes"
    for args in (["sim", "--snapshots", "16", "--out", str(start)],
                 ["sim", "--snapshots", "60", "--set", f"sim.initial={start}", "--set", "forcing.kind=chirp",
                  "--set", "forcing.amplitude=0.4", "--out", str(data)]):
        r = runner.invoke(app, [*args, *tiny])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["mpc", "probes", "--data", str(data), "--probe", "d*", "--start", str(start), *tiny,
                            "--set", "probe_mpc.steps=20", "--set", "probe_mpc.delays=4", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["probe_xy"] == [[2.14, 0.02]] and s["qp_failures"] == 0 and s["max_abs_u"] <= 0.42 + 1e-9
    assert 0 < s["one_step_error"] < 1 and s["controller_ms_per_step"] > 0 and s["verdict"]
    with open_episode(out / "episode.h5") as ep:
        assert ep.probe_xy.tolist() == [[2.14, 0.02]]  # the loop observed that probe alone
        assert np.all(ep.u[:3] == 0) and np.any(ep.u[3:] != 0)  # no input until the delay vector is full
    bad = runner.invoke(app, ["mpc", "probes", "--data", str(data), "--probe", "5,1", "--start", str(start), *tiny,
                              "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 1 and "records no probe at (5, 1) D" in bad.output
