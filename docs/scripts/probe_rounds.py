"""Rounds of data aggregation for MPC from probes, with `koop mpc probes` alone.

    python docs/scripts/probe_rounds.py OUT ROUNDS --config C --base BASE --start START [--dither 0.02] [--seed S]
        --data F ... (--probe X,Y ... | --qr N) [--set K=V ...]

Round j fits the probe model on the --data files plus the runs of rounds 0 .. j-1 and runs it once in closed loop
from START with `probe_mpc.dither` (seed S + j; U(-dither, dither) on every input), OUT/r{j}/episode.h5; that run
joins the data of round j + 1. Each round's own run is its score (its residual ratio, dither and all); a round is
picked on those runs, and then scored without dither from other phases (`koop mpc probes --starts 3` on the same
data). Rounds that exist are kept (rerun with more ROUNDS to continue). `probe_mpc.centre = true` throughout.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def main(argv: list[str]) -> None:
    out, rounds, rest = Path(argv[0]), int(argv[1]), argv[2:]
    opts: dict[str, list[str]] = {}
    while rest:
        key, value = rest.pop(0), rest.pop(0)
        opts.setdefault(key, []).append(value)
    dither, seed = opts.pop("--dither", ["0.02"])[0], int(opts.pop("--seed", ["0"])[0])
    data = list(opts.pop("--data"))
    fixed = ["--config", opts.pop("--config")[0], "--base", opts.pop("--base")[0], "--start", opts.pop("--start")[0],
             "--set", "probe_mpc.centre=true", "--quiet", "--json"]
    for key, values in opts.items():  # --probe / --qr / --set, passed on
        for v in values:
            fixed += [key, v]
    for j in range(rounds):
        run = out / f"r{j}"
        if not (run / "summary.json").exists():
            cmd = ["koop", "mpc", "probes", *fixed, "--out", str(run), "--set", f"probe_mpc.dither={dither}",
                   "--set", f"probe_mpc.dither_seed={seed + j}"]
            for f in data:
                cmd += ["--data", f]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        s = json.loads((run / "summary.json").read_text())
        drag = s.get("drag_share", float("nan"))  # absent where the base file gives no base-flow C_D
        print(f"round {j}: residual ratio {s['residual_ratio']:.3f}, lift ratio {s['lift_ratio']:.3f}, drag share "
              f"{drag:.3f}, mean u {s['u_mean']:+.4f}, {len(data)} files", flush=True)
        data.append(str(run / "episode.h5"))


if __name__ == "__main__":
    main(sys.argv[1:])
