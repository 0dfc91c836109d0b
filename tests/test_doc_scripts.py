"""The scripts behind the docs' probe figure and probe rounds: the figure from run folders (one start and a
spread), and the rounds on the tiny config (slow: two closed loops as subprocesses)."""

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "docs" / "scripts"


def _run_folder(path: Path, residual: float, spread: list[float] | None = None) -> str:
    path.mkdir(parents=True)
    if spread is None:
        (path / "summary.json").write_text(json.dumps({"residual_ratio": residual}))
    else:
        s = {"max": max(spread), "median": float(np.median(spread)), "min": min(spread)}
        (path / "spread.json").write_text(json.dumps({"spread": {"residual_ratio": s}}))
    return str(path)


def test_the_probe_figure_plots_the_worst_phase_per_placement(tmp_path):
    script = runpy.run_path(str(SCRIPTS / "probe_figure.py"))
    assert script["residual"](_run_folder(tmp_path / "a", 0.5)) == (0.5, 0.5)
    assert script["residual"](_run_folder(tmp_path / "b", 0, [0.2, 0.4, 0.3])) == (0.4, 0.3)  # worst, median
    args = [str(tmp_path / "fig.png"), f"rake:1={tmp_path / 'a'}", f"rake:8={tmp_path / 'b'}",
            f"qr:1={_run_folder(tmp_path / 'c', 0.9)}", "--full", "0.32", "--title", "Re 100"]
    out = script["main"](args)
    from matplotlib.image import imread

    assert out.stat().st_size > 5000 and imread(out).shape[0] > 100


@pytest.mark.slow
def test_the_probe_rounds_add_each_round_to_the_next_fit(tmp_path):
    koop = str(Path(sys.executable).with_name("koop"))
    tiny = ["--config", "configs/tiny.toml", "--quiet"]
    start, data = tmp_path / "start.h5", tmp_path / "chirp.h5"
    subprocess.run([koop, "sim", *tiny, "--snapshots", "16", "--out", str(start)], check=True)
    subprocess.run([koop, "sim", *tiny, "--snapshots", "60", "--set", f"sim.initial={start}", "--set",
                    "forcing.kind=chirp", "--set", "forcing.amplitude=0.4", "--out", str(data)], check=True)
    r = subprocess.run([sys.executable, str(SCRIPTS / "probe_rounds.py"), str(tmp_path / "rounds"), "2", "--config",
                        "configs/tiny.toml", "--base", str(start), "--start", str(start), "--data", str(data),
                        "--probe", "d*", "--set", "probe_mpc.steps=10", "--set", "probe_mpc.delays=2"],
                       capture_output=True, text=True, env={**os.environ, "PATH": f"{Path(koop).parent}:{os.environ['PATH']}"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "round 1:" in r.stdout and "2 files" in r.stdout  # round 1 fitted on the chirp and round 0's run
    s0 = json.loads((tmp_path / "rounds" / "r0" / "summary.json").read_text())
    assert s0["policy"]["dither"] == 0.02 and s0["policy"]["dither_seed"] == 0 and s0["policy"]["centre"]
