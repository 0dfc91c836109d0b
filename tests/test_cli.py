"""Tiny-budget smoke runs of the command line through Typer's CliRunner."""

import json

from typer.testing import CliRunner

from cli import app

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


def test_bench_solver_json():
    r = runner.invoke(app, ["bench", "solver", "--config", "configs/tiny.toml", "--steps", "20",
                            "--numpy-steps", "2", "--json"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert {"mlups", "numpy_mlups", "speedup", "cells", "steps", "threads"} <= set(d)
    assert d["cells"] == 131 * 80 and d["mlups"] > 0


def test_validate_dfg1_json_and_figure(tmp_path):
    r = runner.invoke(app, ["validate", "dfg1", "--cells-per-d", "10", "--out", str(tmp_path), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert d["case"] == "dfg1" and d["cells_per_d"] == 10
    assert {"cd", "cl", "dp", "wall_s"} <= set(d)
    assert 5.0 < d["cd"] < 6.5  # coarse, but the right answer is near 5.58
    assert (tmp_path / "dfg1.png").stat().st_size > 10_000


def test_demo_tiny(tmp_path):
    r = runner.invoke(app, ["demo", "--config", "configs/tiny.toml", "--out", str(tmp_path), "--validate-cells", "10",
                            "--set", "sim.snapshots=12", "--set", "sim.warmup_min=20", "--set", "sim.warmup_max=30", "--set", "forcing.kind='chirp'",
                            "--json"])
    assert r.exit_code == 0, r.output
    d = _last_json(r.stdout)
    assert {"solver", "validation", "data", "wall_s"} <= set(d)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["data"]["forced"]["snapshots"] == d["data"]["forced"]["snapshots"] == 12
    assert summary["data"]["forced"]["warmup_t"] == 0.0  # continued from the unforced episode
    for name in ("dfg1.png", "unforced_channels.png", "forced_vorticity.gif"):
        assert (tmp_path / name).stat().st_size > 10_000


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
            "--snapshots", "400", "--set", "sim.warmup_min=5", "--set", "sim.warmup_max=5",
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
        assert ep.truncated and 20 <= ep.snapshots.shape[0] < 400
    r = subprocess.run([*args, "--resume"], capture_output=True, text=True, timeout=300, env=os.environ)
    assert r.returncode == 0, r.stderr
    with open_episode(out) as ep:
        assert not ep.truncated and ep.snapshots.shape[0] == 400
