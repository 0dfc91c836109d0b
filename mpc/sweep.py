"""``koop pcontrol sweep``: the P-law at every (sensor x, gain K) pair, as a Dask campaign.

Each case is one closed-loop episode (sensor at (x, y_probe), u = clip(K v / U, +-u_max)) from
the same start, run by ``taichi_cfd.campaign`` (a LocalCluster by default, resumable: a case
whose file is finished is not re-run). The maps are the lift and the residual ratio of each case
against the shared uncontrolled reference, over the last 100 intervals; a case suppresses when
both are small (``mpc.config.verdict``: lift <= 0.2 and residual <= 0.3), and the best case is the
one nearest to that: the smallest max(lift / 0.2, residual / 0.3), so that neither a case that
amplifies the lift nor one that leaves the wake shedding wins on one ratio alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpc.config import CALMED, CRITERION, D_STAR, SUPPRESSED, PControlConfig, margin
from mpc.loop import checked_start, loop_config, metrics, reference_run
from mpc.pcontrol import check_probe
from taichi_cfd.campaign import EpisodeSpec, run_campaign
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import DataFileError, write_json_atomic
from taichi_cfd.figures import save_figure
from taichi_cfd.pool import check_workers

# matplotlib is imported in sweep_figure: the sweep's runs and numbers need no figure


def parse_range(text: str, name: str) -> np.ndarray:
    """'a:b:step' (b included) or 'v1,v2,...' -> values."""
    try:
        if ":" in text:
            a, b, st = (float(v) for v in text.split(":"))
            if st <= 0 or b < a:
                raise ValueError
            return np.round(np.arange(a, b + st / 2, st), 10)
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ConfigError(f"--{name} {text!r}: give start:stop:step (stop included, step > 0) or a comma list") from None


def run_sweep(cfg: Config, pc: PControlConfig, start: Path, xs: np.ndarray, gains: np.ndarray,
              out_dir: Path, y: float = D_STAR[1], scheduler: str | None = None, workers: int | None = None,
              progress: bool = True, log=print) -> dict:
    out_dir = Path(out_dir)
    check_workers(workers)
    for x in xs:
        check_probe(cfg, (float(x), y))
    start = checked_start(cfg, start, progress)
    probes = list(cfg.observation.probes)
    substeps = cfg.flow.units.steps(cfg.sim.snapshot_interval) if pc.every_step else 1
    specs = []
    for x in xs:
        xy = (float(x), float(y))
        pr = probes + ([xy] if xy not in probes else [])
        for k in gains:
            sets = {"sim.snapshots": pc.steps, "sim.initial": str(start), "forcing.kind": "none",
                    "observation.probes": [list(p) for p in pr]}
            law = {"kind": "pcontrol", "probe": list(xy), "gain": float(k), "u_max": pc.u_max}
            if substeps > 1 or pc.lag:  # only then, so that a plain case's key names only what it uses
                law.update(substeps=substeps, lag=pc.lag)
            specs.append(EpisodeSpec(f"x{x:g}_K{k:+g}", sets, law))
    lc = loop_config(cfg, start, pc.steps)
    ref = reference_run(lc, out_dir / "reference", progress)
    m = run_campaign(cfg, specs, out_dir / "cases", scheduler=scheduler, workers=workers, progress=progress, log=log)
    lift, res = np.full((len(xs), len(gains)), np.nan), np.full((len(xs), len(gains)), np.nan)
    for i, x in enumerate(xs):
        for j, k in enumerate(gains):
            e = m.episodes[f"x{x:g}_K{k:+g}"]
            if e["status"] == "done":
                r = metrics(Path(e["path"]), ref)
                lift[i, j], res[i, j] = r["lift_ratio"], r["residual_ratio"]
    if np.isnan(res).all():
        raise DataFileError(f"{out_dir / 'cases' / 'manifest.json'}: no case finished; run the same command again")
    ok = (lift <= SUPPRESSED) & (res <= CALMED)
    best = best_case(res, lift)
    summary = {"re": cfg.flow.re, "x": xs.tolist(), "gain": gains.tolist(), "y": y, "lift_ratio": lift.tolist(),
               "residual_ratio": res.tolist(), "cases": int(lift.size), "suppressing_cases": int(ok.sum()),
               "best_case": {"x": float(xs[best[0]]), "gain": float(gains[best[1]]), "lift_ratio": float(lift[best]),
                             "residual_ratio": float(res[best])},
               "suppressing_gain_range_by_x": {f"{x:g}": ([float(gains[ok[i]].min()), float(gains[ok[i]].max())]
                                                         if ok[i].any() else None) for i, x in enumerate(xs)},
               "steps": pc.steps, "every_step": pc.every_step, "lag": pc.lag, "reference": str(ref), "out": str(out_dir)}
    summary["figure"] = str(sweep_figure(summary, out_dir / "sweep_map.png"))
    write_json_atomic(out_dir / "sweep.json", summary)
    return summary


def best_case(res: np.ndarray, lift: np.ndarray) -> tuple[int, int]:
    """(i, j) of the case nearest to suppressing: the smallest margin max(lift / 0.2, residual / 0.3)
    (<= 1 exactly when it suppresses, ``mpc.config.verdict``), the residual ratio breaking ties; NaN: not done."""
    near = np.nan_to_num(margin(lift, res), nan=np.inf)
    order = np.lexsort((np.nan_to_num(res, nan=np.inf).ravel(), near.ravel()))
    return np.unravel_index(int(order[0]), res.shape)


def sweep_figure(s: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ks = np.array(s["x"]), np.array(s["gain"])
    maps = [("lift_ratio", "lift ratio", SUPPRESSED)]
    if "residual_ratio" in s:
        maps.append(("residual_ratio", "residual ratio", CALMED))
    fig, axes = plt.subplots(1, len(maps), figsize=(6.5 * len(maps), 4), squeeze=False)
    for ax, (key, label, level) in zip(axes[0], maps):
        z = np.array(s[key], float)
        im = ax.pcolormesh(ks, xs, np.clip(z, 0, 2), shading="nearest", cmap="viridis", vmin=0, vmax=2)
        if len(xs) > 1 and len(ks) > 1 and np.isfinite(z).sum() > 3:
            ax.contour(ks, xs, z, levels=[level], colors="w", linewidths=1.5)
        ax.plot([0.4], [D_STAR[0]], "r*", ms=12, label="paper: d*, K = 0.4")
        b = s["best_case"]
        ax.plot([b["gain"]], [b["x"]], "wo", mfc="none", ms=12, label="best: min max(lift / 0.2, residual / 0.3)")
        ax.set(xlabel="gain K", ylabel="sensor x / D", title=f"Re {s['re']:g}: {label} (white: {level:g})")
        fig.colorbar(im, ax=ax, label=f"{label} against uncontrolled")
        ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, path, dpi=130, bbox_inches="tight")


def summary_rows(r: dict) -> list[tuple]:
    """(quantity, value, reference, note) rows of a ``run_sweep`` result."""
    b = r["best_case"]
    return [("cases", r["cases"], None, f"Re {r['re']:g}, {r['steps']} intervals each"),
            ("suppressing cases", r["suppressing_cases"], None, CRITERION),
            ("best case", f"x = {b['x']:g} D, K = {b['gain']:g}", None,
             f"residual ratio {b.get('residual_ratio', float('nan')):.3f}, lift ratio {b['lift_ratio']:.3f}"),
            ("map", r["figure"], None, "")]
