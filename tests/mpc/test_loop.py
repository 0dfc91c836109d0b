"""Closed loops on the tiny config: MPC with a tiny trained model, the P-law, resume, refusals."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from learn.registry import load_model
from mpc.config import NAMED_PROBES, MPCConfig
from mpc.controller import ControlError, MPCPolicy
from mpc.loop import MPCPart
from taichi_cfd.datafile import open_episode
from taichi_cfd.policy import Observation, PPolicy

runner = CliRunner()
TINY = ["--config", "configs/tiny.toml"]
TINY_LEARN = ["--set", "model.widths=[4, 8]", "--set", "model.latent=6", "--set", "train.window=9",
              "--set", "train.epochs=2", "--set", "train.batch=4", "--set", "train.group=2"]
MPC_SETS = ["--set", "mpc.horizon=6", "--set", "mpc.history=6", "--set", "sim.checkpoint_every=5"]


def _ok(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout.strip().splitlines()[-1]) if "--json" in args else r


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny chirp episode (start state and training data), a tiny model, a Re 45 goal."""
    d = tmp_path_factory.mktemp("loop")
    _ok(["sim", *TINY, "--out", str(d / "start.h5"), "--snapshots", "40", "--set", "sim.warmup_min=20",
         "--set", "sim.warmup_max=30", "--set", "forcing.kind='chirp'", "--set", "forcing.amplitude=0.5", "--quiet"])
    _ok(["train", *TINY, *TINY_LEARN, "--data", str(d / "start.h5"), "--out", str(d / "model"), "--quiet"])
    _ok(["sim", *TINY, "--steady", "--re", "45", "--out", str(d / "goal.h5"), "--set", "sim.steady_max=20", "--quiet"])
    return d


def test_refit_from_the_buffer_equals_fit_dynamics(tiny):
    model = load_model(tiny / "model")
    with open_episode(tiny / "goal.h5") as g:
        goal = g.snapshots[-1]
    cfg = MPCConfig(horizon=6, history=6)
    pol = MPCPolicy(model, goal, cfg)
    with open_episode(tiny / "start.h5") as ep:
        for k in range(10):
            pol.act(Observation(k, float(ep.t[k]), ep.snapshots[k], ep.probes[k], 0.0, 0.0, None))
        lat = model.encode(torch.from_numpy(ep.snapshots[3:10]))  # the 7 newest latents
    u = torch.from_numpy(pol.inputs[-6:]).float()[None]
    a = model.fit_dynamics(lat[None], u, ridge=cfg.ridge).a[0].double().numpy()
    assert np.allclose(pol.latents, lat.double().numpy(), atol=1e-6)
    assert np.allclose(pol.refit(pol.latents, pol.inputs[-6:]), a, atol=1e-5)
    # mpc.refit = window: ridge LS of (c_{t+1} - B u_t) on c_t over the buffer, whatever A the model has
    win = MPCPolicy(model, goal, MPCConfig(horizon=6, history=6, refit="window"))
    c, uu = pol.latents, pol.inputs[-6:]
    b = model.input_matrix().detach().double().numpy().reshape(-1)
    x, y = c[:-1].T, (c[1:] - np.outer(uu, b)).T  # (k, n)
    want = y @ x.T @ np.linalg.inv(x @ x.T + cfg.ridge * np.eye(len(b)))  # A = Y X' (X X' + lambda I)^-1
    assert np.allclose(win.refit(c, uu), want, atol=1e-4)
    # mpc.disturbance: d is the mean one-step residual of the model over the buffer
    from mpc.controller import disturbance_estimate

    a_model = pol.refit(c, uu)
    d = disturbance_estimate(c, uu, a_model, b)
    assert np.allclose(d, np.mean([c[j + 1] - a_model @ c[j] - b * uu[j] for j in range(6)], axis=0), atol=1e-12)


def test_the_dither_adds_a_bounded_draw_of_seed_and_interval_alone(tiny):
    """mpc.dither: u = clip(u_QP + e_k), e_k ~ U(-dither, dither) a function of (dither_seed, k) only, recorded in
    the delay state's inputs; the same seed gives the same inputs after a fresh start, another seed others."""
    from taichi_cfd.config import ConfigError

    model = load_model(tiny / "model")
    with open_episode(tiny / "goal.h5") as g:
        goal = g.snapshots[-1]

    def inputs(**kw):
        pol = MPCPolicy(model, goal, MPCConfig(horizon=6, history=6, **kw))
        with open_episode(tiny / "start.h5") as ep:
            us = [pol.act(Observation(k, float(ep.t[k]), ep.snapshots[k], ep.probes[k], 0.0, 0.0, None))[0]
                  for k in range(12)]
        assert np.allclose(pol.inputs, us[-6:])  # what was applied is what the plan's state holds
        return np.array(us)

    plain, a, b, c = inputs(), inputs(dither=0.05, dither_seed=1), inputs(dither=0.05, dither_seed=1), inputs(
        dither=0.05, dither_seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    e = a[:6] - plain[:6]  # the buffer fills with u = 0: the draws alone
    assert np.all(np.abs(e) <= 0.05) and np.abs(e).max() > 0.01
    assert np.allclose(e, [np.random.default_rng([1, k]).uniform(-0.05, 0.05) for k in range(6)])
    for bad in ({"dither": -0.1}, {"dither": 0.5}, {"dither_seed": -1}):
        with pytest.raises(ConfigError, match="mpc.dither"):
            MPCConfig(**bad)
    # mpc.terminal needs one global A: the tiny Deep Koopman model refits A every interval
    with pytest.raises(ControlError, match="mpc.terminal = true needs one global A"):
        MPCPolicy(model, goal, MPCConfig(horizon=6, history=6, terminal=True))


def test_the_folded_encoder_equals_the_model_s_encode_to_round_off(tiny, tmp_path):
    """The MPC encodes each frame with the network's encoder, each BatchNorm after a convolution folded in:
    the same latents as ``model.encode`` to fp32 round-off; DMD keeps its own (linear) encode."""
    from mpc.controller import frame_encoder

    model = load_model(tiny / "model")
    with open_episode(tiny / "start.h5") as ep:
        frames = ep.snapshots[:12]
    enc, folded = frame_encoder(model, frames[0])
    assert folded
    want = model.encode(torch.from_numpy(frames)).double().numpy()  # (12, k)
    got = np.stack([enc(f) for f in frames])
    assert np.abs(got - want).max() <= 1e-5 * (1 + np.abs(want).max())
    _ok(["train", *TINY, "--data", str(tiny / "start.h5"), "--out", str(tmp_path / "dmd"), "--model", "dmd",
         *TINY_LEARN, "--quiet"])
    dmd = load_model(tmp_path / "dmd")
    enc, folded = frame_encoder(dmd, frames[0])
    assert not folded and np.array_equal(enc(frames[3]), dmd.encode(torch.from_numpy(frames[3:4]))[0].double().numpy())


def test_mpc_cli_runs_writes_its_files_and_respects_the_bound(tiny):
    out = tiny / "mpc"
    d = _ok(["mpc", "--model", str(tiny / "model"), "--goal", str(tiny / "goal.h5"), "--start", str(tiny / "start.h5"),
             "--steps", "14", *TINY, *MPC_SETS, "--set", "mpc.u_max=0.3", "--out", str(out), "--json", "--quiet"])
    for key in ("lift_ratio", "residual_ratio", "max_abs_u", "controller_ms_per_step", "solver_ms_per_interval",
                "qp_failures", "steps", "model", "plugin", "out"):
        assert key in d
    assert d["steps"] == 14 and d["max_abs_u"] <= 0.3 + 1e-9
    with open_episode(out / "episode.h5") as ep:
        assert np.all(ep.u[:6] == 0)  # the buffer fills first
        assert set(ep.control) >= {"qp_ms", "controller_ms", "cost", "qp_ok"}
    header = (out / "mpc.csv").read_text().splitlines()[0].split(",")
    assert {"t", "u", "residual_x", "residual_y", "cd", "cl", "cost", "qp_ms"} <= set(header)
    assert (out / "mpc_residual.png").stat().st_size > 5000


def test_mpc_interrupted_then_resumed_equals_an_uninterrupted_run(tiny):
    from mpc.run import run_mpc
    from taichi_cfd.config import load_config

    cfg = load_config("configs/tiny.toml", ["sim.checkpoint_every=5"])
    mc = MPCConfig(horizon=6, history=6, steps=14)
    args = (cfg, mc, tiny / "model", tiny / "goal.h5", tiny / "start.h5")
    whole = run_mpc(*args, tiny / "whole", progress=False)
    # summary.json is the typed result, written once; P-law fields absent, the MPC's present
    assert json.loads((tiny / "whole" / "summary.json").read_text()) == json.loads(json.dumps(whole.to_dict()))
    assert isinstance(whole.controller, MPCPart) and "gain" not in whole.to_dict()
    assert whole.controller.qp_failures == 0 and whole.steps == 14

    def stop(k):
        if k == 11:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run_mpc(*args, tiny / "cut", progress=False, on_snapshot=stop)
    _ok(["mpc", "--model", str(tiny / "model"), "--goal", str(tiny / "goal.h5"), "--start", str(tiny / "start.h5"),
         "--steps", "14", *TINY, *MPC_SETS, "--out", str(tiny / "cut"), "--resume", "--quiet"])
    with open_episode(tiny / "whole" / "episode.h5") as a, open_episode(tiny / "cut" / "episode.h5") as b:
        assert a.attrs["content_hash"] == b.attrs["content_hash"]
        assert np.array_equal(a.u, b.u) and np.array_equal(a.snapshots[...], b.snapshots[...])
        assert np.array_equal(a.control["cost"], b.control["cost"])


def test_the_sensitivity_map_matches_finite_differences_through_the_encoder(tiny):
    from mpc.law import sensitivity

    model = load_model(tiny / "model")
    with open_episode(tiny / "start.h5") as ep:
        x = ep.snapshots[5:7].astype(np.float32)  # (2, C, H, W)
    rng = np.random.default_rng(0)
    k = rng.standard_normal((2, 6))
    grad = sensitivity(model, x, k)  # mean over the two snapshots of d(k' g(x)) / dx
    d = rng.standard_normal(x.shape[1:]) * x.std(axis=(0, 2, 3), keepdims=True)[0]  # a direction, channel-scaled
    xt, dt, kt = (torch.from_numpy(np.asarray(a, np.float32)) for a in (x, np.broadcast_to(d, x.shape), k))

    def f(y):  # mean over n of k_n' g(y_n)
        return (model.encode(y, grad=True) * kt).sum(1).mean()
    # forward mode (a Jacobian-vector product) against the map's reverse mode: the same derivative
    # by another route, exact where the encoder is piecewise linear (finite differences are not:
    # at the POD start most ReLUs of the network parts sit at their kink)
    _, jvp = torch.func.jvp(f, (xt,), (dt,))
    assert float(jvp) == pytest.approx(float((grad * d).sum()), rel=1e-4)
    eps = 1e-3  # and a finite difference that crosses few kinks, loosely
    with torch.inference_mode():
        fd = float((f(xt + eps * dt) - f(xt - eps * dt)) / (2 * eps))
    assert np.sign(fd) == np.sign(float(jvp))


def test_analyze_law_and_validate_on_a_tiny_mpc_run(tiny):
    out = tiny / "mpc_analysed"
    _ok(["mpc", "--model", str(tiny / "model"), "--goal", str(tiny / "goal.h5"), "--start", str(tiny / "start.h5"),
         "--steps", "16", *TINY, *MPC_SETS, "--out", str(out), "--quiet"])
    a = _ok(["mpc", "analyze", str(out), "--max-lag", "2", "--law", "--validate", *TINY, "--json", "--quiet"])
    assert a["region"] == "centreline" and a["y_over_d"] == 0.0 and a["lag"] in (0, 1, 2)
    assert a["near_ties"][0]["x_over_d"] == a["x_over_d"] and {"amplitude_ratio", "phase_deg"} <= set(a["spectrum"])
    law = a["law"]  # the exact law reproduces the inputs the QP chose where no bound was active
    assert law["free_intervals"] > 0 and law["max_abs_deviation"] < 1e-5
    assert (out / "mpc_law.png").stat().st_size > 5000 and (out / "law.npz").is_file()
    v = a["validation"]
    assert v["steps"] == 16 and v["lag"] == a["lag"] and v["gain"] == pytest.approx(a["gain"])
    assert {"lift_ratio", "residual_ratio", "u_mean", "cl_mean", "suppresses"} <= set(v) and "lift_ratio" in v["mpc"]
    assert json.loads((out / "analysis.json").read_text())["validation"] == v
    with open_episode(out / "validation" / "episode.h5") as ep:  # the delayed law, as derived
        k = [tuple(p) for p in ep.probe_xy.tolist()].index((a["x_over_d"], a["y_over_d"]))
        vk = ep.probes[:, k, 1]
        lag = a["lag"]
        np.testing.assert_allclose(ep.u[lag:], np.clip(a["gain"] * vk[: len(vk) - lag], -0.42, 0.42), atol=1e-9)
    p = _ok(["pcontrol", "--from-mpc", str(out), "--steps", "8", "--start", str(tiny / "start.h5"), *TINY,
             "--out", str(tiny / "from_mpc"), "--json", "--quiet"])
    assert p["lag"] == a["lag"] and p["gain"] == pytest.approx(a["gain"])


def test_vbf_and_unforced_models_are_refused(tiny):
    class Fake:  # what the DynamicsModel protocol says MPC reads
        name, linear_dynamics = "vbf", False

        def input_matrix(self):
            return None
    with pytest.raises(ControlError, match="linear"):
        MPCPolicy(Fake(), None, MPCConfig())
    Fake.name, Fake.linear_dynamics = "koopman", True
    with pytest.raises(ControlError, match="without inputs"):
        MPCPolicy(Fake(), None, MPCConfig())


def test_pcontrol_law_clips_and_keeps_the_sign():
    p = PPolicy(1, NAMED_PROBES["d*"], gain=0.4, u_max=0.42)
    probes = np.array([[1.0, 9.0], [1.0, 0.5], [1.0, 0.0]])
    u, info = p.act(Observation(0, 0.0, None, probes, 0.0, 0.0, None))
    assert u == pytest.approx(0.2) and info["v_probe"] == 0.5  # u = K v / U
    probes[1, 1] = -5.0
    assert p.act(Observation(0, 0.0, None, probes, 0.0, 0.0, None))[0] == -0.42  # clipped


def test_named_probes_are_measured_from_the_rear_surface():
    assert NAMED_PROBES["d*"] == (2.14, 0.02)  # the paper's code
    assert NAMED_PROBES["d*/2"][0] == pytest.approx(0.5 + 1.64 / 2)
    assert NAMED_PROBES["2d*"][0] == pytest.approx(0.5 + 2 * 1.64)


def test_pcontrol_cli_runs_and_refuses_bad_probes(tiny):
    d = _ok(["pcontrol", "--probe", "d*", "--gain", "0.4", "--steps", "12", "--start", str(tiny / "start.h5"), *TINY,
             "--out", str(tiny / "p"), "--json", "--quiet"])
    assert {"lift_ratio", "residual_ratio", "max_abs_u", "steps", "out", "probe_xy", "gain"} <= set(d)
    assert d["probe_xy"] == [2.14, 0.02] and d["max_abs_u"] <= 0.42
    with open_episode(tiny / "p" / "episode.h5") as ep:  # u_k = clip(0.4 v_k), v_k from the solver's own probe record
        k = [tuple(p) for p in ep.probe_xy.tolist()].index((2.14, 0.02))
        np.testing.assert_allclose(ep.control["v_probe"], ep.probes[:, k, 1], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(ep.u, np.clip(0.4 * ep.probes[:, k, 1], -0.42, 0.42), rtol=1e-6, atol=1e-9)
        assert np.abs(ep.probes[:, k, 1]).max() > 0.01  # a shedding wake: the law had something to act on
    # known answer for the analysis: the inputs are 0.4 v(d*), so at lag 0 it finds d* (to a grid spacing) and K
    a = _ok(["mpc", "analyze", str(tiny / "p"), "--max-lag", "0", "--json"])
    assert a["correlation"] > 0.99 and a["lag"] == 0
    assert abs(a["x_over_d"] - 2.14) < 0.2 and abs(a["y_over_d"]) < 0.15
    assert a["gain"] == pytest.approx(0.4, rel=0.1)
    for probe, phrase in (("0.1,0.1", "inside the cylinder"), ("20,0", "off the observation grid"),
                          ("abc", "X,Y")):
        r = runner.invoke(app, ["pcontrol", "--probe", probe, "--start", str(tiny / "start.h5"), *TINY,
                                "--out", str(tiny / "bad")])
        assert r.exit_code != 0 and phrase in r.output, r.output


def test_pcontrol_sweep_2x2_on_a_local_cluster_resumes_after_a_file_is_deleted(tiny):
    # one worker: a LocalCluster all the same, and one Taichi compile instead of two (the suite is CPU-bound)
    args = ["pcontrol", "sweep", "--x", "2,3", "--gain", "0,0.4", "--steps", "12", "--workers", "1",
            "--start", str(tiny / "start.h5"), *TINY, "--set", "solver.threads=1", "--out", str(tiny / "sweep"),
            "--json", "--quiet"]
    d = _ok(args)
    assert d["cases"] == 4 and np.array(d["lift_ratio"]).shape == (2, 2)
    assert (tiny / "sweep" / "sweep_map.png").stat().st_size > 5000
    lift = np.array(d["lift_ratio"])
    assert np.allclose(lift[:, 0], 1.0, atol=1e-6)  # K = 0 is the uncontrolled run
    (tiny / "sweep" / "cases" / "x3_K+0.4.h5").unlink()
    d2 = _ok(args)
    m = json.loads((tiny / "sweep" / "cases" / "manifest.json").read_text())
    assert m["episodes"]["x3_K+0.4"]["status"] == "done" and (tiny / "sweep" / "cases" / "x3_K+0.4.h5").exists()
    assert d2["lift_ratio"] == d["lift_ratio"]  # the re-run case gives the same bits


def test_goal_or_start_of_another_grid_is_refused_naming_the_field(tiny):
    other = tiny / "goal_nx32.h5"
    _ok(["sim", *TINY, "--steady", "--re", "45", "--out", str(other), "--set", "sim.steady_max=5",
         "--set", "observation.nx=32", "--quiet"])
    base = ["mpc", "--model", str(tiny / "model"), *TINY, "--steps", "8", "--out", str(tiny / "refused")]
    r = runner.invoke(app, [*base, "--goal", str(other), "--start", str(tiny / "start.h5")])
    assert r.exit_code == 1 and "grid_shape" in r.output and "goal" in r.output, r.output
    r = runner.invoke(app, [*base, "--goal", str(tiny / "goal.h5"), "--start", str(other)])
    assert r.exit_code == 1 and "grid_shape" in r.output and "start" in r.output, r.output
    r = runner.invoke(app, ["mpc", "--model", str(tiny / "model"), *TINY, "--goal", str(tiny / "goal.h5"),
                            "--start", str(tiny / "start.h5"), "--set", "mpc.plugin=hpipm"])
    assert r.exit_code == 2 and "stage-wise" in r.output


def test_two_runs_at_once_share_one_reference(tiny):
    """Two terminals, one output folder: the second waits on the reference's lock and reuses it."""
    import subprocess
    import sys

    runs = tiny / "together"
    cmds = [[sys.executable, "cli.py", "pcontrol", "--probe", probe, "--gain", "0.4", "--steps", "10",
             "--start", str(tiny / "start.h5"), *TINY, "--set", "solver.threads=1", "--out", str(runs / name),
             "--quiet", "--json"] for probe, name in (("d*", "a"), ("2d*", "b"))]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    refs = [json.loads(out.strip().splitlines()[-1])["reference"] for out, _ in outs]
    assert refs[0] == refs[1] and len(list((runs / "reference").glob("reference_*.h5"))) == 1


def test_phase_leads_span_half_a_period_in_whole_solver_steps():
    """j T / (2 N): the second half of the period is the mirror image of the first, no new start."""
    from pathlib import Path

    from mpc.spread import phase_leads
    from taichi_cfd.config import load_config

    cfg = load_config(Path("configs/tiny.toml"), [])
    dt = 1.0 / cfg.flow.units.steps_per_tc
    leads, t, source = phase_leads(cfg, Path("unused.h5"), 3, period=6.0)
    assert (t, source) == (6.0, "given") and leads[0] == 0.0
    assert leads == pytest.approx([0.0, 1.0, 2.0], abs=dt / 2)  # 0, T/6, T/3
    assert all(abs(x / dt - round(x / dt)) < 1e-6 for x in leads)
    assert phase_leads(cfg, Path("unused.h5"), 1, period=6.0)[0] == [0.0]


def test_held_out_leads_lie_between_the_reported_phases():
    """(2 j + 1) T / (4 N): the aggregation's rounds (``held_out``) start where no reported phase does."""
    from pathlib import Path

    from mpc.spread import held_out_lead, phase_leads
    from taichi_cfd.config import ConfigError, load_config

    cfg = load_config(Path("configs/tiny.toml"), [])
    dt = 1.0 / cfg.flow.units.steps_per_tc
    leads = phase_leads(cfg, Path("unused.h5"), 3, period=6.0)[0]
    held = [held_out_lead(cfg, Path("unused.h5"), 3, j, period=6.0) for j in range(3)]
    assert held == pytest.approx([0.5, 1.5, 2.5], abs=dt / 2)  # T/12, 3T/12, 5T/12
    assert all(min(abs(h - x) for x in leads) > 0.4 for h in held)  # none is a reported phase
    assert held_out_lead(cfg, Path("unused.h5"), 3, 3, period=6.0) == pytest.approx(3.5, abs=dt / 2)  # 7T/12
    with pytest.raises(ConfigError, match="held-out start 6"):
        held_out_lead(cfg, Path("unused.h5"), 3, 6, period=6.0)


def test_starts_2_runs_two_phases_each_against_its_own_reference(tiny):
    d = _ok(["pcontrol", "--probe", "d*", "--gain", "0.4", "--steps", "8", "--starts", "2", "--workers", "1",
             "--start", str(tiny / "start.h5"), *TINY, "--set", "solver.threads=1", "--out", str(tiny / "spread"),
             "--json", "--quiet"])
    assert d["starts"] == 2 and len(d["phases"]) == 2 and d["leads"][0] == 0.0 < d["leads"][1] < d["period"] / 2
    assert len(list((tiny / "spread" / "reference").glob("reference_*.h5"))) == 2  # one per phase
    for k in ("lift_ratio", "residual_ratio", "u_mean"):
        s = d["spread"][k]
        vals = [p[k] for p in d["phases"]]
        assert s["min"] == min(vals) <= s["median"] <= s["max"] == max(vals)
    with open_episode(tiny / "spread" / "phase_1" / "episode.h5") as a, \
            open_episode(tiny / "spread" / "phase_0" / "episode.h5") as b:
        assert not np.array_equal(a.snapshots[0], b.snapshots[0])  # another phase of the cycle
    assert json.loads((tiny / "spread" / "spread.json").read_text())["spread"] == d["spread"]
    figures = [sorted(p.name for p in (tiny / "spread" / f"phase_{j}").glob("*.png")) for j in (0, 1)]
    assert figures == [["pcontrol_lift.png", "pcontrol_residual.png", "pcontrol_snapshots.png"], []]  # the first's
    assert (tiny / "spread" / "spread_residuals.png").stat().st_size > 5000  # every phase's residuals
    r = runner.invoke(app, ["pcontrol", "--starts", "2", "--resume", "--start", str(tiny / "start.h5"), *TINY,
                            "--out", str(tiny / "spread")])
    assert r.exit_code == 2 and "--resume runs one phase" in r.output
