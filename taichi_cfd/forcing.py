"""Forcing signals: the rotation input u(t) = Omega D / U, held over each snapshot interval.

Each signal is a pure function of time (and its seed), so an episode that resumes from a
checkpoint sees exactly the inputs an uninterrupted one would. All are clipped to
|u| <= u_max.

- none:      u = 0
- constant:  u = amplitude
- chirp:     sweeps of A sin(2 pi (f_lo tau + (f_hi - f_lo) tau^2 / (2 T))), tau in [0, T),
             the frequency rising linearly from f_lo to f_hi, each followed by a zero-input
             rest of length ``rest`` (the paper's frequency sweep with unforced stretches)
- steps:     random piecewise-constant levels, uniform in [-A, A], each held for a random
             time in [hold_min, hold_max] (held-out testing)
- multisine: band-limited random multisine, sum_j sin(2 pi f_j t + phi_j) over ``tones``
             frequencies evenly spaced in [f_lo, f_hi] with random phases (seed), scaled so
             that its peak over the episode is the amplitude
- file:      a CSV of inputs, one per snapshot interval (column 'u', or the only column)
- feedback:  closed loop, switched P-feedback (``taichi_cfd.policy.FeedbackPolicy``); as a
             signal it is 0
"""

from __future__ import annotations

import csv
import math
import numpy as np

from taichi_cfd.config import ConfigError, ForcingConfig


def chirp(t: np.ndarray, c: ForcingConfig) -> np.ndarray:
    period = c.sweep + c.rest
    tau = np.mod(t, period)
    phase = 2 * math.pi * (c.f_lo * tau + (c.f_hi - c.f_lo) * tau**2 / (2 * c.sweep))
    return np.where(tau < c.sweep, c.amplitude * np.sin(phase), 0.0)


def chirp_frequency(t: np.ndarray, c: ForcingConfig) -> np.ndarray:
    """Instantaneous frequency of the chirp, f_lo + (f_hi - f_lo) tau / T (0 in rests)."""
    tau = np.mod(t, c.sweep + c.rest)
    return np.where(tau < c.sweep, c.f_lo + (c.f_hi - c.f_lo) * tau / c.sweep, 0.0)


def steps(t: np.ndarray, c: ForcingConfig) -> np.ndarray:
    rng = np.random.default_rng(c.seed)
    t = np.asarray(t, float)
    t_end = float(np.max(t)) if t.size else 0.0
    edges, levels = [0.0], []
    while edges[-1] <= t_end:
        edges.append(edges[-1] + rng.uniform(c.hold_min, c.hold_max))
        levels.append(rng.uniform(-c.amplitude, c.amplitude))
    return np.asarray(levels)[np.searchsorted(edges, t, side="right") - 1]


def multisine(t: np.ndarray, c: ForcingConfig) -> np.ndarray:
    rng = np.random.default_rng(c.seed)
    f = np.linspace(c.f_lo, c.f_hi, c.tones)
    phase = rng.uniform(0, 2 * math.pi, c.tones)
    y = np.sin(2 * math.pi * f[None, :] * np.asarray(t, float)[:, None] + phase).sum(axis=1)
    peak = np.max(np.abs(y)) if len(y) else 1.0
    return c.amplitude * y / (peak if peak > 0 else 1.0)


def from_file(t: np.ndarray, c: ForcingConfig) -> np.ndarray:
    """Inputs from a CSV file: one per snapshot interval, in column 'u' (with a header) or the
    first column; every value finite, at least as many rows as the episode has intervals."""
    fix = "one finite number per snapshot interval, in a column named u or the first column"
    try:
        with open(c.path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if r and any(x.strip() for x in r)]
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"forcing.path = {c.path!r}: cannot read it ({type(e).__name__}); give a CSV file "
                          f"with {fix}") from None
    if rows and not _is_number(rows[0][0]):
        header = [h.strip() for h in rows[0]]
        col = header.index("u") if "u" in header else 0
        rows = rows[1:]
    else:
        col = 0
    if not rows:
        raise ConfigError(f"forcing file {c.path} holds no inputs: give {fix}")
    values = np.empty(len(rows))
    for i, r in enumerate(rows):
        cell = r[col].strip() if col < len(r) else ""
        if not _is_number(cell) or not math.isfinite(float(cell)):
            raise ConfigError(f"forcing file {c.path}, data row {i + 1}: {cell!r} is not a finite number; give {fix}")
        values[i] = float(cell)
    if len(values) < len(t):
        raise ConfigError(f"forcing file {c.path} has {len(values)} inputs, the episode needs {len(t)}: add rows "
                          "or record fewer snapshots (sim.snapshots)")
    return values[: len(t)]


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


SIGNALS = {
    "none": lambda t, c: np.zeros_like(t, dtype=float),
    "constant": lambda t, c: np.full_like(t, c.amplitude, dtype=float),
    "chirp": chirp,
    "steps": steps,
    "multisine": multisine,
    "file": from_file,
    "feedback": lambda t, c: np.zeros_like(t, dtype=float),
}


def inputs(c: ForcingConfig, t: np.ndarray) -> np.ndarray:
    """The inputs u_k at snapshot times t_k (held until t_{k+1}), clipped to |u| <= u_max."""
    t = np.asarray(t, float)
    return np.clip(SIGNALS[c.kind](t, c), -c.u_max, c.u_max)
