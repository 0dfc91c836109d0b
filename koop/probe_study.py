"""MPC from probes in ``koop study`` (``[study] probes``): rounds of its own dithered closed loops, then the final
model from every reported phase - a row beside the full-field rows, the LQG and the P-laws, on the same data.

Repeat r of R (``repeats``): round j = 0 .. N - 1 (``probe_rounds``) fits the probe delay model (``mpc.probe_mpc``,
centred on the Re's base flow, the goal) on the study's data - the files the aggregation's final model was refitted
on (the campaign, the P-law run at d*, the rounds' runs), or without an aggregation the campaign and the P-law run -
plus rounds 0 .. j - 1's runs, and runs it once in closed loop with ``probe_mpc.dither`` = e (``probe_dither``; seed
1000 r + j) from the repeat's start (``held_out``: lead (2 r + 1) T / (4 N_phases), between the reported phases,
as the aggregation's repeat r); that run joins the data. The model refitted on all N runs then runs plain (no dither)
from every reported phase. Nothing is picked on any run: the round count, the probes and the weights come from the
recipe, so the table's phases chose nothing. Every round and the final spread are cached stages.

The probes are the recipe's points moved to the nearest nodes of the observation grid, where every episode's
snapshots give their values (``mpc.probe_mpc.nearest_nodes``): the model is fitted on episodes recorded before the
points were chosen, and the closed loops record them as probes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from learn.pipeline import expand_manifests, fitted_files
from mpc.config import parse_probe
from mpc.probe_mpc import nearest_nodes, run_probe_mpc
from mpc.spread import run_spread

PROBES = ("mpc_probes", "MPC from probes, after rounds of its own dithered runs")


def probe_points(obs, probes: tuple[str, ...]) -> np.ndarray:
    """(P, 2) grid nodes of the recipe's ``probes`` ("X,Y" in D, or d*, d*/2, 2d*)."""
    return nearest_nodes(obs, [parse_probe(p) for p in probes])


def start_files(folder: Path, aggregation: dict | None) -> list[Path]:
    """The episodes the rounds start from: those the aggregation's final model (seed 0, repeat 0) was refitted on,
    else the demo's campaign and its P-law run at d*."""
    if aggregation and aggregation.get("per_seed"):
        return expand_manifests(fitted_files(aggregation["per_seed"][0]["rounds"][-1]["model"]))
    return expand_manifests([folder / "campaign" / "manifest.json", folder / "pcontrol_dstar" / "episode.h5"])


def probe_rounds(stages, cfg, pc, files: list[Path], start: Path, base: Path, xy: np.ndarray, out: Path,
                 rounds: int, dither: float, seed: int, lead: float, tag: str, cache: Path,
                 progress: bool = True) -> tuple[list[dict], list[Path]]:
    """The rounds of one repeat (module docstring): each round's own run (residual, lift, drag share, mean u) and
    the files the final model is fitted on (``files`` and every round's episode)."""
    run_cfg = replace(cfg, sim=replace(cfg.sim, initial=str(start), lead=lead)) if lead else cfg
    done, data = [], list(files)
    for j in range(rounds):
        pj, run_dir = replace(pc, dither=dither, dither_seed=seed + j), out / f"round{j}"
        r = stages.run(f"{tag}_round{j}", {"probe_mpc": pj.__dict__, "probes": xy.tolist(), "lead": lead},
                       [*data, base, start], [run_dir / "summary.json"],
                       lambda pj=pj, run_dir=run_dir, data=tuple(data): run_probe_mpc(
                           run_cfg, pj, list(data), start, run_dir, base=base, probes=xy, progress=progress,
                           cache=cache, figures=False).to_dict(), code="control")
        done.append({"round": j, **{k: r.get(k) for k in ("residual_ratio", "lift_ratio", "drag_share", "u_mean",
                                                          "verdict")}, "out": str(run_dir)})
        data.append(run_dir / "episode.h5")
    return done, data


def probe_spread(stages, pool, cfg, pc, files: list[Path], start: Path, base: Path, xy: np.ndarray, out: Path,
                 starts: int, tag: str, cache: Path, progress: bool = True) -> dict:
    """The model fitted on ``files``, plain MPC from probes from the ``starts`` reported phases (a cached stage)."""
    return stages.run(tag, {"probe_mpc": pc.__dict__, "probes": xy.tolist(), "starts": starts},
                      [*files, base, start], [out / "spread.json"],
                      lambda: run_spread("probe_mpc", cfg, starts, start, out, pc=pc, files=files, base=base,
                                         probes=xy, progress=progress, scheduler=pool.address,
                                         cache=cache).to_dict(), code="control")
