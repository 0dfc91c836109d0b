"""Analysis of force histories: Strouhal number, amplitude, growth rate, blockage.

Times in convective units D/U, so frequencies come out as Strouhal numbers f D / U.
"""

from __future__ import annotations

import math

import numpy as np


def crossings(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Times where y - mean(y) crosses zero upwards (linear interpolation)."""
    y = np.asarray(y, float) - np.mean(y)
    k = np.flatnonzero((y[:-1] < 0) & (y[1:] >= 0))
    return t[k] - y[k] * (t[k + 1] - t[k]) / (y[k + 1] - y[k])


def strouhal(t: np.ndarray, cl: np.ndarray) -> float:
    """St = D f / U from the mean period between upward crossings; NaN if < 2 periods."""
    tc = crossings(np.asarray(t, float), cl)
    if len(tc) < 3:
        return math.nan
    return (len(tc) - 1) / (tc[-1] - tc[0])


def peaks(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(times, values) of the local maxima of |y - mean(y)| (3-point parabolic refinement)."""
    t, y = np.asarray(t, float), np.abs(np.asarray(y, float) - np.mean(y))
    k = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])) + 1
    ym, y0, yp = y[k - 1], y[k], y[k + 1]
    den = ym - 2 * y0 + yp
    d = np.where(den != 0, 0.5 * (ym - yp) / np.where(den != 0, den, 1), 0.0)
    dt = t[1] - t[0] if len(t) > 1 else 0.0
    return t[k] + d * dt, y0 - 0.25 * (ym - yp) * d


def amplitude(y: np.ndarray) -> float:
    """Half the peak-to-peak of y (any sampling)."""
    return 0.5 * float(np.max(y) - np.min(y)) if len(y) else math.nan


def growth_rate(t: np.ndarray, y: np.ndarray) -> float:
    """sigma in y ~ exp(sigma t) cos(...), by a least-squares fit of log|peaks| over t."""
    tp, yp = peaks(t, y)
    ok = yp > 0
    if ok.sum() < 3:
        return math.nan
    return float(np.polyfit(tp[ok], np.log(yp[ok]), 1)[0])


def harmonic_fit(t: np.ndarray, y: np.ndarray, f: float, harmonics: int = 6) -> np.ndarray:
    """Least-squares fit of y by a mean plus ``harmonics`` harmonics of frequency f.

    Keeps the periodic part of a force signal and drops incoherent noise (in a weakly
    compressible solver: acoustic waves), whose peaks would bias a plain max.
    """
    t = np.asarray(t, float)
    cols = [np.ones_like(t)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * math.pi * k * f * t), np.sin(2 * math.pi * k * f * t)]
    a = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(a, np.asarray(y, float), rcond=None)
    return a @ coef


def williamson_st(re: float) -> float:
    """Williamson (1996) fit for the unconfined cylinder, 49 < Re < 178."""
    return -3.3265 / re + 0.1816 + 1.6e-4 * re


def blockage_epsilon(beta: float, cd: float) -> float:
    """Velocity increment U_eff / U - 1 from blockage beta = D / H between slip walls.

    Solid blockage of a 2D doublet with its images, (pi^2 / 12) beta^2, plus wake
    blockage C_D beta / 4 (Allen & Vincenti 1944). Corrections: St_c = St / (1 + eps),
    Re_eff = Re (1 + eps), C_D,c = C_D / (1 + eps)^2.
    """
    return math.pi**2 / 12 * beta**2 + 0.25 * cd * beta
