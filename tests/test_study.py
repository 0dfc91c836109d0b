"""koop study on the tiny config at two Reynolds numbers: every stage, one table, cached on rerun."""

import json
from statistics import median
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from koop.study import AGGREGATED, CONTROLLERS, EXPERT, StudyOptions
from taichi_cfd.config import ConfigError

runner = CliRunner()


def test_study_tiny_at_two_re_runs_every_stage_then_skips_them(tiny_study):
    args, out, d = tiny_study
    assert set(d["re"]) == {"50", "60"}
    for re, row in d["re"].items():
        assert set(row["controllers"]) == {*CONTROLLERS, EXPERT[0], AGGREGATED[0]}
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
    assert set(d["resolution"]["runs"]) == {"10", "12"} and d["resolution"]["re"] == 60
    assert (out / "residual_vs_re.png").stat().st_size > 5000 and "| 60 |" in (out / "study.md").read_text()
    assert (out / "re60" / "seed1" / "model_forced" / "model.pt").is_file()
    assert (out / "re60" / "expert" / "model_forced" / "model.pt").is_file()
    agg = d["re"]["60"]["aggregation"]  # per seed: round 0 (its model), then round 1 at each fine-tune rate
    assert [a["seed"] for a in agg["per_seed"]] == [0, 1] and len(d["re"]["50"]["aggregation"]["per_seed"]) == 1
    for a in agg["per_seed"]:
        assert [(r["round"], r["lr"]) for r in a["rounds"]] == [(0, 0.001), (1, 0.001), (1, 0.0005)]
        assert (a["picked"], a["picked_lr"]) in [(r["round"], r["lr"]) for r in a["rounds"]]
    worst = agg["worst_phase"]["residual_ratio"]  # the row's verdict: the median over seeds of each worst phase
    assert worst["median"] == pytest.approx(median(a["spread"]["residual_ratio"]["max"] for a in agg["per_seed"]))
    for lr, seed_dir, init in (("0.001", "", "model_forced"), ("0.0005", "seed1/", "seed1/model_forced")):
        meta = json.loads((out / "re60" / f"{seed_dir}aggregate" / f"lr{lr}" / "round0" / "model" / "model.json").read_text())
        assert str(out / "re60" / f"{seed_dir}aggregate" / "round0" / "mpc" / "episode.h5") in meta["data"]["files"]
        assert meta["init"]["from"] == str(out / "re60" / init)  # fine-tuned from that seed's model, on its own run
        assert meta["learn_config"]["train"]["lr"] == float(lr)
    table = (out / "study.md").read_text()
    again = runner.invoke(app, args)  # unchanged: every stage skipped, the same table
    assert again.exit_code == 0, again.output
    assert "re60_sweep: unchanged, skipped" in again.output and "re60_seed1_mpc: unchanged, skipped" in again.output
    assert "resolution_12: unchanged, skipped" in again.output and (out / "study.md").read_text() == table
    assert json.loads(again.stdout.strip().splitlines()[-1])["re"] == d["re"]


def test_the_aggregation_from_the_delay_model_refits_it_on_its_own_runs(tiny_study, tmp_path):
    """``aggregate`` from the tiny study's Re 60 DMD on time delays (``--aggregate-model hdmd``): round 0 runs MPC
    with it, round 1's model is a closed-form refit on the data plus that run (no init), then its MPC."""
    from dataclasses import replace

    from koop.config import load
    from koop.study import aggregate
    from tests.helpers import TINY_SETS

    args, out, _ = tiny_study
    re60 = out / "re60"
    k = load(args[args.index("--configs") + 1].split(",")[1], [x for i, x in enumerate(TINY_SETS) if i and TINY_SETS[i - 1] == "--set"])
    demo = json.loads((re60 / "summary.json").read_text())
    learn = replace(k.learn, model=replace(k.learn.model, kind="hdmd"))
    mc = replace(k.control.mpc, steps=demo["control_steps"])
    data = [re60 / "campaign" / "manifest.json", re60 / "pcontrol_dstar" / "episode.h5"]
    rounds = aggregate(k.sim, learn, mc, data, re60 / "model_forced_hdmd", Path(demo["goal"]["path"]),
                       re60 / "unforced.h5", tmp_path / "agg", 1, progress=False, cache=re60 / "reference")
    assert [r.round for r in rounds] == [0, 1] and rounds[0].model == str(re60 / "model_forced_hdmd")
    meta = json.loads((tmp_path / "agg" / "round0" / "model" / "model.json").read_text())
    assert meta["kind"] == "hdmd" and "init" not in meta  # refitted, not fine-tuned
    assert str(tmp_path / "agg" / "round0" / "mpc" / "episode.h5") in meta["data"]["files"]
    assert all(r.verdict in ("suppresses", "lift cancelled, wake still sheds", "does not suppress") for r in rounds)


def test_study_options_refuse_what_cannot_run():
    with pytest.raises(ConfigError, match="at least one sensor"):
        StudyOptions(sweep_x=())
    with pytest.raises(ConfigError, match="aggregate_lr"):
        StudyOptions(aggregate_lr=(0.0,))
    with pytest.raises(ConfigError, match="closed form"):
        StudyOptions(aggregate_model="hdmd", aggregate_lr=(1e-3,))
    with pytest.raises(ConfigError, match="aggregate_model"):
        StudyOptions(aggregate_model="vbf")
    with pytest.raises(ConfigError, match="resolution"):
        StudyOptions(resolution=(5,))
    r = runner.invoke(app, ["study", "--configs", "configs/tiny.toml,configs/tiny.toml", "--out", "runs/never"])
    assert r.exit_code == 2 and "same Reynolds number" in r.output
