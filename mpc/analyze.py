"""``koop mpc analyze``: which wake point's y-velocity do the MPC inputs follow, and with what gain?

Over every observation-grid point (x, y) behind the cylinder and every lag l = 0..L intervals,
the correlation of u_k with v_{k-l}(x, y) over the controlled intervals; at the best point and
lag (the smallest lag among near-ties), K of u = K v / U by least squares on the fluctuations
(K = cov(u, v) / var(v), the regression slope that goes with the correlation; on the centreline,
where v averages to ~0, it is the fit of the P-law itself). v = my / rho (or the uy channel).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpc.config import REAR
from mpc.figures import inputs_figure
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic


def v_field(snapshots: np.ndarray, channels: list[str]) -> np.ndarray:
    """(N, H, W) y-velocity / U from the snapshot channels."""
    if "uy" in channels:
        return snapshots[:, channels.index("uy")]
    if "my" in channels and "rho" in channels:
        return snapshots[:, channels.index("my")] / snapshots[:, channels.index("rho")]
    raise DataFileError(f"the run's channels {channels} hold no y-velocity (need uy, or my and rho)")


def correlate(u: np.ndarray, v: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """corr (L + 1, H, W) of u_k with v_{k-l}, and the slopes cov / var (L + 1, H, W); u (N,), v (N, H, W)."""
    n = len(u)
    corr = np.zeros((max_lag + 1, *v.shape[1:]))
    gain = np.zeros_like(corr)
    for lag in range(max_lag + 1):
        uu, vv = u[lag:], v[: n - lag]
        du, dv = uu - uu.mean(), vv - vv.mean(0)
        den = np.sqrt((du**2).sum() * (dv**2).sum(0))
        corr[lag] = np.where(den > 0, (du[:, None, None] * dv).sum(0) / np.where(den > 0, den, 1), 0.0)
        gain[lag] = (du[:, None, None] * dv).sum(0) / np.maximum((dv**2).sum(0), 1e-30)
    return corr, gain


def analyze_run(run: Path, max_lag: int = 8) -> dict:
    """The analysis of a koop mpc run folder (or a koop pcontrol one: a known answer); writes
    analysis.json and mpc_inputs.png there. The first ``mpc.history`` intervals (u = 0 while
    the buffer fills) are left out."""
    run = Path(run)
    path = run / "episode.h5"
    from mpc.loop import load_summary

    policy = load_summary(run)["policy"]
    if policy.get("kind") not in ("mpc", "pcontrol"):
        raise DataFileError(f"{run}: not a closed-loop run (policy {policy.get('kind')!r}); give a koop mpc run folder")
    skip = int(policy.get("history", 0))
    with open_episode(path) as ep:
        v_all = v_field(ep.snapshots[...], ep.channels).astype(np.float64)  # (N, H, W)
        u, v = ep.u[skip:], v_all[skip:]
        x0, x1, y0, y1 = (float(a) for a in ep.attrs["grid_extent"])
    if len(u) < max_lag + 5 or np.ptp(u) == 0:
        raise DataFileError(f"{path}: {len(u)} controlled intervals (inputs constant: {bool(len(u) and np.ptp(u) == 0)}) "
                            f"are too few to correlate over lags 0..{max_lag}; run MPC longer or lower --max-lag")
    h, w = v.shape[1:]
    xs, ys = np.linspace(x0, x1, w), np.linspace(y0, y1, h)
    corr, gain = correlate(u, v, max_lag)
    behind = (xs[None, :] > REAR + 1e-9) & np.ones((h, 1), bool)  # wake points only
    score = np.where(behind[None], np.abs(corr), -1.0)
    # the wake is a travelling wave, so v(x, t - l) ~ v(x + c l, t): among lags whose best
    # correlation is within 1e-3 of the overall best, take the smallest (the nearest point in time)
    best = score.reshape(len(score), -1).max(axis=1)  # (L + 1,)
    lag = int(np.flatnonzero(best >= best.max() - 1e-3)[0])
    i, j = np.unravel_index(int(np.argmax(score[lag])), score.shape[1:])
    x, y = float(xs[j]), float(ys[i])
    r = {"x_over_d": x, "y_over_d": y, "d_star_behind_rear": x - REAR, "gain": float(gain[lag, i, j]),
         "correlation": float(corr[lag, i, j]), "lag": int(lag), "intervals": int(len(u)), "run": str(run)}
    # the centreline profile of the best lag, for the README / report
    ic = int(np.argmin(np.abs(ys)))
    r["centreline"] = {"x": xs[xs > REAR].tolist(), "correlation": corr[lag, ic, xs > REAR].tolist()}
    r["figure"] = inputs_figure(run, v_all[:, i, j], r["gain"], (x, y), r["lag"])
    write_json_atomic(run / "analysis.json", r)
    return r


def load_analysis(run: Path) -> dict:
    from mpc.loop import load_run_json

    return load_run_json(run, "analysis.json", "run `koop mpc analyze {run}` first")
