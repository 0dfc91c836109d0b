"""The wake under control beside the uncontrolled one: the cross-stream momentum of a closed loop's last snapshot
and of its uncontrolled reference's (the same start, the same interval), on the observation grid, one row each.

    python docs/scripts/wake_figure.py RUN_FOLDER OUT.png [TITLE]

RUN_FOLDER is a `koop mpc` / `koop pcontrol` run (its summary.json names the episode and the reference). The README's
figure: the Re 100 study's picked round from phase 0 (runs/one/re100/aggregate_hdmd_centred_held/mpc_plain/phase_0).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def last_field(path: str, channel: str = "my") -> tuple[np.ndarray, float, list[float]]:
    """(field (H, W), its time, the grid's extent [x0, x1, y0, y1]) of an episode's last snapshot."""
    from taichi_cfd.datafile import open_episode

    with open_episode(path) as ep:
        c = list(ep.channels).index(channel)
        return np.asarray(ep.snapshots[-1, c]), float(ep.t[-1]), [float(v) for v in ep.attrs["grid_extent"]]


def main(run: str, out: str, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = json.loads((Path(run) / "summary.json").read_text())
    (ref, t, ext), (ctl, _, _) = last_field(s["reference"]), last_field(s["episode"])
    lim = float(np.abs(ref).max())
    fig, axes = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True, constrained_layout=True)
    for ax, f, label in ((axes[0], ref, "uncontrolled"),
                         (axes[1], ctl, f"MPC: residual ratio {s['residual_ratio']:.2f}, lift ratio "
                                        f"{s['lift_ratio']:.2f}, drag share {100 * s['drag_share']:.0f} %")):
        im = ax.imshow(f, origin="lower", extent=ext, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="equal")
        ax.add_patch(plt.Circle((0, 0), 0.5, color="0.6"))
        ax.set_ylabel("y / D")
        ax.set_title(label, fontsize=9, loc="left")
    axes[1].set_xlabel("x / D")
    fig.colorbar(im, ax=axes, shrink=0.7, pad=0.02, label="cross-stream momentum")
    fig.suptitle(title or f"the wake at t = {t:.0f} D/U after the start", fontsize=10)
    fig.savefig(out, dpi=120)
    return Path(out)


if __name__ == "__main__":
    print(main(*sys.argv[1:4]))
