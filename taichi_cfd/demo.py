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

import numpy as np

from taichi_cfd import validate as v
from taichi_cfd.config import Config
from taichi_cfd.datafile import open_episode
from taichi_cfd.episode import run_episode
from taichi_cfd.show import channels_figure, vorticity_gif
from taichi_cfd.signals import blockage_epsilon
from taichi_cfd.solver import Solver


def write_json_atomic(path: Path, obj: dict) -> None:
    """Write JSON to a temp file in the same folder, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=float)
    os.replace(tmp, path)


def vorticity_figure(solver: Solver, hist: dict, path: Path, title: str) -> Path:
    """Vorticity of the final state above the lift and drag histories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = solver.geometry
    rho, ux, uy = solver.fields()
    u = solver.units.u_lu
    wz = (np.gradient(uy, g.h, axis=0) - np.gradient(ux, g.h, axis=1)) / u  # (nx, ny), U/D
    wz[~g.fluid] = np.nan
    x0, x1 = g.xs[0], g.xs[-1]
    y0, y1 = g.ys[0], g.ys[-1]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5), gridspec_kw={"height_ratios": [1.6, 1]})
    im = ax[0].imshow(wz.T, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r", vmin=-3, vmax=3)
    ax[0].add_patch(plt.Circle((0, 0), 0.5, color="0.3"))
    ax[0].set_xlabel("$x/D$")
    ax[0].set_ylabel("$y/D$")
    ax[0].set_title(title)
    fig.colorbar(im, ax=ax[0], label="$\\omega_z D/U$", shrink=0.8)
    ax[1].plot(hist["t"], hist["cl"], lw=0.8, label="$C_L$")
    ax[1].plot(hist["t"], np.array(hist["cd"]) - np.mean(hist["cd"][-200:]), lw=0.8, label="$C_D - \\overline{C_D}$")
    ax[1].set_xlabel("$t\\,U/D$")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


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
