"""koop study on the tiny config at two Reynolds numbers: every stage, one table, cached on rerun."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from koop.study import CONTROLLERS, EXTRA, StudyOptions
from taichi_cfd.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
TINY = ["--set", "sim.snapshots=24", "--set", "sim.warmup_min=20", "--set", "sim.warmup_max=30",
        "--set", "mpc.horizon=6", "--set", "mpc.history=6", "--set", "model.widths=[4, 8]", "--set", "model.latent=6",
        "--set", "train.window=9", "--set", "train.epochs=2", "--set", "train.batch=4", "--set", "train.group=2",
        "--set", "eval.history=4", "--set", "eval.horizons=[8]", "--set", "eval.sequences=8"]


def test_study_tiny_at_two_re_runs_every_stage_then_skips_them(tmp_path):
    re60 = tmp_path / "tiny_re60.toml"
    re60.write_text((ROOT / "configs" / "tiny.toml").read_text().replace("re = 50.0", "re = 60.0"))
    args = ["study", "--configs", f"{ROOT / 'configs' / 'tiny.toml'},{re60}", "--out", str(tmp_path / "s"),
            "--goal", "re45", "--starts", "2", "--control-steps", "20", "--sweep-x", "2,3", "--sweep-gain", "0.4",
            "--sweep-steps", "12", "--seeds", "2", "--seed-re", "60", "--expert-epochs", "1", "--aggregate-rounds", "1", "--resolution", "20", "--resolution-t", "60",
            "--validate-cells", "10", "--windows", "2", "--campaign-scale", "1", "--unforced-epochs", "2",
            *TINY, "--json", "--quiet"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(d["re"]) == {"50", "60"}
    for re, row in d["re"].items():
        assert set(row["controllers"]) == {*CONTROLLERS, *EXTRA}
        for name, m in row["controllers"].items():
            assert m["verdict"] in ("suppresses", "lift cancelled, wake still sheds", "does not suppress"), name
            for key in ("lift_ratio", "residual_ratio", "u_mean", "abs_u_mean", "max_abs_u", "cl_mean"):
                assert m[key]["min"] <= m[key]["median"] <= m[key]["max"], (re, name, key)
        assert row["controllers"]["mpc"]["max_abs_u"]["max"] <= 0.42 + 1e-9
        re_eff = row["flow"]["re_effective"]  # Re (1 + eps), the blockage correction
        assert float(re) < re_eff < 1.1 * float(re)
        assert row["flow"]["st_williamson"] == pytest.approx(-3.3265 / re_eff + 0.1816 + 1.6e-4 * re_eff)
        assert row["sweep"]["cases"] == 2
    assert d["re"]["50"]["seeds"] is None and d["re"]["60"]["seeds"]["seeds"] == 2
    assert len(d["re"]["60"]["seeds"]["per_seed"]) == 2  # the demo's model and one retrained with train.seed + 1
    assert set(d["resolution"]["runs"]) == {"10", "20"} and d["resolution"]["re"] == 60
    out = tmp_path / "s"
    assert (out / "residual_vs_re.png").stat().st_size > 5000 and "| 60 |" in (out / "study.md").read_text()
    assert (out / "re60" / "seed1" / "model_forced" / "model.pt").is_file()
    assert (out / "re60" / "expert" / "model_forced" / "model.pt").is_file()
    agg = d["re"]["60"]["aggregation"]  # round 0: the demo's model; round 1: fine-tuned on its own MPC episode
    assert [r["round"] for r in agg["rounds"]] == [0, 1] and agg["picked"] in (0, 1)
    meta = json.loads((out / "re60" / "aggregate" / "round0" / "model" / "model.json").read_text())
    assert str(out / "re60" / "aggregate" / "round0" / "mpc" / "episode.h5") in meta["data"]["files"]  # its own run
    assert meta["init"]["from"] == str(out / "re60" / "model_forced")  # fine-tuned from the demo's model
    table = (out / "study.md").read_text()
    again = runner.invoke(app, args)  # unchanged: every stage skipped, the same table
    assert again.exit_code == 0, again.output
    assert "re60_sweep: unchanged, skipped" in again.output and "re60_seed1_mpc: unchanged, skipped" in again.output
    assert "resolution_20: unchanged, skipped" in again.output and (out / "study.md").read_text() == table
    assert json.loads(again.stdout.strip().splitlines()[-1])["re"] == d["re"]


def test_study_options_refuse_what_cannot_run():
    with pytest.raises(ConfigError, match="at least one sensor"):
        StudyOptions(sweep_x=())
    with pytest.raises(ConfigError, match="resolution"):
        StudyOptions(resolution=(5,))
    r = runner.invoke(app, ["study", "--configs", "configs/tiny.toml,configs/tiny.toml", "--out", "runs/never"])
    assert r.exit_code == 2 and "same Reynolds number" in r.output
