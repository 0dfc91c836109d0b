"""koop study on the tiny config at two Reynolds numbers: every stage, one table, cached on rerun."""

import json
from statistics import median
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from koop.study import AGGREGATED, CONTROLLERS, EXPERT, StudyOptions
from taichi_cfd.config import ConfigError

runner = CliRunner()


def test_study_tiny_at_two_re_runs_every_stage_then_skips_them(tiny_study, tiny_study_process):
    """The study of a recipe file (the levers, half the sets) and the command line (configs, folder, phases, steps,
    the other sets), then again, then from one recipe holding every option: the recipe's options took effect, and
    both reruns find every stage done."""
    args, out, d = tiny_study
    assert set(d["re"]) == {"50", "60"}
    for re, row in d["re"].items():  # the levers' rows at lever_re = [60] only
        assert set(row["controllers"]) == {*CONTROLLERS, *((EXPERT[0], AGGREGATED[0]) if re == "60" else ())}
        for name, m in row["controllers"].items():
            assert m["verdict"] in ("suppresses", "lift cancelled, wake still sheds", "does not suppress"), name
            for key in ("lift_ratio", "residual_ratio", "u_mean", "abs_u_mean", "max_abs_u", "cl_mean"):
                assert m[key]["min"] <= m[key]["median"] <= m[key]["max"], (re, name, key)
        assert row["controllers"]["mpc"]["max_abs_u"]["max"] <= 0.42 + 1e-9
        for name, m in row["controllers"].items():  # every MPC row: its controller's share of the solver's time
            assert ("controller_share" in m) == name.startswith("mpc"), (re, name)
            if name.startswith("mpc"):
                assert 0 < m["controller_share"]["min"] <= m["controller_share"]["max"], (re, name)
        re_eff = row["flow"]["re_effective"]  # Re (1 + eps), the blockage correction
        assert float(re) < re_eff < 1.1 * float(re)
        assert row["flow"]["st_williamson"] == pytest.approx(-3.3265 / re_eff + 0.1816 + 1.6e-4 * re_eff)
        assert row["sweep"]["cases"] == 2
    assert d["re"]["50"]["seeds"] is None and d["re"]["60"]["seeds"]["seeds"] == 2
    assert len(d["re"]["60"]["seeds"]["per_seed"]) == 2  # the demo's model and one retrained with train.seed + 1
    assert set(d["resolution"]["runs"]) == {"10", "12"} and d["resolution"]["re"] == 60
    assert (out / "residual_vs_re.png").stat().st_size > 5000 and "| 60 |" in (out / "study.md").read_text()
    assert (out / "re60" / "seed1" / "model_forced" / "model.pt").is_file()
    assert (out / "re60" / "expert" / "model_forced" / "model.pt").is_file() and not (out / "re50" / "expert").exists()
    demos = {re: json.loads((out / f"re{re}" / "summary.json").read_text()) for re in d["re"]}
    assert demos["50"]["baselines"] and "forced_takeishi" in demos["50"]["training"]  # --baselines-re 50
    assert not demos["60"]["baselines"] and "forced_takeishi" not in demos["60"]["training"]
    agg = d["re"]["60"]["aggregation"]  # per seed: round 0 (its model), then round 1 at each fine-tune rate
    assert [a["seed"] for a in agg["per_seed"]] == [0, 1] and d["re"]["50"]["aggregation"] is None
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
    summary = json.loads((out / "summary.json").read_text())
    for re, w in summary["wall"].items():  # each Re's loop: its demo's stages and its own, as recorded
        demo = json.loads((out / f"re{re}" / "stages.json").read_text())
        assert w["demo_s"] == pytest.approx(sum(s["wall_s"] for s in demo.values() if not s.get("pool")))
        ran = json.loads((out / "stages.json").read_text())
        assert w["study_s"] == pytest.approx(sum(s["wall_s"] for n, s in ran.items() if n.startswith(f"re{re}_")))
        assert w["from_nothing_s"] == pytest.approx(w["demo_s"] + w["study_s"]) and w["elapsed_s"] > 0
        assert f"| {re} | {w['from_nothing_s'] / 60:.1f} |" in table
    again = runner.invoke(app, args)  # unchanged: every stage skipped, the same table
    assert again.exit_code == 0, again.output
    assert "re60_sweep: unchanged, skipped" in again.output and "re60_seed1_mpc: unchanged, skipped" in again.output
    assert "resolution_12: unchanged, skipped" in again.output and (out / "study.md").read_text() == table
    assert json.loads(again.stdout.strip().splitlines()[-1])["re"] == d["re"]
    whole = runner.invoke(app, tiny_study_process.whole)  # every option in the recipe: the same study
    assert whole.exit_code == 0, whole.output
    assert "re60_sweep: unchanged, skipped" in whole.output and "re60_seed1_mpc: unchanged, skipped" in whole.output
    assert (out / "study.md").read_text() == table


def re60_copy(tiny_study, tmp_path: Path, *keep: str, sets: tuple[str, ...] = ()):
    """A copy of the tiny study's Re 60 demo folder in ``tmp_path`` (without the study's own stages but ``keep``),
    its config (the tiny sets and ``sets``) and its demo summary pointing at the copy: (folder, config, demo)."""
    import shutil

    from koop.config import load
    from tests.helpers import TINY_SETS

    args, out, _ = tiny_study
    re60 = tmp_path / "re60"
    drop = [p for p in ("seed*", "aggregate*", "expert", "sweep", "best_plaw") if p not in keep]
    shutil.copytree(out / "re60", re60, ignore=shutil.ignore_patterns(*drop, "*.gif", "*.png"))
    tiny = [x for i, x in enumerate(TINY_SETS) if i and TINY_SETS[i - 1] == "--set"]
    k = load(args[args.index("--configs") + 1].split(",")[1], [*tiny, *sets])
    demo = json.loads((re60 / "summary.json").read_text())
    demo["goal"]["path"] = str(re60 / Path(demo["goal"]["path"]).name)
    return re60, k, {**demo, "starts": 1}


def run_on_pool(study, fn, *args):
    """``fn(*args)`` with a one-worker pool on ``study`` (as ``Study.run`` gives its stages one)."""
    from taichi_cfd.pool import Pool

    study.pool = Pool(1)
    try:
        return fn(*args)
    finally:
        study.pool.close()


def test_the_aggregation_refits_the_delay_model_on_a_branch_per_goal_and_picks_over_all(tiny_study, tmp_path, taichi):
    """``aggregate_model = "hdmd"``, ``aggregate_goals = ["re45", "base"]`` on a copy of the tiny study's Re 60 folder: per goal
    of the rounds' runs (the base flow made as a stage of the study) round 0 runs MPC with the demo's DMD on time
    delays and round 1's model is a closed-form refit on the data plus that run (no init); the round nearest to
    suppressing over both branches is then run from the phases with the demo's goal."""
    from koop.study import Study, StudyOptions
    from mpc.config import margin

    re60, k, demo = re60_copy(tiny_study, tmp_path, sets=("sim.steady_tol=0.3",))  # a short SFD (30 D/U)
    study = Study([("re60", k)], tmp_path, StudyOptions(aggregate_rounds=1, aggregate_model="hdmd",
                                                        aggregate_goals=("re45", "base")), log=lambda _: None,
                  progress=False)
    agg = run_on_pool(study, study.aggregated, k, re60, demo)
    (a,) = agg["per_seed"]
    assert [(r["round"], Path(r["goal"]).name) for r in a["rounds"]] == [
        (0, "goal_re45.h5"), (1, "goal_re45.h5"), (0, "goal_base_re60.h5"), (1, "goal_base_re60.h5")]
    marks = [(margin(r["lift_ratio"], r["residual_ratio"]), r["round"]) for r in a["rounds"]]
    assert a["picked_index"] == marks.index(min(marks)) and a["picked"] == a["rounds"][a["picked_index"]]["round"]
    assert a["picked_goal"] == ("re45" if a["picked_index"] < 2 else "base")
    assert "re60_goal_base" in json.loads((tmp_path / "stages.json").read_text())
    for branch in (re60 / "aggregate_hdmd", re60 / "aggregate_hdmd" / "goal_base"):
        meta = json.loads((branch / "round0" / "model" / "model.json").read_text())
        assert meta["kind"] == "hdmd" and "init" not in meta  # refitted, not fine-tuned
        assert str(branch / "round0" / "mpc" / "episode.h5") in meta["data"]["files"]  # on its own branch's run
    assert (re60 / "aggregate_hdmd" / "mpc" / "spread.json").is_file()
    assert a["verdict"] in ("suppresses", "lift cancelled, wake still sheds", "does not suppress")


def test_dithered_rounds_refit_on_their_dithered_runs_and_are_scored_by_the_plain_ones(tiny_study, tmp_path, taichi):
    """``aggregate_dither = e``: round j runs its MPC twice from the same start, plain (its score) and with the
    dither of seed 1000 rep + j (``round{j}/data``); the refit sees the dithered run and not the plain one, whose
    inputs differ from it by at most e; in folders ``*_d{e}``, and cached on a rerun."""
    from koop.study import Study, StudyOptions
    from taichi_cfd.datafile import open_episode

    re60, k, demo = re60_copy(tiny_study, tmp_path)
    opts = StudyOptions(aggregate_rounds=1, aggregate_model="hdmd", aggregate_dither=0.05)
    study = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    (a,) = run_on_pool(study, study.aggregated, k, re60, demo)["per_seed"]
    branch = re60 / "aggregate_hdmd_d0.05"
    assert [Path(r["run"]) for r in a["rounds"]] == [branch / "round0" / "mpc", branch / "round1" / "mpc"]
    assert not (branch / "round1" / "data").exists()  # the last round is not refitted on
    files = json.loads((branch / "round0" / "model" / "model.json").read_text())["data"]["files"]
    assert str(branch / "round0" / "data" / "episode.h5") in files and str(branch / "round0" / "mpc" / "episode.h5") not in files
    with open_episode(branch / "round0" / "mpc" / "episode.h5") as plain, open_episode(branch / "round0" / "data" / "episode.h5") as dith:
        du = dith.u - plain.u
        h = k.control.mpc.history
        assert np.all(du[:h] != 0) and np.abs(du[:h]).max() <= 0.05  # the buffer's u = 0 plus the draws alone
        assert np.allclose(du[:h], [np.random.default_rng([0, i]).uniform(-0.05, 0.05) for i in range(h)])
    summary = json.loads((branch / "round0" / "mpc" / "summary.json").read_text())
    assert a["rounds"][0]["residual_ratio"] == summary["residual_ratio"]
    stamp = (branch / "round0" / "data" / "episode.h5").stat().st_mtime_ns
    study2 = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    run_on_pool(study2, study2.aggregated, k, re60, demo)
    assert (branch / "round0" / "data" / "episode.h5").stat().st_mtime_ns == stamp  # cached
    with pytest.raises(ConfigError, match="aggregate_dither"):
        StudyOptions(aggregate_dither=0.5, aggregate_model="hdmd")
    with pytest.raises(ConfigError, match="aggregate_dither"):
        StudyOptions(aggregate_dither=0.05)  # a Deep Koopman aggregation


def test_the_aggregation_with_the_best_plaws_runs_refits_on_them_in_folders_of_its_own(tiny_study, tmp_path, taichi):
    """``aggregate_expert = true``: the best P-law's phase runs join every round's data (here the delay model's
    closed-form refit), in ``aggregate_hdmd_expert`` and its own row, beside the plain aggregation's; with
    ``aggregate_mpc = "rounds"`` the picked round runs from the phases with the plain MPC its rounds ran, not the
    config's offset-free one; with ``aggregate_weight = 2`` each round's MPC episode stands twice in the refit's
    data (folders ``*_w2``)."""
    from koop.study import AGGREGATED_HDMD_EXPERT, Study

    _, out, _ = tiny_study
    re60, k, demo = re60_copy(tiny_study, tmp_path, sets=("mpc.disturbance=true",))
    best = json.loads((out / "re60" / "best_plaw" / "spread.json").read_text())
    expert = [Path(p["out"]) / "episode.h5" for p in best["phases"]]
    opts = StudyOptions(aggregate_rounds=1, aggregate_model="hdmd", aggregate_expert=True, aggregate_mpc="rounds",
                        aggregate_weight=2)
    assert opts.aggregation_row == AGGREGATED_HDMD_EXPERT[0]
    study = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    agg = run_on_pool(study, study.aggregated, k, re60, demo, expert)
    branch = re60 / "aggregate_hdmd_expert_w2"
    meta = json.loads((branch / "round0" / "model" / "model.json").read_text())
    assert meta["kind"] == "hdmd" and {str(e) for e in expert} <= set(meta["data"]["files"])
    assert meta["data"]["files"].count(str(branch / "round0" / "mpc" / "episode.h5")) == 2  # weighted twice
    assert all(meta["data"]["files"].count(str(e)) == 1 for e in expert)  # the P-law's runs: once
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert not (re60 / "aggregate_hdmd").exists() and "re60_aggregate_hdmd_expert_w2_round0_train" in stages
    assert [r["round"] for r in agg["per_seed"][0]["rounds"]] == [0, 1]
    assert agg["row"]["final_mpc"] == "rounds" and agg["row"]["weight"] == 2
    for r in (branch / "round0" / "mpc", branch / "mpc_plain" / "phase_0"):
        assert json.loads((r / "summary.json").read_text())["policy"]["disturbance"] is False  # the config's: true
    with pytest.raises(ConfigError, match="aggregate_mpc"):
        StudyOptions(aggregate_mpc="offset")
    with pytest.raises(ConfigError, match="aggregate_weight"):
        StudyOptions(aggregate_weight=0)


def test_centred_rounds_from_held_out_starts_repeat_and_the_worst_repeat_decides(tiny_study, tmp_path, taichi):
    """``centre``, ``held_out`` and ``repeats = 2`` on a copy of the tiny study's Re 60 folder: each repeat's rounds
    start at its own held-out lead (between the reported phases, never 0), in folders of their own; every refit
    is centred on the demo's goal (its normaliser's mean is the goal's snapshot); the row's verdict is the worst
    repeat's."""
    from koop.study import Study
    from learn.registry import load_model
    from mpc.config import verdict
    from taichi_cfd.datafile import open_episode

    re60, k, demo = re60_copy(tiny_study, tmp_path)
    opts = StudyOptions(aggregate_rounds=1, aggregate_model="hdmd", centre=True, held_out=True, repeats=2)
    study = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    agg = run_on_pool(study, study.aggregated, k, re60, demo)
    a0, a1 = agg["per_seed"]
    assert (a0["repeat"], a1["repeat"]) == (0, 1) and 0 < a0["lead"] < a1["lead"]
    reported = [j * demo["period"] / (2 * demo["starts"]) for j in range(demo["starts"])]  # the reported phases' leads
    assert min(abs(a["lead"] - x) for a in (a0, a1) for x in reported) > 0.2 * demo["period"] / demo["starts"]
    for branch in (re60 / "aggregate_hdmd_centred_held", re60 / "aggregate_hdmd_centred_held_rep1"):
        model = load_model(branch / "round0" / "model")
        assert model.meta["learn_config"]["train"]["centre"] == demo["goal"]["path"]
        with open_episode(demo["goal"]["path"]) as ep:
            np.testing.assert_allclose(model.norm.mean, ep.snapshots[-1], atol=1e-6)
        assert (branch / "mpc_plain" / "spread.json").is_file() or (branch / "mpc" / "spread.json").is_file()
    worst = agg["worst_repeat"]
    assert worst["residual_ratio"] == max(a["spread"]["residual_ratio"]["max"] for a in (a0, a1))
    assert agg["row"]["verdict"] == verdict(worst["lift_ratio"], worst["residual_ratio"],
                                            agg["row"]["drag_share"]["median"])
    # ``same_data``: Deep Koopman fine-tuned on the files the pick was fitted on, its MPC from the phases
    row = run_on_pool(study, study.same_data, k, re60, demo, agg)
    meta = json.loads((re60 / "same_data" / "model" / "model.json").read_text())
    picked = json.loads((Path(a0["rounds"][a0["picked_index"]]["model"]) / "model.json").read_text())
    assert meta["kind"] == "koopman" and meta["data"]["files"] == [f for f in picked["data"]["files"]
                                                                   if not f.endswith("#mirror")]
    assert meta["init"]["from"] == str(re60 / "model_forced") and row["files"] == len(meta["data"]["files"])
    assert (re60 / "same_data" / "mpc" / "spread.json").is_file() and "verdict" in row


def test_the_probe_row_refits_on_its_own_dithered_rounds_and_scores_the_final_model_then_is_cached(tiny_study, tmp_path,
                                                                                                   taichi):
    """``probes`` on a copy of the tiny study's Re 60 folder (its goal stands in for the base flow): the points
    moved to grid nodes; round 0 fits on the campaign and the P-law run, runs dithered (seed 1000 rep + j) and
    joins the data of round 1; the final model (fitted on both rounds' runs too) runs plain from the phases; the
    row names the probes and the rounds; a rerun is cached; the report shows each round's run."""
    from koop.probe_study import PROBES
    from koop.study import Study, probe_lines, table_rows
    from mpc.config import dithered
    from taichi_cfd.datafile import open_episode

    _, out, _ = tiny_study
    d = json.loads((out / "summary.json").read_text())
    re60, k, demo = re60_copy(tiny_study, tmp_path, sets=("probe_mpc.delays=2", "probe_mpc.horizon=5"))
    opts = StudyOptions(probes=("2.1,0.1", "3,0"), probe_rounds=2, probe_dither=0.05, demo={"goal": "base"})
    study = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    got = run_on_pool(study, study.probes_row, k, re60, demo, None)
    obs = k.sim.observation
    xs, ys = np.linspace(obs.x_min, obs.x_max, obs.nx), np.linspace(obs.y_min, obs.y_max, obs.ny)
    for (x, y), want in zip(got["probes"], [(2.1, 0.1), (3.0, 0.0)]):
        assert x in xs and y in ys and abs(x - want[0]) <= (xs[1] - xs[0]) / 2 and abs(y - want[1]) <= (ys[1] - ys[0]) / 2
    (rep,) = got["per_repeat"]
    rounds = re60 / "probe_mpc" / "2probes" / "rep0"
    assert [r["out"] for r in rep["rounds"]] == [str(rounds / "round0"), str(rounds / "round1")]
    s0 = json.loads((rounds / "round0" / "summary.json").read_text())
    s1 = json.loads((rounds / "round1" / "summary.json").read_text())
    n = len(s0["files"])
    assert s1["files"] == [*s0["files"], str(rounds / "round0" / "episode.h5")] and got["files"] == n
    final = json.loads((rounds / "loops" / "phase_0" / "summary.json").read_text())
    assert final["files"] == [*s1["files"], str(rounds / "round1" / "episode.h5")]
    with open_episode(rounds / "round1" / "episode.h5") as ep:
        np.testing.assert_allclose(ep.probe_xy, got["probes"])
        assert 0 < np.abs(ep.u).max() <= 0.42 + 1e-12
    assert final["policy"]["dither"] == 0 and s1["policy"]["dither_seed"] == 1 and s0["policy"]["dither"] == 0.05
    assert dithered(0.0, 3, 0.05, 1, 0.42) != 0.0  # the draws are seeded per round
    row = got["row"]
    assert row["probes"] == got["probes"] and row["rounds"] == 2 and row["verdict"] == rep["verdict"]
    assert row["residual_ratio"]["max"] == rep["spread"]["residual_ratio"]["max"]
    stamp = (rounds / "round1" / "episode.h5").stat().st_mtime_ns
    study2 = Study([("re60", k)], tmp_path, opts, log=lambda _: None, progress=False)
    assert run_on_pool(study2, study2.probes_row, k, re60, demo, None)["row"] == row  # every stage cached
    assert (rounds / "round1" / "episode.h5").stat().st_mtime_ns == stamp
    summary = {**d, "re": {"60": {**d["re"]["60"], "controllers": {PROBES[0]: row}, "probes": got}}}
    assert f"| 60 | {PROBES[1]} | {row['verdict']} |" in "\n".join(table_rows(summary))
    lines = "\n".join(probe_lines(summary))
    assert "MPC from probes" in lines and f"{rep['rounds'][1]['residual_ratio']:.3f}" in lines
    with pytest.raises(ConfigError, match="goal"):
        StudyOptions(probes=("2,0",), demo={"goal": "re45"})
    with pytest.raises(ConfigError, match="probe_rounds"):
        StudyOptions(probe_rounds=-1)
    with pytest.raises(ConfigError, match="probe"):
        StudyOptions(probes=("here",), demo={"goal": "base"})


def test_the_second_table_runs_every_controller_at_the_larger_bound(tiny_study, tmp_path, taichi):
    """``bound = 1`` on a copy of the tiny study's Re 60 folder: the map is run again with pcontrol.u_max = 1 (its
    large-gain case goes past the paper's 0.42, within 1), its best cell from the phases, and MPC with the demo's
    Deep Koopman and delay models at mpc.u_max = 1; the report gets the second, labelled table."""
    from dataclasses import replace

    import h5py

    from koop.study import Study, report

    _, out, _ = tiny_study
    d = json.loads((out / "summary.json").read_text())
    re60, k, demo = re60_copy(tiny_study, tmp_path)
    study = Study([("re60", k)], tmp_path, StudyOptions(bound=1.0, sweep_x=(2.14,), sweep_gain=(0.4, 40.0)),
                  log=lambda _: None, progress=False)
    b = run_on_pool(study, study.larger_bound, k, re60, demo, replace(k.control.pcontrol, steps=demo["control_steps"]),
                    None)
    assert b["u_max"] == 1.0 and set(b["controllers"]) == {"plaw_best", "mpc", "mpc_hdmd"}
    for name, m in b["controllers"].items():
        assert m["max_abs_u"]["max"] <= 1.0 + 1e-9, name
        assert m["verdict"] in ("suppresses", "lift cancelled, wake still sheds", "does not suppress")
    with h5py.File(re60 / "bound1" / "sweep" / "cases" / "x2.14_K+40.h5") as f:
        u = np.abs(f["u"][:])
    assert 0.42 < u.max() <= 1.0 + 1e-12  # K = 40 saturates at the larger bound, not at the paper's
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert {"re60_bound1_sweep", "re60_bound1_best_plaw", "re60_bound1_mpc", "re60_bound1_mpc_hdmd"} <= set(stages)
    text = report({**d, "re": {"60": {**d["re"]["60"], "bound": b}}})
    assert "A second table: every controller within |u| <= 1" in text and "| 60 | MPC, DMD with time delays |" in text
    with pytest.raises(ConfigError, match="bound"):
        StudyOptions(bound=5.0)


def test_the_lqg_row_identifies_near_the_base_flow_and_reports_drag_then_is_cached(tiny_study, tmp_path, taichi):
    """``lqg = true`` on a copy of the tiny study's Re 60 folder (goal re45, so no base flow there yet): the base
    flow by SFD, two identification episodes from it (a chirp and random steps at |u| <= 0.02), the LQG from the
    demo's phase, its row with the drag share against that base flow and the effort; a second call skips every
    stage; the table shows the row."""
    from koop.study import LQG, Study, table_rows
    from taichi_cfd.datafile import open_episode

    _, out, _ = tiny_study
    d = json.loads((out / "summary.json").read_text())
    re60, k, demo = re60_copy(tiny_study, tmp_path)
    logged = []
    study = Study([("re60", k)], tmp_path, StudyOptions(lqg=True, near_base_snapshots=12), log=logged.append,
                  progress=False)
    row = run_on_pool(study, study.lqg, k, re60, demo)
    assert row["verdict"] in ("stabilised", "suppresses", "lift cancelled, wake still sheds", "does not suppress")
    with open_episode(re60 / "goal_base_re60.h5") as b, open_episode(re60 / "lqg" / "near_steps.h5") as e:
        assert b.attrs["kind"] == "base_flow" and len(e.u) == 12 and np.abs(e.u).max() <= 0.02 + 1e-12
        assert np.abs(e.snapshots[0] - b.snapshots[-1]).max() < 1e-5 * np.abs(b.snapshots[-1]).max()
        cd_base = float(b.cd[0])
    phase = json.loads((re60 / "lqg" / "loops" / "phase_0" / "summary.json").read_text())
    assert phase["cd_base"] == pytest.approx(cd_base) and phase["controller_ms_per_step"] > 0
    assert row["drag_share"]["median"] == pytest.approx((phase["cd_mean_reference"] - phase["cd_mean"])
                                                        / (phase["cd_mean_reference"] - cd_base))
    assert 0 <= row["bound_fraction"]["max"] <= 1 and row["u2_mean"]["min"] >= 0 and "controller_share" in row
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert {"re60_lqg_base", "re60_lqg_near_chirp", "re60_lqg_near_steps", "re60_lqg"} <= set(stages)
    logged.clear()
    assert run_on_pool(study, study.lqg, k, re60, demo) == row  # every stage cached
    assert not any(line.endswith("...") for line in logged), logged
    text = "\n".join(table_rows({**d, "re": {"60": {**d["re"]["60"], "controllers": {LQG[0]: row}}}}))
    assert f"| 60 | {LQG[1]} | {row['verdict']} |" in text


def test_study_options_refuse_what_cannot_run(tmp_path):
    with pytest.raises(ConfigError, match="at least one sensor"):
        StudyOptions(sweep_x=())
    with pytest.raises(ConfigError, match="aggregate_lr"):
        StudyOptions(aggregate_lr=(0.0,))
    with pytest.raises(ConfigError, match="closed form"):
        StudyOptions(aggregate_model="hdmd", aggregate_lr=(1e-3,))
    with pytest.raises(ConfigError, match="aggregate_model"):
        StudyOptions(aggregate_model="vbf")
    with pytest.raises(ConfigError, match="aggregate_goals"):
        StudyOptions(aggregate_goals=("re45", "re45"))
    with pytest.raises(ConfigError, match="aggregate_goals"):
        StudyOptions(aggregate_goals=("steady",))
    with pytest.raises(ConfigError, match="resolution"):
        StudyOptions(resolution=(5,))
    r = runner.invoke(app, ["study", "--configs", "configs/tiny.toml,configs/tiny.toml", "--out", "runs/never"])
    assert r.exit_code == 2 and "same Reynolds number" in r.output
    (tmp_path / "r.toml").write_text("[study]\nlever_re = [60]\n")
    r = runner.invoke(app, ["study", "--recipe", str(tmp_path / "r.toml"), "--configs", "configs/tiny.toml", "--out",
                            "runs/never"])
    assert r.exit_code == 2 and "lever_re (60.0,) names a Reynolds number no config has" in r.output


def test_a_study_recipe_is_checked_like_the_flags_and_the_command_line_wins(tmp_path):
    """``koop study --recipe``: a key that is no field, a value its field refuses, a file with another table or
    none are refused with the file named; an option given on the command line wins over the file's."""
    def study(text: str, *flags: str):
        (tmp_path / "r.toml").write_text(text)
        return runner.invoke(app, ["study", "--recipe", str(tmp_path / "r.toml"), *flags, "--out", "runs/never"])

    r = study("[study]\nrounds = 3\n")
    assert r.exit_code == 2 and "[study] has no field 'rounds'" in r.output and "aggregate_rounds" in r.output
    r = study("[study]\naggregate-rounds = -1\n")
    assert r.exit_code == 2 and "aggregate_rounds = -1 must be a whole number >= 0" in r.output
    r = study("[demo]\nseeds = 2\n")
    assert r.exit_code == 2 and "must hold one [study] table" in r.output
    r = study("[study\n")
    assert r.exit_code == 2 and "not valid TOML" in r.output
    r = runner.invoke(app, ["study", "--recipe", str(tmp_path / "none.toml"), "--out", "runs/never"])
    assert r.exit_code == 2 and "none.toml does not exist" in r.output
    # the list reaches the study's own check; the command line's --configs wins over the file's
    r = study('[study]\nconfigs = ["configs/tiny.toml", "configs/tiny.toml"]\nlever-re = [60]\n', "--configs",
              "configs/tiny.toml")
    assert r.exit_code == 2 and "lever_re (60.0,) names a Reynolds number no config has" in r.output
    r = study('[study]\nconfigs = ["configs/tiny.toml", "configs/tiny.toml"]\n')
    assert r.exit_code == 2 and "same Reynolds number" in r.output
    # the shipped recipe: every option and --set accepted (on the tiny config twice, refused only for the Re)
    r = runner.invoke(app, ["study", "--recipe", "configs/study.toml", "--configs", "configs/tiny.toml,configs/tiny.toml",
                            "--out", "runs/never"])
    assert r.exit_code == 2 and "same Reynolds number" in r.output


def test_the_shipped_recipe_resolves_to_the_study_it_ran():
    """configs/study.toml through the [study] section gives exactly the run_study arguments of the study it ran:
    the old 30-option command line's (measured before the levers moved into the recipe) and the levers added since
    (centre, held_out, repeats, same_data); a command-line option wins, --set after."""
    from koop.study_config import StudyConfig, read_recipe

    c = StudyConfig.from_table(read_recipe("configs/study.toml"), "configs/study.toml")
    assert c.configs == ("configs/re60.toml", "configs/re80.toml", "configs/re100.toml") and c.out == "runs/study"
    assert c.set == ("model.delays=8", "mpc.r=30", "mpc.disturbance=true", "train.epochs=2")
    kw = c.study_options()
    assert kw.pop("demo") == {"goal": "base", "starts": 3, "control_steps": 400, "validate_cells": 20, "windows": 10,
                              "campaign_scale": 0.5, "unforced_epochs": 3, "baselines": False}
    assert StudyOptions(**kw) == StudyOptions(
        sweep_x=(1.32, 2.14, 3.0, 3.78), sweep_gain=(-0.8, 0.4, 0.8, 1.6), sweep_steps=300, seeds=1,
        seed_re=(60.0, 100.0), lever_re=(), baselines_re=(), resolution=(), resolution_t=200.0, expert_epochs=0,
        aggregate_rounds=8, aggregate_lr=(), aggregate_model="hdmd", aggregate_goals=(), aggregate_mpc="rounds",
        aggregate_expert=False, aggregate_weight=1, bound=None, lqg=True, near_base_snapshots=30, centre=True,
        held_out=True, repeats=3, same_data=True)
    assert all(type(v) is float for v in (*kw["sweep_x"], *kw["sweep_gain"], *kw["seed_re"], kw["resolution_t"]))
    given = StudyConfig.from_table(read_recipe("configs/study.toml"), "configs/study.toml", set=["train.epochs=3"],
                                   configs=["configs/re100.toml"], starts=2, control_steps=100, seeds=3, out="runs/x")
    assert (given.configs, given.set[-2:], given.starts, given.control_steps, given.seeds, given.out) == (
        ("configs/re100.toml",), ("train.epochs=2", "train.epochs=3"), 2, 100, 3, "runs/x")
    assert StudyConfig.from_table({}).study_options() == {**StudyConfig().study_options()}  # no recipe: the defaults
    assert StudyConfig().study_options()["demo"]["goal"] == "base" and StudyConfig().configs[2] == "configs/re100.toml"


def test_the_shipped_probe_recipe_names_the_rake_the_docs_measured():
    """configs/study_probes.toml: the probe row's four points resolve to the grid nodes of the Re 80 run in the
    docs (x = 1.02, 2.35, 3.67, 4.99 D on y = 3 / 63 D), no full-field aggregation (its rounds start from the
    campaign and the P-law run), the demo's sets as study.toml's."""
    from koop.config import load
    from koop.probe_study import probe_points
    from koop.study_config import StudyConfig, read_recipe

    c = StudyConfig.from_table(read_recipe("configs/study_probes.toml"), "configs/study_probes.toml")
    base = StudyConfig.from_table(read_recipe("configs/study.toml"), "configs/study.toml")
    kw = c.study_options()
    assert c.set == (*base.set, "probe_mpc.channel=uv") and kw["demo"] == base.study_options()["demo"]
    assert (kw["aggregate_rounds"], kw["probe_rounds"], kw["probe_dither"], kw["held_out"], kw["repeats"]) == (
        0, 24, 0.02, True, 2)
    xy = probe_points(load(c.configs[0]).sim.observation, kw["probes"])
    np.testing.assert_allclose(xy, [[-2 + 12 * j / 127, 3 / 63] for j in (32, 46, 60, 74)], atol=1e-12)


RECIPE_REFUSALS = [  # (what the file holds, or a folder / non-UTF-8 bytes; the one line it gets)
    ("folder", "is a folder: give a TOML file holding one [study] table, e.g. --recipe configs/study.toml"),
    (b"[study]\nseeds = 2  # caf\xe9\n", "is not UTF-8 text (byte 0xe9 on line 2): save it as UTF-8, as TOML requires"),
    ("[[study]]\nseeds = 2\n[[study]]\nseeds = 3\n",
     ": [[study]] is an array of tables (2 of them here): write one [study] table, each key once"),
    ('[study]\nset = "train.epochs=1"\n',
     ': [study] set = "train.epochs=1" must be a list of strings, e.g. set = ["train.epochs=1"]'),
    ("[study]\nseeds = true\n", ": [study] seeds = true must be a whole number, e.g. seeds = 3 (true/false are for "
                                "the switches baselines, aggregate_expert, centre, held_out, same_data and lqg)"),
    ("[study]\nseeds = false\n", ": [study] seeds = false must be a whole number"),
    ("[study]\ncampaign_scale = true\n", ": [study] campaign_scale = true must be a number, e.g. campaign_scale = 0.5"),
    ('[study]\nseeds = "3"\n', ': [study] seeds = "3" must be a whole number, e.g. seeds = 3'),
    ("[study]\nseeds = 2.0\n", ": [study] seeds = 2.0 must be a whole number"),
    ('[study]\naggregate_rounds = "8"\n', ': [study] aggregate_rounds = "8" must be a whole number'),
    ("[study]\nsweep_gain = [0.4, true]\n", ": [study] sweep_gain = [0.4, true]: each must be a number"),
    ("[study]\ngoal = 45\n", ': [study] goal = 45 must be a string in quotes, e.g. goal = "base"'),
    ("[study]\nbaselines = 1\n", ": [study] baselines = 1 must be true or false"),
    ("[study]\nrounds = 8\n", ": [study] has no field 'rounds' (did you mean aggregate_rounds?); known: configs, set, "
                              "out, goal, starts, control_steps,"),
    ("[study]\nseeds = 2\nseeds-re = [60]\n", "[study] has no field 'seeds-re' (did you mean seed_re?)"),
    ("[study]\nsweep_x = [2]\nsweep-x = [3]\n", "[study] gives sweep_x twice (as sweep_x and sweep-x): keep one"),
    ("[study]\nseeds = 0\n", ": study: seeds = 0 must be a whole number >= 1"),
    ('[study]\naggregate_model = "vbf"\n', ": study: aggregate_model = 'vbf' is not koopman or hdmd"),
    ('[study]\nconfigs = []\n', ": study: configs is empty: give at least one config file"),
    ("seeds = 2\n[study]\n", "must hold one [study] table and nothing else (it has ['seeds', 'study'])"),
    ("study = 3\n", ": study = 3 is a value, not a table: write one [study] table"),
    ("[study]\nrepeats = 3\n", ": study: repeats = 3 repeats the rounds from other starts: set held_out = true"),
    ("[study]\nrepeats = 0\n", ": study: repeats = 0 must be a whole number >= 1"),
    ('[study]\ncentre = true\ngoal = "re45"\naggregate_model = "hdmd"\n',
     ': study: centre = true fits the rounds about the base flow: it needs goal = "base"'),
    ("[study]\ncentre = true\n", ': study: centre = true refits the rounds\' delay model: it needs aggregate_model = "hdmd"'),
]


@pytest.mark.parametrize("content,message", RECIPE_REFUSALS, ids=[str(i) for i in range(len(RECIPE_REFUSALS))])
def test_a_bad_recipe_is_refused_in_one_line_naming_the_file_and_what_to_give(content, message, tmp_path, monkeypatch):
    """Each refusal of the recipe file: exit code 2, one line (a ConfigError, no traceback) naming the file, what it
    holds and what to write instead; the library gives the same message (``read_recipe``, ``StudyConfig``)."""
    from koop.study_config import StudyConfig, read_recipe

    monkeypatch.setattr("koop.study.run_study", lambda *a, **k: pytest.fail("a refused recipe reached the study"))
    path = tmp_path / "r.toml"
    if content == "folder":
        path.mkdir()
    else:
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    r = runner.invoke(app, ["study", "--recipe", str(path), "--out", str(tmp_path / "never")])
    assert r.exit_code == 2 and (r.exception is None or isinstance(r.exception, SystemExit)), r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert r.output.startswith(f"config error: recipe {path}") and message in r.output.replace("\n", ""), r.output
    with pytest.raises(ConfigError, match="^recipe ") as e:
        StudyConfig.from_table(read_recipe(path), path)
    assert message in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "never").exists()
