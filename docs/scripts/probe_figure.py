"""The residual ratio of MPC from probes against the number of probes, one line per placement.

    python docs/scripts/probe_figure.py OUT.png PLACEMENT:COUNT=RUN_FOLDER ... [--full VALUE] [--title TITLE]

Each RUN_FOLDER is a `koop mpc probes` run: one start (its summary.json) or several (`--starts N`: its spread.json,
of which the worst phase is plotted, with the median as a marker). ``--full`` draws the full-field MPC's residual
ratio at the same Re as a line; the uncontrolled wake is 1. Control from probes (docs/probes.md): the figure of
its placement table.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path


def residual(folder: str) -> tuple[float, float]:
    """(worst, median) residual ratio of a run folder over its start phases (one start: both the same)."""
    f = Path(folder)
    if (f / "spread.json").exists():
        s = json.loads((f / "spread.json").read_text())["spread"]["residual_ratio"]
        return float(s["max"]), float(s["median"])
    r = float(json.loads((f / "summary.json").read_text())["residual_ratio"])
    return r, r


def main(argv: list[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, rest, full, title = Path(argv[0]), argv[1:], None, "MPC from probes"
    lines: dict[str, list[tuple[int, float, float]]] = defaultdict(list)
    while rest:
        arg = rest.pop(0)
        if arg in ("--full", "--title"):
            value = rest.pop(0)
            full, title = (float(value), title) if arg == "--full" else (full, value)
            continue
        key, folder = arg.split("=", 1)
        placement, count = key.split(":")
        lines[placement].append((int(count), *residual(folder)))
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for placement, pts in lines.items():
        pts.sort()
        n = [p[0] for p in pts]
        line, = ax.plot(n, [p[1] for p in pts], "o-", label=f"{placement} (worst phase)")
        ax.plot(n, [p[2] for p in pts], "x", color=line.get_color(), alpha=0.6)
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":", label="uncontrolled")
    ax.axhline(0.3, color="0.3", lw=0.8, ls="--", label="suppresses (<= 0.3)")
    if full is not None:
        ax.axhline(full, color="k", lw=1.0, label=f"full-field MPC ({full:.3g})")
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted({p[0] for pts in lines.values() for p in pts}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel("probes")
    ax.set_ylabel("residual ratio (last 100 intervals)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(main(sys.argv[1:]))
