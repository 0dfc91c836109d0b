"""``koop bench campaign``: wall time of N campaign episodes on Dask against N x one episode.

Every run is a real ``run_campaign`` (LocalCluster start, Taichi runtime per worker, files and
manifest) in a scratch folder, on random-step episodes of the config:

    one      1 episode, 1 worker x ``threads`` solver threads        -> t_1
    serial   N episodes, 1 worker x ``threads`` threads (one at a time) -> t_serial
    parallel N episodes, ``workers`` workers x 1 thread each            -> t_parallel

speed-up = N t_1 / t (> 1: the campaign beats N separate single-episode runs).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from taichi_cfd.campaign import EpisodeSpec, run_campaign
from taichi_cfd.config import ConfigError, load_config


def bench_campaign(config: str, episodes: int = 4, snapshots: int = 40, threads: int = 2, workers: int = 2,
                   initial: str | None = None, overrides: tuple[str, ...] = ()) -> dict:
    if min(episodes, snapshots, workers) < 1:
        raise ConfigError(f"episodes = {episodes}, snapshots = {snapshots} and workers = {workers} must be >= 1")
    if initial is not None and not Path(initial).is_file():
        raise ConfigError(f"initial = {initial}: no such file (koop sim writes one)")

    def run(n: int, threads_: int, workers_: int) -> float:
        sets = [f"solver.threads={threads_}", *overrides] + ([f"sim.initial='{initial}'"] if initial else [])
        base = load_config(config, sets)
        specs = [EpisodeSpec(f"b{i}", {"sim.snapshots": snapshots, "forcing.kind": "steps", "forcing.amplitude": 0.5,
                                       "forcing.seed": i}) for i in range(n)]
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            m = run_campaign(base, specs, Path(tmp) / "c", workers=workers_, progress=False, log=lambda *_: None)
            wall = time.perf_counter() - t0
        bad = m.unfinished()
        if bad:
            raise RuntimeError(f"campaign episodes {bad} did not finish")
        return wall

    t1 = run(1, threads, 1)
    ts = run(episodes, threads, 1)
    tp = run(episodes, 1, workers)
    return {"config": config, "episodes": episodes, "snapshots": snapshots, "threads": threads, "workers": workers,
            "one_episode_s": t1, "serial_s": ts, "parallel_s": tp, "n_times_one_s": episodes * t1,
            "speedup_serial": episodes * t1 / ts, "speedup_parallel": episodes * t1 / tp}


def table(r: dict, episodes: int, snapshots: int, workers: int) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """(columns, rows) of a ``bench_campaign`` result."""
    return (("run", "workers x threads", "wall [s]", f"{episodes} x one episode / wall"),
            [("one episode", f"1 x {r['threads']}", f"{r['one_episode_s']:.1f}", "-"),
             (f"{episodes} episodes, serial", f"1 x {r['threads']}", f"{r['serial_s']:.1f}", f"{r['speedup_serial']:.2f}"),
             (f"{episodes} episodes, parallel", f"{workers} x 1", f"{r['parallel_s']:.1f}", f"{r['speedup_parallel']:.2f}")])
