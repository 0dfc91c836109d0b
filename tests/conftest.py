import json
from pathlib import Path

import pytest

from taichi_cfd.runtime import ensure_taichi
from tests.helpers import TINY_DEMO, TINY_SETS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def taichi():
    """Taichi on the CPU in fp32 (never initialised at import). The runtime is kept from test to test
    while the settings stay: a re-initialisation drops every built kernel, which the next solver
    then rebuilds (seconds of Taichi's front end per kernel, taichi_cfd/kernels.py)."""
    ensure_taichi("cpu", threads=2, precision="fp32")
    yield


@pytest.fixture
def taichi64():
    """Taichi in fp64, for comparisons to round-off (kept like ``taichi``'s)."""
    ensure_taichi("cpu", threads=2, precision="fp64")
    yield


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory):
    """The tiny ``koop study`` at Re 50 and 60, every stage, run once a session: (its arguments, its folder,
    its --json result). Its re50 folder is a whole demo with the baselines (the demo test reads it)."""
    from typer.testing import CliRunner

    from cli import app

    tmp = tmp_path_factory.mktemp("study")
    re60 = tmp / "tiny_re60.toml"
    re60.write_text((ROOT / "configs" / "tiny.toml").read_text().replace("re = 50.0", "re = 60.0"))
    out = tmp / "s"
    args = ["study", "--configs", f"{ROOT / 'configs' / 'tiny.toml'},{re60}", "--out", str(out), *TINY_DEMO,
            "--sweep-x", "2,3", "--sweep-gain", "0.4", "--sweep-steps", "12", "--seeds", "2",
            "--seed-re", "60", "--expert-epochs", "1", "--aggregate-rounds", "1", "--aggregate-lr", "0.001,0.0005",
            "--resolution", "12", "--resolution-t", "60", *TINY_SETS, "--json", "--quiet"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    return args, out, json.loads(r.stdout.strip().splitlines()[-1])
