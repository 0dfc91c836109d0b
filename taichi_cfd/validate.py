"""Validation cases with published reference numbers.

- dfg1: DFG 2D-1, steady channel flow at Re 20 (Schafer & Turek 1996)
- dfg2: DFG 2D-2, periodic channel flow at Re 100 (Schafer & Turek 1996)
- shedding: the unconfined default case; onset of shedding (Re_c) from growth rates
  at several Re, and St and C_D of the saturated wake at Re 50 against Williamson (1996)

Each case returns a flat dict of results (JSON-ready) and can draw its figure.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from taichi_cfd.config import Config, load_config
from taichi_cfd.datafile import atomic_path
from taichi_cfd.figures import save_figure
from taichi_cfd.errors import ConfigError
from taichi_cfd.progress import RunProgress
from taichi_cfd.signals import amplitude, blockage_epsilon, growth_rate, harmonic_fit, strouhal, williamson_st
from taichi_cfd.solver import Solver

# matplotlib is imported in plot: the validation cases run without it

# Reference bands: (low, high, source)
DFG1_REF = {"cd": (5.57, 5.59), "cl": (0.0104, 0.0110), "dp": (0.1172, 0.1176)}  # Schafer & Turek 1996, 2D-1
DFG2_REF = {"st": (0.295, 0.305), "cd_max": (3.22, 3.24), "cl_max": (0.99, 1.01)}  # Schafer & Turek 1996, 2D-2
SHEDDING_REF = {"st": (0.123 * 0.95, 0.123 * 1.05), "re_c": (46.0, 47.0)}  # Williamson 1996; Jackson 1987, Provansal 1987
DFG_U_MEAN_SI, DFG_D_SI = 0.2, 0.1  # m/s and m for 2D-1, to report dp in Pa (rho = 1 kg/m^3)


def dfg_config(re: float, cells_per_d: int, u_lattice: float, extra: tuple[str, ...] = ()) -> Config:
    # no snapshots are recorded, but the config asks for a whole number of steps per snapshot:
    # ~0.5 D/U rounded to one (steps per D/U = cells_per_d / u_lattice need not be an integer)
    per_tc = cells_per_d / u_lattice
    return load_config(None, [
        "flow.case='dfg'", f"flow.re={re}", f"flow.cells_per_d={cells_per_d}", f"flow.u_lattice={u_lattice}",
        f"sim.snapshot_interval={max(1, round(0.5 * per_tc)) / per_tc!r}",
        "observation.x_min=-1.5", "observation.y_min=-1.5", "observation.y_max=1.5", *extra])


def _sample(solver: Solver, t_end: float, every: float, prog: RunProgress, hist: dict, note=lambda: "") -> None:
    """Advance to ``t_end``, appending (t, C_D, C_L) to ``hist`` every ``every`` D/U."""
    n = solver.units.steps(every)
    while solver.t < t_end - 1e-9:
        solver.step(n)
        cd, cl, _ = solver.forces()
        hist["t"].append(solver.t)
        hist["cd"].append(cd)
        hist["cl"].append(cl)
        prog.update(solver.t, solver.it, note=note())


def stagnation_pressure_difference(solver: Solver) -> float:
    """p(front) - p(rear) at the cylinder's stagnation points, in units of rho_0 U^2.

    Each of the two lattice rows next to the centre line is extrapolated (quadratic in x,
    three fluid nodes) to where it meets the wall; the two rows are averaged.
    """
    g = solver.geometry
    rho, _, _ = solver.fields()
    p = rho / 3.0 / solver.units.u_lu**2
    xc, yc = g.centre_lu
    r = g.radius_lu
    out = []
    for j in (math.floor(yc), math.ceil(yc)):
        xs = math.sqrt(r * r - (j - yc) ** 2)
        vals = []
        for side in (-1, 1):
            i0 = math.floor(xc - xs) if side < 0 else math.ceil(xc + xs)
            i = i0 + side * np.arange(3)
            vals.append(np.polyval(np.polyfit(i - (xc + side * xs), p[i, j], 2), 0.0))
        out.append(vals[0] - vals[1])
    return float(np.mean(out))


def dfg1(cells_per_d: int = 40, u_lattice: float = 0.05, t_max: float = 200.0, tol: float = 2e-4,
         window: float = 5.0, progress: bool = True, extra: tuple[str, ...] = ()) -> dict:
    """Run DFG 2D-1 to a steady state: window means of C_D change by < tol (relative)."""
    cfg = dfg_config(20.0, cells_per_d, u_lattice, extra)
    s = Solver(cfg)
    hist = {"t": [], "cd": [], "cl": []}
    means = []
    t0 = time.perf_counter()
    with RunProgress("DFG 2D-1", t_max, s.geometry.cells, s.units.steps_per_tc, progress) as prog:
        while s.t < t_max - 1e-9:
            k = len(hist["t"])
            _sample(s, s.t + window, 0.1, prog, hist, lambda: f"C_D = {hist['cd'][-1]:.4f}" if hist["cd"] else "")
            means.append((np.mean(hist["cd"][k:]), np.mean(hist["cl"][k:])))
            if len(means) >= 3 and abs(means[-1][0] - means[-2][0]) < tol * abs(means[-1][0]) \
                    and abs(means[-2][0] - means[-3][0]) < tol * abs(means[-1][0]):
                break
    converged = len(means) >= 3 and abs(means[-1][0] - means[-2][0]) < tol * abs(means[-1][0])
    dp = stagnation_pressure_difference(s) * DFG_U_MEAN_SI**2  # Pa with rho = 1
    return {"case": "dfg1", "cells_per_d": cells_per_d, "u_lattice": u_lattice, "tau": s.units.tau,
            "cd": float(means[-1][0]), "cl": float(means[-1][1]), "dp": dp, "t_end": s.t,
            "converged": bool(converged), "wall_s": time.perf_counter() - t0, "_hist": hist}


def dfg2(cells_per_d: int = 40, u_lattice: float = 0.05, t_settle: float = 40.0, t_measure: float = 15.0,
         progress: bool = True, extra: tuple[str, ...] = ()) -> dict:
    """Run DFG 2D-2 into periodic shedding; St, C_D,max, C_L,max over the last ``t_measure``."""
    cfg = dfg_config(100.0, cells_per_d, u_lattice, extra)
    s = Solver(cfg)
    hist = {"t": [], "cd": [], "cl": []}
    t0 = time.perf_counter()
    total = t_settle + t_measure
    with RunProgress("DFG 2D-2", total, s.geometry.cells, s.units.steps_per_tc, progress) as prog:
        _sample(s, total, 0.02, prog, hist, lambda: f"C_L = {hist['cl'][-1]:+.3f}" if hist["cl"] else "")
    t, cd, cl = (np.array(hist[k]) for k in ("t", "cd", "cl"))
    m = t >= t_settle
    st = strouhal(t[m], cl[m])
    # Maxima of the periodic part (harmonics of the shedding frequency); the raw maxima
    # also carry the incoherent acoustic noise of the weakly compressible solver.
    cd_fit, cl_fit = harmonic_fit(t[m], cd[m], st), harmonic_fit(t[m], cl[m], st)
    return {"case": "dfg2", "cells_per_d": cells_per_d, "u_lattice": u_lattice, "tau": s.units.tau,
            "st": st, "cd_max": float(np.max(cd_fit)), "cl_max": float(np.max(cl_fit)),
            "cd_max_raw": float(np.max(cd[m])), "cl_max_raw": float(np.max(cl[m])),
            "cd": float(np.mean(cd[m])), "cl": float(np.mean(cl[m])),
            "cd_mean": float(np.mean(cd[m])), "t_settle": t_settle, "t_end": s.t, "wall_s": time.perf_counter() - t0, "_hist": hist}


def saturated_shedding(cfg: Config, t_end: float = 200.0, t_kick: float = 5.0, kick: float = 1.0,
                       t_measure: float = 40.0, progress: bool = True) -> tuple[Solver, dict, dict]:
    """Impulsive start, rotation u = ``kick`` for 2 D/U at ``t_kick``, run to ``t_end``.

    Returns the solver, the force history and St, C_D, lift amplitude of the last ``t_measure``.
    """
    s = Solver(cfg)
    hist = {"t": [], "cd": [], "cl": []}
    n = s.units.steps(0.1)
    with RunProgress(f"Re {cfg.flow.re:g} shedding", t_end, s.geometry.cells, s.units.steps_per_tc, progress) as p:
        while s.t < t_end - 1e-9:
            s.set_input(kick if t_kick <= s.t < t_kick + 2.0 else 0.0)
            s.step(n)
            cd, cl, _ = s.forces()
            for k, val in zip(("t", "cd", "cl"), (s.t, cd, cl)):
                hist[k].append(val)
            p.update(s.t, s.it, note=f"C_L = {cl:+.3f}")
        wall = p.wall_s
    t, cd, cl = (np.array(hist[k]) for k in ("t", "cd", "cl"))
    m = t > t_end - t_measure
    st = strouhal(t[m], cl[m])
    eps = blockage_epsilon(cfg.flow.blockage, float(np.mean(cd[m])))
    res = {"re": cfg.flow.re, "st": st, "st_corrected": st / (1 + eps), "cd_mean": float(np.mean(cd[m])),
           "cl_mean": float(np.mean(cl[m])),
           "cl_amplitude": amplitude(cl[m]), "mlups": s.it * s.geometry.cells / wall / 1e6,
           "cells": s.geometry.cells, "steps": s.it, "blockage": cfg.flow.blockage, "blockage_eps": eps}
    return s, hist, res


def growth(cfg: Config, t_develop: float = 60.0, t_grow: float = 150.0, kick: float = 0.02,
           progress: bool = True) -> tuple[float, dict]:
    """Linear growth rate sigma of the wake mode at ``cfg.flow.re``.

    The symmetric wake develops for ``t_develop`` (the geometry is mirror-symmetric, so it
    stays symmetric), a weak rotation u = ``kick`` for 1 D/U excites the antisymmetric
    mode, and sigma is fitted to the lift peaks from 20 D/U after the kick on.
    """
    s = Solver(cfg)
    hist = {"t": [], "cd": [], "cl": []}
    total = t_develop + 1 + t_grow
    with RunProgress(f"Re {cfg.flow.re:g} growth", total, s.geometry.cells, s.units.steps_per_tc, progress) as prog:
        note = lambda: f"C_L = {hist['cl'][-1]:+.2e}" if hist["cl"] else ""  # noqa: E731
        _sample(s, t_develop, 0.25, prog, hist, note)
        s.set_input(kick)
        _sample(s, t_develop + 1, 0.1, prog, hist, note)
        s.set_input(0.0)
        _sample(s, total, 0.1, prog, hist, note)
    t, cl = np.array(hist["t"]), np.array(hist["cl"])
    g = t > t_develop + 21
    return growth_rate(t[g], cl[g]), hist


def shedding(res: tuple[float, ...] = (45.0, 47.5, 50.0), cells_per_d: int | None = None, t_develop: float = 60.0,
             t_grow: float = 150.0, t_saturate: float = 200.0, config: Config | None = None,
             progress: bool = True) -> dict:
    """Onset and saturated shedding on the unconfined default domain.

    Growth rates sigma(Re) at each Re in ``res`` give Re_c where their linear fit crosses
    zero; a saturated run at Re 50 gives St, C_D and the lift amplitude. Blockage
    corrections (Allen & Vincenti): St_c = St / (1 + eps), Re_eff = Re (1 + eps).
    """
    base = config or load_config(None)
    if cells_per_d is not None:
        base = replace(base, flow=replace(base.flow, cells_per_d=cells_per_d))
    t0 = time.perf_counter()
    out: dict = {"case": "shedding", "cells_per_d": base.flow.cells_per_d, "blockage": base.flow.blockage,
                 "domain": list(base.flow.extent), "runs": {}}
    hists = {}
    for re in res:
        sigma, hists[re] = growth(replace(base, flow=replace(base.flow, re=re)), t_develop, t_grow, progress=progress)
        out["runs"][f"{re:g}"] = {"sigma": sigma}
    sig = np.array([out["runs"][f"{re:g}"]["sigma"] for re in res])
    ok = np.isfinite(sig)
    re_c = math.nan
    if ok.sum() >= 2:
        a, b = np.polyfit(np.array(res)[ok], sig[ok], 1)
        re_c = -b / a if a != 0 else math.nan
    _, sat_hist, top = saturated_shedding(replace(base, flow=replace(base.flow, re=50.0)), t_saturate, progress=progress)
    eps = top["blockage_eps"]
    out.update(re=50.0, st=top["st"], cd=top["cd_mean"], cl=top["cl_mean"], cl_max=top["cl_amplitude"],
               cl_amplitude=top["cl_amplitude"], re_c=re_c,
               blockage_eps=eps, st_corrected=top["st_corrected"], re_effective=50.0 * (1 + eps),
               re_c_effective=re_c * (1 + eps), st_williamson=williamson_st(50.0 * (1 + eps)),
               cd_corrected=top["cd_mean"] / (1 + eps) ** 2, wall_s=time.perf_counter() - t0,
               _hist=hists, _saturated=sat_hist)
    return out


# ----------------------------------------------------------------------------- figures
def plot(result: dict, path: str | Path) -> Path:
    """Draw the force histories (and sigma(Re) for shedding) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    case = result["case"]
    if case in ("dfg1", "dfg2"):
        h = result["_hist"]
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax[0].plot(h["t"], h["cd"], lw=0.8)
        ax[1].plot(h["t"], h["cl"], lw=0.8)
        ref = DFG1_REF if case == "dfg1" else DFG2_REF
        for a, key in ((ax[0], "cd" if case == "dfg1" else "cd_max"), (ax[1], "cl" if case == "dfg1" else "cl_max")):
            a.axhspan(*ref[key], color="C2", alpha=0.3, label="Schafer & Turek 1996")
            a.legend(loc="best", fontsize=8)
        ax[0].set_ylabel("$C_D$")
        ax[1].set_ylabel("$C_L$")
        ax[1].set_xlabel("$t\\,U/D$")
        if case == "dfg1":
            ax[0].set_ylim(result["cd"] - 0.1, result["cd"] + 0.1)
            ax[1].set_ylim(result["cl"] - 0.005, result["cl"] + 0.005)
        else:  # the periodic state over the measured window
            ax[1].set_xlim(result["t_settle"], result["t_end"])
            ax[0].set_ylim(result["cd_mean"] - 0.15, result["cd_max"] + 0.05)
        ax[0].set_title(f"DFG 2D-{case[-1]}, {result['cells_per_d']} cells per D")
    else:
        fig, ax = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2.2, 1]})
        for re, h in result["_hist"].items():
            ax[0].semilogy(h["t"], np.abs(np.array(h["cl"])) + 1e-12, lw=0.6, label=f"Re {re:g}, weak kick")
        h = result["_saturated"]
        ax[0].semilogy(h["t"], np.abs(np.array(h["cl"])) + 1e-12, lw=0.6, color="k", alpha=0.6,
                       label=f"Re 50, strong kick: St = {result['st']:.4f}")
        ax[0].set_ylim(1e-6, 1)
        ax[0].set_xlabel("$t\\,U/D$")
        ax[0].set_ylabel("$|C_L|$")
        ax[0].legend(fontsize=8)
        res = [float(k) for k in result["runs"]]
        sig = [r["sigma"] for r in result["runs"].values()]
        ax[1].plot(res, sig, "o-")
        ax[1].axhline(0, color="k", lw=0.5)
        ax[1].axvline(result["re_c"], color="C3", ls="--", label=f"$Re_c$ = {result['re_c']:.1f}")
        ax[1].axvspan(46.0, 47.0, color="C2", alpha=0.3, label="literature 46-47")
        ax[1].set_xlabel("Re")
        ax[1].set_ylabel("growth rate $\\sigma\\,D/U$")
        ax[1].legend(fontsize=8)
        ax[0].set_title(f"Unconfined cylinder, {result['cells_per_d']} cells per D, blockage {result['blockage']:.3f}")
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    hists = {"": result["_hist"]} if case != "shedding" else \
        {**{f"re{k:g}_": h for k, h in result["_hist"].items()}, "saturated_": result["_saturated"]}
    with atomic_path(path.with_suffix(".npz")) as tmp:
        np.savez_compressed(tmp, **{p + k: np.asarray(v) for p, h in hists.items() for k, v in h.items()})
    return path


CASES = ("dfg1", "dfg2", "shedding")


def run_case(case: str, cells_per_d: int | None = None, u_lattice: float = 0.05, config: Config | None = None,
             extra: tuple[str, ...] = (), progress: bool = True) -> dict:
    """``koop validate CASE``: the case (``cells_per_d`` default 40 for DFG, the config's for
    shedding; ``extra``: overrides for the DFG configs); refuses a lattice speed or resolution the
    case cannot run with before any solver is built."""
    if case not in CASES:
        raise ConfigError(f"unknown validation case {case!r}; choose from {', '.join(CASES)}")
    if not (math.isfinite(u_lattice) and 0 < u_lattice <= 0.2):
        raise ConfigError(f"--u-lattice {u_lattice}: the lattice inflow speed must lie in (0, 0.2]; 0.05 is usual for DFG")
    if cells_per_d is not None and cells_per_d < 8:
        raise ConfigError(f"--cells-per-d {cells_per_d} is too coarse to resolve the cylinder: use at least 8 "
                          "(a multiple of 10 for the DFG channel, 20 or more for quantitative results)")
    if case == "dfg1":
        return dfg1(cells_per_d or 40, u_lattice, progress=progress, extra=extra)
    if case == "dfg2":
        return dfg2(cells_per_d or 40, u_lattice, progress=progress, extra=extra)
    return shedding(cells_per_d=cells_per_d, config=config, progress=progress)


def summary_rows(r: dict) -> list[tuple]:
    """(quantity, value, reference band or None, source) rows of a case's result."""
    case = r["case"]
    if case == "dfg1":
        rows = [("C_D", r["cd"], DFG1_REF["cd"], "Schafer & Turek 1996"),
                ("C_L", r["cl"], DFG1_REF["cl"], "Schafer & Turek 1996"),
                ("dp [Pa]", r["dp"], DFG1_REF["dp"], "Schafer & Turek 1996"),
                ("steady by t [D/U]", r["t_end"], None, "converged" if r["converged"] else "NOT converged")]
    elif case == "dfg2":
        rows = [("St", r["st"], DFG2_REF["st"], "Schafer & Turek 1996"),
                ("C_D,max", r["cd_max"], DFG2_REF["cd_max"], "Schafer & Turek 1996"),
                ("C_L,max", r["cl_max"], DFG2_REF["cl_max"], "Schafer & Turek 1996"),
                ("C_D,max raw", r["cd_max_raw"], None, "with acoustic noise"),
                ("C_L,max raw", r["cl_max_raw"], None, "with acoustic noise")]
    else:
        rows = [("St (Re 50)", r["st"], None, "measured"),
                ("St blockage-corrected", r["st_corrected"], SHEDDING_REF["st"], "Williamson 1996 +-5 %"),
                ("St Williamson at Re_eff", r["st_williamson"], None, f"Re_eff = {r['re_effective']:.2f}"),
                ("C_D mean", r["cd"], None, f"corrected {r['cd_corrected']:.3f}"),
                ("C_L amplitude", r["cl_amplitude"], None, ""),
                ("Re_c", r["re_c"], None, f"effective {r['re_c_effective']:.2f}"),
                ("Re_c effective", r["re_c_effective"], SHEDDING_REF["re_c"], "Jackson 1987; Provansal 1987")]
        rows += [(f"sigma (Re {re})", run["sigma"], None, "growth rate U/D") for re, run in r["runs"].items()]
    return rows + [("wall time [s]", r["wall_s"], None, "")]
