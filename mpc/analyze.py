"""``koop mpc analyze``: the proportional law u_k = K v_{k-l}(x) / U that best explains a run's inputs.

Candidates x: the centreline y = 0 behind the rear surface (the paper's sensor line; v there
is interpolated between the two grid rows around y = 0), or with ``region="wake"`` every grid
point behind it; lags l = 0..L intervals. For each, the law a P-controller applies - through
the origin, on the intervals where the bound is not active (|u_k| < u_max):

    K(x, l)     = sum u_k v_{k-l} / sum v_{k-l}^2
    score(x, l) = 1 - sum (u_k - K v_{k-l})^2 / sum u_k^2      (R^2 of the law, 1: it is the law)

and the correlation corr(u_k, v_{k-l}(x)) beside it. While one travelling shedding mode
dominates, v(x, t - l dt) ~ v(x + c l dt, t) with opposite signs half a wavelength apart, so
the score has a near-tie every half wavelength and at every lag: every local maximum within
``tie`` of the best is listed (``near_ties``), and the pick is the best point at the smallest
lag among them (the law with the least delay). At the pick, the cross-spectrum of u and the
lagged v at the shedding frequency f (the peak of v's periodogram): the amplitude ratio
|U(f)| / |V(f)| (the gain a sinusoidal fit would give) and the phase of u against v (0 deg: in
phase, a positive gain; 180 deg: a negative one).

The first ``mpc.history`` intervals (u = 0 while the MPC's buffer fills) are left out.
Validation in closed loop and the MPC's exact feedback map: ``mpc.law``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpc.config import CRITERION, D_STAR, REAR, STEADY
from mpc.loop import load_run_json
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic
from taichi_cfd.observation import velocity

# mpc.figures (matplotlib) is imported in analyze_run: load_analysis and the scores start without it

REGIONS = ("centreline", "wake")
TIE = 0.02  # near-ties: local maxima of the score within this of the best


def v_field(snapshots: np.ndarray, channels: list[str]) -> np.ndarray:
    """(N, H, W) y-velocity / U from the snapshot channels (``taichi_cfd.observation.velocity``)."""
    v = velocity(snapshots, channels, "y")
    if v is None:
        raise DataFileError(f"the run's channels {channels} hold no y-velocity (need uy or my)")
    return v


def centreline(v: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """v (N, H, W) on rows ys (H,) -> (N, 1, W) at y = 0, linear between the rows around it."""
    if not ys[0] <= 0.0 <= ys[-1]:
        raise DataFileError(f"the observation grid's y in [{ys[0]:g}, {ys[-1]:g}] D does not hold the centreline y = 0")
    i = int(np.clip(np.searchsorted(ys, 0.0) - 1, 0, len(ys) - 2))
    w = (0.0 - ys[i]) / (ys[i + 1] - ys[i])
    return ((1 - w) * v[:, i] + w * v[:, i + 1])[:, None]


def law_scores(u: np.ndarray, v: np.ndarray, max_lag: int, free: np.ndarray) -> dict[str, np.ndarray]:
    """gain, score (R^2 through the origin) and correlation, each (L + 1, H, W), of u_k (N,) against
    v_{k-l} (N, H, W), the fit over the intervals k with free[k] (bound not active)."""
    n = len(u)
    out = {name: np.zeros((max_lag + 1, *v.shape[1:])) for name in ("gain", "score", "correlation")}
    for lag in range(max_lag + 1):
        uu, vv, ok = u[lag:], v[: n - lag], free[lag:]
        uf, vf = uu[ok], vv[ok]
        svv = (vf**2).sum(0)
        k = (uf[:, None, None] * vf).sum(0) / np.maximum(svv, 1e-30)
        out["gain"][lag] = k
        out["score"][lag] = 1.0 - ((uf[:, None, None] - k * vf) ** 2).sum(0) / max(float((uf**2).sum()), 1e-30)
        du, dv = uu - uu.mean(), vv - vv.mean(0)
        den = np.sqrt((du**2).sum() * (dv**2).sum(0))
        out["correlation"][lag] = np.where(den > 0, (du[:, None, None] * dv).sum(0) / np.where(den > 0, den, 1), 0.0)
    return out


def local_maxima(score: np.ndarray) -> np.ndarray:
    """Boolean (L + 1, H, W): points not below any of their (up to 8) neighbours in (y, x)."""
    pad = np.pad(score, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    h, w = score.shape[1:]
    peak = np.ones(score.shape, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                peak &= score >= pad[:, 1 + di: 1 + di + h, 1 + dj: 1 + dj + w]
    return peak


def cross_spectrum(u: np.ndarray, v: np.ndarray, dt: float) -> dict[str, float]:
    """Shedding frequency f (the peak of v's Hann-windowed periodogram, DC left out), |U(f)| / |V(f)|
    and the phase of u against v in degrees, in (-180, 180]; u, v (N,) sampled every dt."""
    n = len(u)
    win = np.hanning(n)
    pad = 8 * n  # zero padding: a finer frequency grid
    uf = np.fft.rfft((u - u.mean()) * win, pad)
    vf = np.fft.rfft((v - v.mean()) * win, pad)
    freqs = np.fft.rfftfreq(pad, dt)
    j = 1 + int(np.argmax(np.abs(vf[1:])))
    return {"frequency": float(freqs[j]), "strouhal": float(freqs[j]),  # f D / U, lengths in D and times in D/U
            "amplitude_ratio": float(np.abs(uf[j]) / max(np.abs(vf[j]), 1e-30)),
            "phase_deg": float(np.degrees(np.angle(uf[j] * np.conj(vf[j]))))}


def find_law(u: np.ndarray, v: np.ndarray, xs: np.ndarray, max_lag: int, free: np.ndarray,
             tie: float = TIE) -> tuple[dict[str, np.ndarray], list[list[int]]]:
    """The fits (``law_scores``) of u (N,) against v (N, H, W) on columns xs (W,), and the near-ties
    [lag, i, j] behind the rear surface: local maxima of the score within ``tie`` of the best,
    smallest lag first, then best score first (the first is the pick)."""
    fits = law_scores(u, v, max_lag, free)
    behind = np.broadcast_to(xs[None, None, :] > REAR + 1e-9, fits["score"].shape)  # wake points only
    score = np.where(behind, fits["score"], -np.inf)
    best = float(score.max())
    ties = np.argwhere(local_maxima(score) & (score >= best - tie) & behind)  # (n, 3): lag, i, j
    return fits, sorted(ties.tolist(), key=lambda t: (t[0], -score[tuple(t)]))


def analyze_run(run: Path, max_lag: int = 8, region: str = "centreline", tie: float = TIE) -> dict:
    """The analysis of a koop mpc run folder (or a koop pcontrol one: a known answer); writes
    analysis.json and mpc_inputs.png there."""
    if region not in REGIONS:
        raise DataFileError(f"region {region!r}: choose {' or '.join(REGIONS)}")
    if not (isinstance(max_lag, int) and max_lag >= 0):
        raise DataFileError(f"max_lag {max_lag!r} must be an integer >= 0 (intervals)")
    if not 0 <= tie < 1:
        raise DataFileError(f"tie {tie} must lie in [0, 1)")
    run = Path(run)
    path = run / "episode.h5"
    from mpc.figures import inputs_figure

    policy = load_run_json(run)["policy"]
    if policy.get("kind") not in ("mpc", "pcontrol"):
        raise DataFileError(f"{run}: not a closed-loop run (policy {policy.get('kind')!r}); give a koop mpc run folder")
    skip = int(policy.get("history" if policy["kind"] == "mpc" else "lag", 0))  # intervals before the law acts
    u_max = float(policy.get("u_max", np.inf))
    with open_episode(path) as ep:
        v_all = v_field(ep.snapshots[...], ep.channels).astype(np.float64)  # (N, H, W)
        u = np.asarray(ep.u[skip:], np.float64)
        x0, x1, y0, y1 = (float(a) for a in ep.attrs["grid_extent"])
        dt = float(ep.attrs["snapshot_interval"])
    free = np.abs(u) < u_max * (1 - 1e-6)
    if len(u) < max_lag + 5 or np.ptp(u) == 0 or free.sum() < max_lag + 5:
        raise DataFileError(f"{path}: {len(u)} controlled intervals ({int(free.sum())} off the bound, inputs constant: "
                            f"{bool(len(u) and np.ptp(u) == 0)}) are too few to fit a law over lags 0..{max_lag}; "
                            "run MPC longer or lower --max-lag")
    h, w = v_all.shape[1:]
    xs, ys = np.linspace(x0, x1, w), np.linspace(y0, y1, h)
    v_line = centreline(v_all[skip:], ys)  # (N, 1, W)
    v, cy = (v_line, np.zeros(1)) if region == "centreline" else (v_all[skip:], ys)
    fits, ties = find_law(u, v, xs, max_lag, free, tie)
    lag, i, j = ties[0]

    def law(lag: int, i: int, j: int) -> dict:
        return {"x_over_d": float(xs[j]), "y_over_d": float(cy[i]), "lag": int(lag),
                "gain": float(fits["gain"][lag, i, j]), "score": float(fits["score"][lag, i, j]),
                "correlation": float(fits["correlation"][lag, i, j])}

    pick = law(lag, i, j)
    series, n = v[:, i, j], len(u)
    r = {**pick, "d_star_behind_rear": pick["x_over_d"] - REAR, "region": region, "intervals": int(n),
         "free_fraction": float(free.mean()), "best_score": max(float(fits["score"][tuple(t)]) for t in ties),
         "tie": tie, "run": str(run), "near_ties": [law(*t) for t in ties], "ambiguous": len(ties) > 1,
         "spectrum": cross_spectrum(u[lag:], series[: n - lag], dt)}
    # the paper's point for comparison: the lag-0 law on the centreline nearest x = d*
    jd = int(np.argmin(np.abs(xs - D_STAR[0])))
    at = law_scores(u, v_line[:, :, jd: jd + 1], 0, free)
    r["at_d_star"] = {"x_over_d": float(xs[jd]), **{k: float(at[k][0, 0, 0]) for k in ("gain", "score", "correlation")}}
    line = fits["score"][lag, 0] if region == "centreline" else law_scores(u, v_line, lag, free)["score"][lag, 0]
    r["centreline"] = {"x": xs[xs > REAR].tolist(), "score": line[xs > REAR].tolist()}
    full = np.full(len(v_all), np.nan)
    full[skip:] = series
    r["figure"] = inputs_figure(run, full, pick["gain"], (pick["x_over_d"], pick["y_over_d"]), lag)
    write_json_atomic(run / "analysis.json", r)
    return r


KEYS = ("x_over_d", "y_over_d", "gain", "lag")


def load_analysis(run: Path) -> dict:
    """analysis.json of a run folder, checked for the law's keys."""
    a = load_run_json(run, "analysis.json", "run `koop mpc analyze {run}` first")
    missing = [k for k in KEYS if not isinstance(a, dict) or k not in a]
    if missing:
        raise DataFileError(f"{Path(run) / 'analysis.json'} lacks {', '.join(missing)}: rerun `koop mpc analyze {run}`")
    return a


def summary_rows(r: dict, ties_shown: int = 5) -> list[tuple[str, object, None, str]]:
    """(quantity, value, reference, source) rows of an analysis for the CLI's table."""
    sp, d = r["spectrum"], r["at_d_star"]
    rows = [("point x / D, y / D", f"{r['x_over_d']:.2f}, {r['y_over_d']:.2f}", None,
             f"{r['d_star_behind_rear']:.2f} D behind the rear surface; paper d* 1.64 D"),
            ("gain K, lag [intervals]", f"{r['gain']:.4f}, {r['lag']}", None, "paper K 0.4, lag 0"),
            ("R^2 of the law, correlation", f"{r['score']:.4f}, {r['correlation']:.4f}", None,
             f"{r['region']}, {100 * r['free_fraction']:.0f} % of {r['intervals']} intervals off the bound"),
            ("cross-spectrum at f", f"|U/V| {sp['amplitude_ratio']:.4f}, phase {sp['phase_deg']:.0f} deg", None,
             f"f = {sp['frequency']:.4f} U/D"),
            ("the law at d* (lag 0)", f"K {d['gain']:.4f}, R^2 {d['score']:.3f}", None, f"x = {d['x_over_d']:.2f} D"),
            ("near-ties", len(r["near_ties"]), None, f"local maxima of R^2 within {r['tie']} of the best")]
    rows += [(f"  tie {n + 1}", f"({t['x_over_d']:.2f}, {t['y_over_d']:.2f}) lag {t['lag']}", None,
              f"K {t['gain']:+.4f}, R^2 {t['score']:.4f}") for n, t in enumerate(r["near_ties"][1:ties_shown + 1])]
    if "law" in r:
        law = r["law"]
        rows += [("exact law: u = k'c + k0", f"max |dev| {law['max_abs_deviation']:.2e}", None,
                  f"over {law['free_intervals']} intervals off the bound; rms u {law['rms_u']:.4f}"),
                 ("sensitivity peak (x, y) / D", f"{law['peak_x_over_d']:.2f}, {law['peak_y_over_d']:.2f}", None,
                  f"channel {law['channel']}; shares " + ", ".join(f"{c} {100 * v:.0f} %" for c, v in
                                                                   law["channel_share"].items())),
                 ("sensitivity figure", law["figure"], None, "")]
    if "validation" in r:
        v = r["validation"]
        m = v["mpc"]
        rows += [("validation: lift ratio", v["lift_ratio"], None, f"MPC {m.get('lift_ratio', float('nan')):.4f}"),
                 ("validation: residual ratio", v["residual_ratio"], None, f"MPC {m.get('residual_ratio', float('nan')):.4f}"),
                 ("validation: mean u, mean C_L", f"{v['u_mean']:+.4f}, {v['cl_mean']:+.4f}", None,
                  f"MPC {m.get('u_mean', float('nan')):+.4f}, {m.get('cl_mean', float('nan')):+.4f}"),
                 ("validation: verdict", v.get("verdict", "yes" if v["suppresses"] else "no"), None,
                  f"{CRITERION}; steady (|mean u| <= {STEADY:g}): {'yes' if v['steady'] else 'no'}")]
    return rows + [("figure", r["figure"], None, "")]
