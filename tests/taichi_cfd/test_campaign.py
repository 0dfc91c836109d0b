"""Campaigns on a Dask LocalCluster: expansion, manifest resume, a worker killed mid-episode."""

import os
import signal
import threading
import time

import pytest

from taichi_cfd.campaign import EpisodeSpec, expand, read_manifest, run_campaign, run_campaigns
from taichi_cfd.config import ConfigError, load_config
from taichi_cfd.datafile import open_episode


def test_generator_expands_kinds_amplitudes_seeds_and_refuses_repeats():
    specs = expand({"snapshots": 10, "generate": {"kinds": ["chirp", "steps"], "amplitudes": [0.5], "seeds": [1, 2]}})
    assert [s.name for s in specs] == ["chirp_a0.5_s1", "chirp_a0.5_s2", "steps_a0.5_s1", "steps_a0.5_s2"]
    assert specs[1].changes == {"sim.snapshots": 10, "forcing.kind": "chirp", "forcing.amplitude": 0.5, "forcing.seed": 2}
    with pytest.raises(ConfigError, match="repeat"):
        expand({"episodes": [{"name": "a"}, {"name": "a"}]})
    with pytest.raises(ConfigError, match="no episodes"):
        expand({})


def _base():
    return load_config("configs/tiny.toml", ["sim.warmup_min=10", "sim.warmup_max=12", "sim.checkpoint_every=4",
                                             "solver.threads=1"])


SPECS = [EpisodeSpec(f"e{i}", {"sim.snapshots": 16, "forcing.kind": "steps", "forcing.seed": i}) for i in range(3)]


def test_campaign_kill_a_worker_mid_episode_then_resume_skips_finished(tmp_path):
    """3 episodes on 2 workers; the worker running e0 is killed after its first checkpoint: the
    scheduler retries it, the manifest ends complete, every file is valid and whole."""
    out = tmp_path / "c"
    killed = []

    def killer():
        ck = out / "e0.h5.ckpt.npz"
        t0 = time.time()
        while time.time() - t0 < 240 and not ck.exists():
            time.sleep(0.05)
        pid_file = out / ".running" / "e0.pid"
        if ck.exists() and pid_file.exists():
            pid = int(pid_file.read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    m = run_campaign(_base(), SPECS, out, workers=2, progress=False, log=lambda *_: None)
    th.join(timeout=5)
    assert killed, "the worker was not killed mid-episode"
    assert all(e["status"] == "done" for e in m.episodes.values()), m
    assert m.episodes["e0"]["resumed"] and m.episodes["e0"]["worker_pid"] != killed[0]
    for e in m.episodes.values():
        with open_episode(e["path"]) as ep:
            assert not ep.truncated and len(ep.u) == 16 and ep.attrs["content_hash"] == e["content_hash"]
    # an uninterrupted run of the same episode gives the same bits
    m2 = run_campaign(_base(), SPECS[:1], tmp_path / "c2", workers=1, progress=False, log=lambda *_: None)
    assert m2.episodes["e0"]["content_hash"] == m.episodes["e0"]["content_hash"]
    # re-running skips every finished episode
    t0 = time.time()
    again = run_campaign(_base(), SPECS, out, workers=2, progress=False, log=lambda *_: None)
    assert time.time() - t0 < 10 and again.episodes["e1"]["wall_s"] == m.episodes["e1"]["wall_s"]
    assert read_manifest(out)["episodes"].keys() == {"e0", "e1", "e2"}


def test_two_campaigns_on_one_pool_keep_their_own_folders_and_manifests(tmp_path):
    """``run_campaigns`` (the demo's held-out and training sets at once): the same episode in both folders is
    two tasks and two files with the same bits, each manifest lists only its own episodes, and a rerun skips
    them all."""
    groups = [(SPECS[:1], tmp_path / "a"), (SPECS[:2], tmp_path / "b")]
    a, b = run_campaigns(_base(), groups, workers=2, progress=False, log=lambda *_: None)
    assert a.episodes.keys() == {"e0"} and b.episodes.keys() == {"e0", "e1"}
    assert read_manifest(tmp_path / "a")["episodes"].keys() == {"e0"}
    assert [p.parent for p in a.files()] == [tmp_path / "a"] and {p.parent for p in b.files()} == {tmp_path / "b"}
    assert a.episodes["e0"]["content_hash"] == b.episodes["e0"]["content_hash"]
    assert all(e["status"] == "done" for e in b.episodes.values())
    t0 = time.time()
    again = run_campaigns(_base(), groups, workers=2, progress=False, log=lambda *_: None)
    assert time.time() - t0 < 10 and again[1].episodes["e1"]["wall_s"] == b.episodes["e1"]["wall_s"]


def test_campaign_on_a_scheduler_and_worker_started_as_separate_processes(tmp_path):
    """As on a cluster: `dask scheduler` and `dask worker` are their own processes (the dask CLI),
    and the campaign is submitted to the scheduler's address."""
    import json
    import shutil
    import subprocess
    import sys

    dask = shutil.which("dask") or pytest.skip("the dask command is not on PATH")
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}  # the worker unpickles koop's task functions
    procs = [subprocess.Popen([dask, "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                               "--dashboard-address", ":0", "--no-show"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)]
    try:
        t0 = time.time()
        while not sched_file.exists() and time.time() - t0 < 60:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                       "--no-nanny", "--dashboard-address", ":0"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, env=env))
        from dask.distributed import Client

        with Client(address) as c:
            c.wait_for_workers(1, timeout=120)
            worker_pids = set(c.run(os.getpid).values())
        m = run_campaign(_base(), SPECS[:2], tmp_path / "c", scheduler=address, progress=False, log=lambda *_: None)
        assert all(e["status"] == "done" for e in m.episodes.values())
        assert {e["worker_pid"] for e in m.episodes.values()} <= worker_pids  # ran in the separate worker
        assert os.getpid() not in worker_pids and sys.executable
        local = run_campaign(_base(), SPECS[:1], tmp_path / "local", workers=1, progress=False, log=lambda *_: None)
        assert local.episodes["e0"]["content_hash"] == m.episodes["e0"]["content_hash"]  # the same bits
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)


def test_a_diverging_episode_is_recorded_failed_once_and_the_others_finish(tmp_path):
    """A divergence is deterministic: run_one records it (its own entry, with the worker's pid and
    the message) instead of raising, so Dask does not rerun it from scratch; the other episode goes on."""
    blow = EpisodeSpec("blow", {"sim.snapshots": 16, "forcing.kind": "constant", "forcing.amplitude": 30.0,
                                "forcing.u_max": 30.0})
    m = run_campaign(_base(), [blow, SPECS[0]], tmp_path / "c", workers=1, progress=False, log=lambda *_: None)
    e = m.episodes["blow"]
    assert e["status"] == "failed" and "diverged" in e["error"] and "worker_pid" in e, e
    assert m.episodes["e0"]["status"] == "done"
    assert not (tmp_path / "c" / "blow.h5").exists()  # no NaN data file
