"""``koop demo``: every stage that exists so far, on the quick config.

1. validation: DFG 2D-1 at a coarse resolution against Schafer & Turek (1996);
2. data: an unforced episode (warm-up into developed shedding, then snapshots; its St and
   C_D are the solver's summary) and a forced one (the config's forcing, e.g. the chirp)
   that continues from the unforced final state; for each, a figure of the channels of
   the last snapshot and a vorticity animation with the input beneath.

Writes ``summary.json`` and the figures under the run folder.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from taichi_cfd import validate as v
from taichi_cfd.config import Config
from taichi_cfd.datafile import open_episode
from taichi_cfd.episode import run_episode
from taichi_cfd.show import channels_figure, vorticity_gif
from taichi_cfd.signals import blockage_epsilon


def write_json_atomic(path: Path, obj: dict) -> None:
    """Write JSON to a temp file in the same folder, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=float)
    os.replace(tmp, path)


def run_demo(cfg: Config, out_dir: Path, validate_cells: int = 20, progress: bool = True) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    wall = {}
    t0 = time.perf_counter()
    val = v.dfg1(validate_cells, 0.05, t_max=150.0, tol=5e-4, progress=progress)
    v.plot(val, out_dir / "dfg1.png")
    wall["validation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    unforced_cfg = replace(cfg, forcing=replace(cfg.forcing, kind="none"))
    unforced = run_episode(unforced_cfg, out_dir / "unforced.h5", progress=progress)
    wall["sim_unforced"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # the forced episode continues from the developed wake of the unforced one
    forced_cfg = replace(cfg, sim=replace(cfg.sim, initial=str(out_dir / "unforced.h5")))
    forced = run_episode(forced_cfg, out_dir / "forced.h5", progress=progress)
    wall["sim_forced"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    for name in ("unforced", "forced"):
        with open_episode(out_dir / f"{name}.h5") as ep:
            channels_figure(ep, ep.snapshots.shape[0] - 1, out_dir / f"{name}_channels.png")
            vorticity_gif(ep, out_dir / f"{name}_vorticity.gif")
    wall["figures"] = time.perf_counter() - t0
    eps = blockage_epsilon(cfg.flow.blockage, unforced["cd_mean"])
    solver = {"re": cfg.flow.re, "st": unforced["st"], "st_corrected": unforced["st"] / (1 + eps),
              "cd_mean": unforced["cd_mean"], "cl_amplitude": unforced["cl_amplitude"], "mlups": unforced["mlups"]}
    summary = {"solver": solver, "validation": {k: x for k, x in val.items() if not k.startswith("_")},
               "data": {"unforced": unforced, "forced": forced}, "wall_s": wall, "config": cfg.to_dict()}
    write_json_atomic(out_dir / "summary.json", summary)
    return summary
