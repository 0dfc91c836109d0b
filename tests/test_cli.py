"""Tiny-budget smoke runs of the command line through Typer's CliRunner."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from tests.helpers import TINY_DEMO, TINY_SETS
from koop.config import load
from koop.demo import comparable, differences
from taichi_cfd.datafile import open_episode
from taichi_cfd.episode import resume_or_restart
from taichi_cfd.runtime import init_taichi
from taichi_cfd.validate import dfg1

TINY = str(Path(__file__).resolve().parents[1] / "configs" / "tiny.toml")

runner = CliRunner()


def _last_json(output: str) -> dict:
    return json.loads(output.strip().splitlines()[-1])


def test_help_lists_the_commands():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for cmd in ("validate", "bench", "demo"):
        assert cmd in r.output


def test_bad_config_is_refused_with_exit_code_2():
    r = runner.invoke(app, ["bench", "solver", "--config", "configs/tiny.toml", "--set", "flow.re=5000"])
    assert r.exit_code == 2
    assert "unstable" in r.output


BENCH = ["bench", "solver", "--config", "configs/tiny.toml", "--steps", "4", "--numpy-steps", "1", "--repeats", "1",
         "--threads", "1", "--threads", "2", "--scale", "1", "--json"]


def test_bench_solver_json():
    r = runner.invoke(app, BENCH)
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert {"grids", "threads", "scales", "bytes_per_update", "numba", "precision", "lanes"} <= set(d)
    g = d["grids"][0]
    assert g["cells"] == 131 * 80 and g["grid"] == [131, 80]
    for t in ("1", "2"):
        row = g["threads"][t]
        assert min(row["taichi"], row["taichi_reference"], row["numpy"], row["copy_gbs"]) > 0
        assert (row["numba"] > 0) == (d["numba"] == "ok")
        assert {f"taichi_vs_reference_{t}t", f"bandwidth_fraction_{t}t"} <= set(g["ratios"])
    assert g["ratios"]["scaling_taichi"] > 0
    assert d["bytes_per_update"] == 72  # fp32: read and write 9 populations


def test_bench_solver_without_numba_says_so(monkeypatch):
    import koop.benchmarks.solver as bench

    monkeypatch.setattr(bench, "numba_available", lambda: "numba is not installed (test)")
    r = runner.invoke(app, [*BENCH[:-7], "--threads", "1", "--scale", "1", "--no-reference", "--json"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert d["numba"] == "numba is not installed (test)"
    assert d["grids"][0]["threads"]["1"]["numba"] is None and "taichi_reference" not in d["grids"][0]["threads"]["1"]
    assert "skipped" in r.output


def test_bench_campaign_times_real_campaigns():
    r = runner.invoke(app, ["bench", "campaign", "--config", "configs/tiny.toml", "--episodes", "2", "--snapshots", "2",
                            "--set", "sim.warmup_min=2", "--set", "sim.warmup_max=2", "--json"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert d["episodes"] == 2 and min(d["one_episode_s"], d["serial_s"], d["parallel_s"]) > 0
    assert d["speedup_parallel"] == pytest.approx(2 * d["one_episode_s"] / d["parallel_s"])
    r = runner.invoke(app, ["bench", "campaign", "--config", "configs/tiny.toml", "--episodes", "0"])
    assert r.exit_code == 2 and "Invalid value for '--episodes'" in r.output


def test_validate_dfg1_json_and_figure(tmp_path):
    r = runner.invoke(app, ["validate", "dfg1", "--cells-per-d", "10", "--out", str(tmp_path), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert d["case"] == "dfg1" and d["cells_per_d"] == 10
    assert {"cd", "cl", "dp", "wall_s"} <= set(d)
    assert 5.0 < d["cd"] < 6.5  # coarse, but the right answer is near 5.58
    assert (tmp_path / "dfg1.png").stat().st_size > 10_000


TINY_LEARN = ["--set", "model.widths=[4, 8]", "--set", "model.latent=6", "--set", "train.window=9",
              "--set", "train.epochs=2", "--set", "train.batch=4", "--set", "train.group=2",
              "--set", "eval.history=4", "--set", "eval.horizons=[8]", "--set", "eval.sequences=3"]


def test_demo_on_the_study_s_re50_folder_finds_every_stage_done_and_gives_its_numbers(tiny_study):
    """``koop demo`` with the study's options on its re50 folder: every stage (run inside the study by
    ``run_demo``) skipped, the same numbers; then the demo's outputs, checked on what the study wrote."""
    _, study, _ = tiny_study
    out = study / "re50"
    summary = json.loads((out / "summary.json").read_text())  # as the study's demo wrote it
    args = ["demo", "--config", "configs/tiny.toml", "--out", str(out), *TINY_DEMO, *TINY_SETS, "--json", "--quiet"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert all(w == 0.0 for k, w in d["wall_s"].items() if k not in ("total", "all_stages")), d["wall_s"]
    rewritten = json.loads((out / "summary.json").read_text())
    assert differences(comparable(rewritten), comparable(summary)) == []  # the same numbers
    assert {"solver", "validation", "prediction", "mpc", "mpc_dmd", "analysis", "pcontrol", "pcontrol_mpc_law",
            "answer", "budget_cut", "machine", "wall_s"} <= set(d)
    assert set(d["prediction"]) == {f"{m}_{k}" for m in ("koopman", "dmd", "takeishi", "vbf", "mean_field",
                                                          "persistence") for k in ("unforced", "forced")} | {"hdmd_forced", "hdmd_mf_forced"}
    e = d["prediction"]["koopman_forced"]["8"]
    assert set(e) >= {"rel_err_mean", "rel_err_max", "fluct_err_mean", "fluct_err_max", "fluct_err_ci90", "independent"}
    assert e["fluct_err_ci90"][0] <= e["fluct_err_mean"] <= e["fluct_err_ci90"][1]
    assert d["prediction"]["koopman_unforced"]["8"]["independent"] == 2  # --windows 2: two frame-disjoint windows
    assert d["prediction"]["koopman_forced"]["8"]["independent"] == 2  # one in each of the two forced episodes
    assert d["budget_cut"] is False and all(b["stopped_by"] in ("epochs", "updates", "plateau", "closed form")
                                            for b in d["budget"].values())
    assert d["budget"]["forced_vbf"]["stopped_by"] in ("updates", "plateau") and d["training"]["unforced"]["epochs"] <= 2
    t = d["training"]  # every network of a set trained as many optimizer updates as Deep Koopman on it
    for name in ("unforced", "forced"):
        assert t[name]["updates"] > 0 and t[f"{name}_dmd"]["updates"] == 0  # DMD: closed form
        for kind in ("takeishi", "vbf"):
            assert t[f"{name}_{kind}"]["updates"] == t[name]["updates"] or t[f"{name}_{kind}"]["stopped_by"] == "plateau"
    assert set(d["pcontrol"]) == {"d*", "d*/2", "2d*"} and d["mpc"]["max_abs_u"] <= 0.42 + 1e-9
    assert {"u_mean", "abs_u_mean", "cl_mean"} <= set(d["mpc"]) and len(d["answer"]) == 5
    assert {"d_star_behind_rear", "x_over_d", "gain", "correlation", "lag", "law", "validation"} <= set(d["analysis"])
    assert d["starts"] == 2 and set(d["spreads"]) == {"mpc", "mpc_dmd", "pcontrol_d*"}
    lr = d["spreads"]["mpc"]["lift_ratio"]
    assert lr["min"] <= d["mpc"]["lift_ratio"] <= lr["max"] and d["leads"][0] == 0.0 < d["leads"][1]
    assert len(summary["data"]["campaign"]) == 2 and len(summary["data"]["campaign_test"]) == 3  # unforced, steps, feedback
    for name in ("dfg1.png", "unforced_channels.png", "model_forced/loss.png", "eval_forced/error_8.png",
                 "mpc/mpc_lift.png", "mpc_dmd/mpc_residual.png", "pcontrol_residuals.png", "report.md", "report.html"):
        assert (out / name).stat().st_size > 1000, name
    report = (out / "report.md").read_text()
    assert report.index("## The answer") < report.index("mpc/mpc_lift.png") < report.index("## Solver")
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html  # opens offline
    assert 'src="unforced_vorticity.gif"' in html and (out / "report.html").stat().st_size < 5e6  # GIFs beside it
    assert d["answer"][:4] == summary["answer"][:4]  # the fifth line is the wall time


def test_the_demo_s_solver_thread_stages_give_the_same_bits_on_one_thread(tiny_study_process, tmp_path):
    """Every closed loop, campaign episode and goal already runs on one solver thread (mpc.spread.loop_task,
    demo.steady_task); the stages that run at solver.threads (2 here) are the developed state and the DFG
    check. Each gives the same numbers with one thread, to the bit (each node's update is independent of the
    others and the forces are summed in a fixed order); the later stages take those files as they are.
    The one-thread runs come first, while the study is still running; then its files."""
    init_taichi("cpu", threads=1, precision="fp32")
    sets = [x for i, x in enumerate(TINY_SETS) if i and TINY_SETS[i - 1] == "--set"]
    sim = replace(load(TINY, sets).sim, forcing=replace(load(TINY, sets).sim.forcing, kind="none"))
    resume_or_restart(replace(sim, solver=replace(sim.solver, threads=1)), tmp_path / "unforced.h5", progress=False)
    dfg = dfg1(10, 0.05, t_max=150.0, tol=5e-4, progress=False)
    _, study, _ = tiny_study_process.result()
    summary = json.loads((study / "re50" / "summary.json").read_text())
    with open_episode(study / "re50" / "unforced.h5") as two, open_episode(tmp_path / "unforced.h5") as one:
        assert one.attrs["content_hash"] == two.attrs["content_hash"]
        assert np.array_equal(one.final_state(), two.final_state())
    assert (dfg["cd"], dfg["cl"]) == (summary["validation"]["cd"], summary["validation"]["cl"])


def test_demo_stage_reruns_when_a_source_file_it_runs_changes(tmp_path):
    from koop.demo import Stages

    root = tmp_path / "src"
    for pkg in ("taichi_cfd", "learn", "mpc"):
        (root / pkg).mkdir(parents=True)
        (root / pkg / "a.py").write_text("x = 1\n")
    (root / "koop").mkdir()
    (root / "koop" / "demo.py").write_text("")
    calls = []
    def run(st, name, code):
        return st.run(name, {}, [], [], lambda: calls.append(name) or {}, code=code)
    st = Stages(tmp_path, log=lambda m: None, root=root)
    run(st, "sim", "sim"), run(st, "train", "learn")
    (root / "learn" / "a.py").write_text("x = 2\n")  # a learning file changes
    st = Stages(tmp_path, log=lambda m: None, root=root)
    run(st, "sim", "sim"), run(st, "train", "learn")
    assert calls == ["sim", "train", "train"]  # the simulation did not depend on it


def test_train_and_evaluate_on_tiny_data(tmp_path):
    ep = tmp_path / "e.h5"
    r = runner.invoke(app, ["sim", "--config", "configs/tiny.toml", "--out", str(ep), "--snapshots", "30",
                            "--set", "sim.warmup_min=20", "--set", "sim.warmup_max=20", "--set", "forcing.kind='chirp'", "--quiet"])
    assert r.exit_code == 0, r.output
    model = tmp_path / "m"
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(model),
                            *TINY_LEARN, "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert d["epochs"] == 2 and (model / "model.pt").exists() and (model / "loss.png").exists()
    r = runner.invoke(app, ["evaluate", "--model", str(model), "--data", str(ep), "--out", str(tmp_path / "ev"),
                            "--set", "eval.horizons=[2]", "--set", "eval.history=1", "--json"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert "2" in d["models"]["koopman"] and (tmp_path / "ev" / "errors.csv").exists()
    # the DMD baseline trains in closed form and is evaluated beside it through the same interface
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(tmp_path / "dmd"),
                            "--model", "dmd", *TINY_LEARN, "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", "--models", f"{model},{tmp_path / 'dmd'}", "--data", str(ep),
                            "--out", str(tmp_path / "ev2"), "--set", "eval.horizons=[2]", "--set", "eval.history=1",
                            "--no-animation", "--json"])
    assert r.exit_code == 0, r.output
    assert set(_last_json(r.stdout)["models"]) == {"koopman", "dmd", "mean_field", "persistence"}  # + references
    r = runner.invoke(app, ["evaluate", "--models", f"{model},{tmp_path / 'dmd'}", "--data", str(ep), "--limits",
                            "--out", str(tmp_path / "ev_lim"), "--set", "eval.horizons=[2]", "--set", "eval.history=1",
                            "--no-animation", "--json"])
    assert r.exit_code == 0, r.output
    assert {"koopman+globalA", "koopman:recon", "koopman:hindsight", "dmd:recon"} <= set(_last_json(r.stdout)["models"])
    header = (tmp_path / "ev2" / "errors.csv").read_text().splitlines()[0]
    assert "error_koopman_mean" in header and "error_dmd_mean" in header
    # the paper's baselines train through the same command; they fit on a whole window (8 steps here),
    # so a test sequence must be longer than that
    for kind in ("takeishi", "vbf"):
        r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out",
                                str(tmp_path / kind), "--model", kind, *TINY_LEARN, "--json", "--quiet"])
        assert r.exit_code == 0, r.output
        assert _last_json(r.stdout)["model"] == kind
    r = runner.invoke(app, ["evaluate", "--models", f"{tmp_path / 'takeishi'},{tmp_path / 'vbf'}", "--data", str(ep),
                            "--set", "eval.horizons=[2]", "--set", "eval.history=1", "--out", str(tmp_path / "ev3")])
    assert r.exit_code == 1 and "fits its dynamics on 8 steps" in r.output
    r = runner.invoke(app, ["evaluate", "--data", str(ep)])
    assert r.exit_code == 2 and "no model" in r.output
    # a model can start from another's weights (here a forced one from the forced model, without B)
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(tmp_path / "m2"),
                            "--init", str(model), *TINY_LEARN, "--set", "model.forced=false", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(tmp_path / "m3"),
                            "--init", str(model), *TINY_LEARN, "--set", "model.latent=5", "--quiet"])
    assert r.exit_code == 1 and "another architecture" in r.output
    # data of another grid is refused, naming the file
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(model),
                            "--set", "observation.nx=32", "--quiet"])
    assert r.exit_code == 1 and "differs" in r.output and "e.h5" in r.output
    r = runner.invoke(app, ["train", "--config", "configs/tiny.toml", "--data", str(ep), "--out", str(tmp_path / "m4"),
                            "--resume", "--quiet"])
    assert r.exit_code == 1 and "nothing to resume" in r.output
    r = runner.invoke(app, ["evaluate", "--model", str(tmp_path / "nothing"), "--data", str(ep)])
    assert r.exit_code == 1 and "train a model first" in r.output


def test_sim_and_show(tmp_path):
    out = tmp_path / "e.h5"
    r = runner.invoke(app, ["sim", "--config", "configs/tiny.toml", "--out", str(out), "--snapshots", "6",
                            "--set", "sim.warmup_min=10", "--set", "sim.warmup_max=20", "--set", "forcing.kind='steps'", "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert {"path", "snapshots", "st", "cd_mean", "cl_amplitude", "residual_last", "wall_s"} <= set(d)
    assert d["snapshots"] == 6
    r = runner.invoke(app, ["show", str(out), "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "e_channels.png").exists() and (tmp_path / "e_vorticity.gif").exists()
    r = runner.invoke(app, ["show", str(tmp_path / "missing.h5")])
    assert r.exit_code == 1 and "no such episode file" in r.output


def test_ctrl_c_leaves_a_truncated_file_that_resumes(tmp_path):
    """A real SIGINT to `koop sim`: a complete file marked truncated, then --resume finishes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from taichi_cfd.datafile import open_episode

    out = tmp_path / "e.h5"
    args = [sys.executable, "-m", "cli", "sim", "--config", "configs/tiny.toml", "--out", str(out),
            "--snapshots", "200", "--set", "sim.warmup_min=5", "--set", "sim.warmup_max=5",
            "--set", "sim.checkpoint_every=20", "--quiet"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    ckpt = tmp_path / "e.h5.ckpt.npz"
    t0 = time.time()
    while not ckpt.exists() and time.time() - t0 < 120:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "truncated" in err
    with open_episode(out) as ep:
        assert ep.truncated and 20 <= ep.snapshots.shape[0] < 200
    r = subprocess.run([*args, "--resume"], capture_output=True, text=True, timeout=300, env=os.environ)
    assert r.returncode == 0, r.stderr
    with open_episode(out) as ep:
        assert not ep.truncated and ep.snapshots.shape[0] == 200


def test_comparable_drops_times_and_differences_name_the_path():
    a = {"mpc": {"lift_ratio": 0.18, "wall_s": 100.0, "qp_ms_median": 0.3}, "leads": [0.0, 3.72], "x": float("nan")}
    b = {"mpc": {"lift_ratio": 0.18, "wall_s": 250.0, "qp_ms_median": 0.9}, "leads": [0.0, 3.72], "x": float("nan")}
    assert differences(comparable(a), comparable(b)) == []  # only times differ
    b["leads"][1] = 3.73
    b["mpc"]["lift_ratio"] = 0.19
    assert differences(comparable(a), comparable(b)) == ["leads[1]: 3.72 != 3.73", "mpc.lift_ratio: 0.18 != 0.19"]
