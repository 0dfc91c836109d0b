"""Bad input gets one clear line: table-driven (command, expected exit code, phrase), no traceback."""

import pytest
from typer.testing import CliRunner

from cli import app

runner = CliRunner()
Q = ["--config", "configs/tiny.toml"]

CASES = [
    (["sim", *Q, "--set", "observation.nx=3.5"], 2, "observation.nx = 3.5 must be a whole number"),
    (["sim", *Q, "--set", "sim.snapshots=5.5"], 2, "sim.snapshots = 5.5 must be a whole number"),
    (["sim", *Q, "--set", "sim.snapshots=nan"], 2, "sim.snapshots = nan"),
    (["sim", *Q, "--set", "sim.snapshot_interval=inf"], 2, "must be a finite number"),
    (["sim", *Q, "--set", "observation.probes=abc"], 2, "give a list of [x, y] points"),
    (["sim", *Q, "--set", "observation.probes=[]"], 2, "observation.probes is empty"),
    (["sim", *Q, "--set", "flow.re='fast'"], 2, "flow.re = 'fast' must be a number"),
    (["sim", *Q, "--set", "flow.re=5000"], 2, "unstable"),
    (["sim", *Q, "--set", "forcing.kind='wobble'"], 2, "forcing.kind"),
    (["sim", *Q, "--set", "forcing.tones=0"], 2, "forcing.tones"),
    (["sim", *Q, "--set", "nosuch.field=1"], 2, "unknown config section"),
    (["sim", *Q, "--set", "flow.nosuch=1"], 2, "unknown field"),
    (["mpc", "--model", "runs/nowhere", "--goal", "g.h5", *Q, "--set", "mpc.plugin='hpipm'"], 2, "stage-wise"),
    (["mpc", "--model", "runs/nowhere", "--goal", "g.h5", *Q, "--set", "mpc.horizon=0"], 2, "mpc.horizon"),
    (["mpc", "--model", "runs/nowhere", "--goal", "g.h5", *Q, "--set", "mpc.u_max=-1"], 2, "mpc.u_max"),
    (["mpc", "--model", "runs/nowhere", "--goal", "g.h5", *Q, "--set", "mpc.r=nan"], 2, "finite"),
    (["mpc", *Q], 2, "needs --model DIR and --goal FILE"),
    (["mpc", "analyze", "runs/nowhere"], 1, "summary.json not found"),
    (["pcontrol", *Q, "--probe", "0.1,0.1"], 1, "inside the cylinder"),
    (["pcontrol", *Q, "--probe", "50,0"], 1, "off the observation grid"),
    (["pcontrol", *Q, "--probe", "d**"], 2, "give d*, d*/2, 2d* or X,Y"),
    (["pcontrol", *Q, "--set", "pcontrol.steps=2.5"], 2, "pcontrol.steps = 2.5 must be a whole number"),
    (["pcontrol", "compare", "runs/nowhere"], 1, "summary.json not found"),
    (["pcontrol", "sweep", *Q, "--x", "5:1:0.5"], 2, "start:stop:step"),
    (["campaign", "--config", "configs/paper.toml"], 2, "no episodes"),
    (["demo", *Q, "--control-steps", "0"], 2, "--control-steps >= 1"),
    (["bench", "env", "--steps", "0"], 2, "--steps must be >= 1"),
    (["show", "runs/nowhere.h5"], 1, "no such episode file"),
]


@pytest.mark.parametrize("args,code,phrase", CASES, ids=[" ".join(c[0])[:60] for c in CASES])
def test_bad_input_is_refused_with_one_clear_line(args, code, phrase):
    r = runner.invoke(app, args)
    assert r.exit_code == code, r.output
    assert phrase in r.output, r.output
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)
