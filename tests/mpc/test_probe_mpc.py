"""MPC from probes on a known system: the delay model recovers an ARX system exactly, its companion form predicts
what the system does, and the receding-horizon QP brings an unstable oscillator's output to its goal."""

import numpy as np
import pytest

from mpc.config import ProbeMPCConfig
from mpc.probe_mpc import ProbeMPCPolicy, companion, delay_rows, fit_arrays, kalman_gain, measure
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


def test_the_kalman_gain_of_a_scalar_model_is_the_riccati_root():
    """d = 1, m = 1: s = y, y_{t+1} = rho y_t + w, z = y + v: P solves P = rho^2 P sigma^2 / (P + sigma^2) + q,
    P^2 + (sigma^2 (1 - rho^2) - q) P - q sigma^2 = 0, and L = P / (P + sigma^2); the filter's pole is inside."""
    rho, q, sigma = 1.05, 0.01, 0.2
    gain, p = kalman_gain(np.array([[rho]]), 1, np.array([[q]]), sigma)
    b = sigma ** 2 * (1 - rho ** 2) - q
    root = (-b + np.sqrt(b * b + 4 * q * sigma ** 2)) / 2
    assert p[0, 0] == pytest.approx(root, rel=1e-9) and gain[0, 0] == pytest.approx(root / (root + sigma ** 2))
    assert abs(p[0, 0] - (rho ** 2 * p[0, 0] * sigma ** 2 / (p[0, 0] + sigma ** 2) + q)) < 1e-12  # the residual
    assert abs(rho * (1 - gain[0, 0])) < 1
    with pytest.raises(ValueError, match="sigma"):
        kalman_gain(np.array([[rho]]), 1, np.array([[q]]), 0.0)


def test_the_kalman_filter_lets_the_probe_mpc_hold_the_oscillator_through_noisy_probes():
    """The oscillator with process noise, its probe seen with measurement noise sigma = 0.1 (SNR 10 of a unit
    signal): on the raw noisy delay vector the MPC acts on the noise; on the filtered one (kalman_sigma = sigma)
    the output it leaves is smaller, and the filter's own estimate is nearer the truth than the measurements."""
    rng = np.random.default_rng(3)
    ys, us = [], []
    for _ in range(10):  # short episodes (the system is unstable) with process noise: the filter's q from the fit
        u, xs, x = rng.uniform(-0.4, 0.4, 60), [], rng.standard_normal(2)
        for uk in u:
            xs.append(x)
            x = A @ x + B * uk + 0.02 * rng.standard_normal(2)
        ys.append((np.array(xs) @ C)[:, None])
        us.append(u)

    def run(kalman_sigma):
        pc = ProbeMPCConfig(delays=3, horizon=15, r=0.1, ridge=1e-9, kalman_sigma=kalman_sigma)
        policy = ProbeMPCPolicy(fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc), np.zeros(1), pc)
        noise = np.random.default_rng(4)  # the same process and sensor noise for both
        x, out, est = np.array([0.5, -0.3]), [], []
        for k in range(300):
            z = C @ x + 0.1 * noise.standard_normal()
            u, _ = policy.act(Observation(k, 0.5 * k, None, np.array([[0.0, z]]), 0.0, 0.0, None))
            out.append(C @ x)
            est.append((policy.s_hat[0] if len(policy.s_hat) else z) - C @ x)
            x = A @ x + B * u + 0.02 * noise.standard_normal(2)
        return np.sqrt(np.mean(np.square(out[100:]))), np.sqrt(np.mean(np.square(est[100:])))

    (raw, _), (filtered, err) = run(0.0), run(0.1)
    assert filtered < 0.7 * raw and err < 0.07  # the measurements' error is 0.1


def test_the_probe_mpc_dither_is_a_bounded_draw_of_seed_and_interval_alone():
    """probe_mpc.dither: u = clip(u_QP + e_k), e_k ~ U(-dither, dither) a function of (dither_seed, k) only; the
    delay state holds the input applied; the same seed repeats, another seed differs."""
    rng = np.random.default_rng(1)
    us = [rng.uniform(-0.4, 0.4, 400)]
    ys = [simulate(rng.standard_normal(2), us[0])[:, None]]

    def inputs(**kw):
        pc = ProbeMPCConfig(delays=2, horizon=10, r=1e-3, ridge=1e-12, **kw)
        policy = ProbeMPCPolicy(fit_arrays(ys, us, np.array([[2.14, 0.02]]), pc), np.zeros(1), pc)
        out = []
        for k in range(30):  # the same measurements every time: the inputs differ by the dither alone
            out.append(policy.act(Observation(k, 0.5 * k, None, np.array([[0.0, 0.3 * np.cos(k)]]), 0.0, 0.0,
                                              None))[0])
            assert policy.us[0] == out[-1]  # the state's newest input is the one applied
        return np.array(out)

    plain, a, b, c = inputs(), inputs(dither=0.05, dither_seed=1), inputs(dither=0.05, dither_seed=1), inputs(
        dither=0.05, dither_seed=2)
    assert np.array_equal(a, b) and not np.allclose(a, c) and np.abs(a).max() <= 0.42
    assert 0 < np.abs(a[1:] - plain[1:]).max()  # the draws act (the states differ after the first)
    assert np.abs(a[0] - plain[0]) <= 0.05  # the first interval: the same state, only the draw between them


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
                                        ({"horizon": True}, "horizon"), ({"dither": -0.1}, "probe_mpc.dither"),
                                        ({"dither": 0.5}, "probe_mpc.dither"), ({"dither_seed": -1}, "dither_seed"),
                                        ({"kalman_sigma": -0.1}, "kalman_sigma"),
                                        ({"kalman_sigma": float("nan")}, "kalman_sigma")])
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
    from learn.placement import qr_sensors

    r = runner.invoke(app, ["mpc", "probes", "--data", str(data), "--qr", "2", "--start", str(start), *tiny, "--set",
                            "probe_mpc.steps=8", "--set", "probe_mpc.delays=2", "--out", str(tmp_path / "qr")])
    assert r.exit_code == 0, r.output  # the QR points are grid nodes: fitted from the snapshots, observed in the loop
    placed = json.loads((tmp_path / "qr" / "summary.json").read_text())["probe_xy"]
    np.testing.assert_allclose(placed, qr_sensors([data], r=2, channel="v", count=2), atol=1e-12)
    both = runner.invoke(app, ["mpc", "probes", "--data", str(data), "--qr", "2", "--probe", "d*", *tiny])
    assert both.exit_code == 2 and "--probe or --qr, not both" in both.output


def test_a_probe_on_the_observation_grid_is_read_from_the_snapshots(tmp_path):
    """Known answer: a tiny episode records a probe at a node of its observation grid; asked for that point in a
    file that did not record it, ``probe_series`` reads the snapshots there (v = my / rho) and gives the solver's
    probe read to 1e-3 of the velocity's range. A point off the grid, or inside the cylinder, is refused."""
    from dataclasses import replace

    from typer.testing import CliRunner

    from cli import app
    from mpc.probe_mpc import probe_series
    from taichi_cfd.datafile import DataFileError, open_episode

    node = (-2.0 + 30 * 11.0 / 63, -2.0 + 17 * 4.0 / 31)  # column 30, row 17 of the tiny config's 32 x 64 grid
    out = tmp_path / "node.h5"
    r = CliRunner().invoke(app, ["sim", "--config", "configs/tiny.toml", "--quiet", "--snapshots", "12", "--out",
                                 str(out), "--set", f"observation.probes=[[{node[0]!r}, {node[1]!r}], [2.14, 0.02]]",
                                 "--set", "forcing.kind=chirp", "--set", "forcing.amplitude=0.4"])
    assert r.exit_code == 0, r.output
    with open_episode(out) as ep:
        recorded = probe_series(ep, np.array([node]), out)[:, 0]  # (N, 2): the recorded column
        blind = replace(ep, probe_xy=ep.probe_xy[1:], probes=ep.probes[:, 1:])  # as if it had not recorded it
        from_grid = probe_series(blind, np.array([node]), out)[:, 0]
        assert np.array_equal(recorded, ep.probes[:, 0])
        span = np.ptp(recorded, axis=0).max()
        assert span > 1e-3 and np.abs(from_grid - recorded).max() < 1e-3 * max(span, 1.0)
        for bad, why in (((2.2, 0.03), "no node of the observation grid"), ((0.0, 0.0), "no node")):
            with pytest.raises(DataFileError, match=why):
                probe_series(blind, np.array([bad]), out)
