"""What a learner or a controller sees: fields on the observation grid, probes, residuals.

Physical units: rho in rho_0, momentum in rho_0 U, energy and pressure in rho_0 U^2,
velocities in U, vorticity in U / D. The isothermal state's energy is taken as
E = p / (gamma - 1) + rho |u|^2 / 2 with p = rho c_s^2 and gamma = 1.4 (Morton et al. 2018).
Points inside the cylinder get free-stream values, as the paper's code did.
Surface pressure probes report C_p (``Observer.pressure``); ``MeasurementNoise`` is what a
sensor adds to the probes a controller sees.
"""

from __future__ import annotations

import numpy as np

from taichi_cfd.config import ObservationConfig
from taichi_cfd.geometry import Geometry
from taichi_cfd.lattice import CS2
from taichi_cfd.units import Units

GAMMA = 1.4
PRESSURE_OFFSET_CELLS = 1.5
"""Surface pressure is sampled at radius 0.5 D + 1.5 h (h = D / cells_per_d): the 4 lattice nodes of
the bilinear stencil then lie within sqrt(2) h of the point, so all outside the wall (r > 0.5 D):
the fluid just outside the surface, never a solid node."""


def surface_points(angles_deg, h: float) -> np.ndarray:
    """(M, 2) points (x, y) in D at radius r_s = 0.5 + PRESSURE_OFFSET_CELLS h and the angles (M,)
    theta in degrees: (x, y) = r_s (cos theta, sin theta) - theta = 0 the rear stagnation point
    (downstream, +x), 90 the top (+y), 180 the front stagnation point, counter-clockwise positive."""
    th = np.radians(np.asarray(angles_deg, float).reshape(-1))
    r = 0.5 + PRESSURE_OFFSET_CELLS * h
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=-1)


class MeasurementNoise:
    """Seeded Gaussian measurement noise at a given signal-to-noise ratio.

    SNR = S / sigma_n, with sigma_n the noise's standard deviation and S the fixed reference scale
    of the measured quantity: U for the velocity probes (u, v) / U and rho_0 U^2 / 2 for the
    pressure probes C_p - so in the units recorded, sigma_n = 1 / SNR for every channel. A fixed
    scale, not the signal's own standard deviation: it is known before the first sample (online,
    at row 0, from a steady start), equal for every episode, probe and controller of a campaign
    (a controller that quiets the wake does not lower the noise with it) and recomputable from the
    config alone; ``snr(clean, noisy, reference=None)`` gives the signal-relative ratio
    std(s) / std(n) per channel of a record, for reports.

    The noise of one measurement is a function of (seed, stream, *key) only - a fresh
    ``numpy.random.Generator`` seeded with that list - so it is the same after a resume from a
    checkpoint, in any order of calls; FlowRunner keys it by the solver step (stream 0 velocity,
    1 pressure). ``snr`` 0: no noise (``active`` False).
    """

    def __init__(self, snr: float, seed: int = 0):
        if not (np.isfinite(snr) and snr >= 0):
            raise ValueError(f"noise SNR {snr} must be a finite number >= 0")
        self.snr, self.seed = float(snr), int(seed)

    @property
    def active(self) -> bool:
        return self.snr > 0

    @property
    def sigma(self) -> float:
        """Noise standard deviation in the recorded units (U, or C_p): 1 / SNR; 0 when inactive."""
        return 1.0 / self.snr if self.active else 0.0

    def draw(self, shape, stream: int, *key: int) -> np.ndarray:
        """Noise n of ``shape``, N(0, sigma^2) per entry, from (seed, stream, *key)."""
        if not self.active:
            return np.zeros(shape)
        rng = np.random.default_rng([self.seed, int(stream), *(int(k) for k in key)])
        return self.sigma * rng.standard_normal(shape)

    def __call__(self, clean: np.ndarray, stream: int, *key: int) -> np.ndarray:
        """clean + n: what a sensor reports."""
        clean = np.asarray(clean, float)
        return clean + self.draw(clean.shape, stream, *key)


def snr(clean: np.ndarray, noisy: np.ndarray, reference: float | None = 1.0) -> np.ndarray:
    """Empirical SNR per channel of a record (N, ...) over its first axis: reference / std(noisy - clean)
    (the definition of ``MeasurementNoise``, reference 1 = U or rho_0 U^2 / 2), or with ``reference``
    None the signal-relative std(clean) / std(noisy - clean). Shape: clean.shape[1:]."""
    clean, noisy = np.asarray(clean, float), np.asarray(noisy, float)
    n = np.std(noisy - clean, axis=0)
    s = np.std(clean, axis=0) if reference is None else np.full(n.shape, float(reference))
    return s / n


class Bilinear:
    """Bilinear interpolation from lattice nodes to fixed points (x, y) in D."""

    def __init__(self, geometry: Geometry, x: np.ndarray, y: np.ndarray):
        fi, fj = geometry.to_lattice(np.asarray(x, float), np.asarray(y, float))
        i0 = np.clip(np.floor(fi).astype(int), 0, geometry.nx - 2)
        j0 = np.clip(np.floor(fj).astype(int), 0, geometry.ny - 2)
        self.i0, self.j0 = i0, j0
        self.wx, self.wy = np.clip(fi - i0, 0, 1), np.clip(fj - j0, 0, 1)
        self.shape = np.shape(x)

    def __call__(self, field: np.ndarray) -> np.ndarray:
        i, j, wx, wy = self.i0, self.j0, self.wx, self.wy
        return ((1 - wx) * (1 - wy) * field[i, j] + wx * (1 - wy) * field[i + 1, j]
                + (1 - wx) * wy * field[i, j + 1] + wx * wy * field[i + 1, j + 1])


class Observer:
    """Samples solver fields onto the observation grid and the probes."""

    def __init__(self, geometry: Geometry, config: ObservationConfig, units: Units):
        self.geometry, self.config, self.units = geometry, config, units
        self.x = np.linspace(config.x_min, config.x_max, config.nx)  # (W,)
        self.y = np.linspace(config.y_min, config.y_max, config.ny)  # (H,)
        xx, yy = np.meshgrid(self.x, self.y)  # (H, W), row 0 at y_min
        self.grid = Bilinear(geometry, xx, yy)
        self.inside = xx**2 + yy**2 <= 0.25
        probes = np.array(config.probes, dtype=float).reshape(-1, 2)
        self.probe_xy = probes
        self.probe = Bilinear(geometry, probes[:, 0], probes[:, 1])
        self.pressure_angle = np.array(config.pressure, dtype=float)  # (M,) degrees
        self.pressure_xy = surface_points(self.pressure_angle, geometry.h)  # (M, 2) D
        self.surface = Bilinear(geometry, self.pressure_xy[:, 0], self.pressure_xy[:, 1])
        self.noise = MeasurementNoise(config.noise_snr, config.noise_seed)
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None

    @property
    def channels(self) -> tuple[str, ...]:
        return self.config.channels

    def physical(self, rho: np.ndarray, ux_lu: np.ndarray, uy_lu: np.ndarray) -> dict[str, np.ndarray]:
        """Lattice fields (nx, ny) -> the named physical fields on the lattice."""
        u = self.units.u_lu
        ux, uy = ux_lu / u, uy_lu / u
        p = rho * CS2 / u**2
        out = {"rho": rho, "ux": ux, "uy": uy, "mx": rho * ux, "my": rho * uy, "p": p,
               "energy": p / (GAMMA - 1.0) + 0.5 * rho * (ux * ux + uy * uy)}
        if "vorticity" in self.channels:
            h = self.geometry.h
            out["vorticity"] = np.gradient(uy, h, axis=0) - np.gradient(ux, h, axis=1)
        return out

    def snapshot(self, rho: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """(C, H, W) float32 fields on the observation grid, free stream inside the cylinder."""
        phys = self.physical(rho, ux, uy)
        free = self.physical(np.ones(1), np.full(1, self.units.u_lu), np.zeros(1))
        free["vorticity"] = np.zeros(1)
        out = np.empty((len(self.channels), *self.grid.shape), dtype=np.float32)
        for c, name in enumerate(self.channels):
            v = self.grid(phys[name])
            v[self.inside] = free[name][0]
            out[c] = v
        return out

    def full_fields(self, rho: np.ndarray, ux_lu: np.ndarray, uy_lu: np.ndarray) -> np.ndarray:
        """(4, ny, nx) float32 u / U, v / U, p / (rho_0 U^2), vorticity D / U on the whole lattice."""
        u = self.units.u_lu
        ux, uy = ux_lu / u, uy_lu / u
        h = self.geometry.h
        vort = np.gradient(uy, h, axis=0) - np.gradient(ux, h, axis=1)
        return np.stack([ux, uy, rho * CS2 / u**2, vort]).transpose(0, 2, 1).astype(np.float32)

    def probes(self, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """(P, 2) velocities (u, v) / U at the probe points."""
        u = self.units.u_lu
        return np.stack([self.probe(ux), self.probe(uy)], axis=-1) / u

    @property
    def has_pressure(self) -> bool:
        return len(self.pressure_angle) > 0

    def pressure(self, rho: np.ndarray) -> np.ndarray:
        """(M,) C_p = (p - p_inf) / (rho_0 U^2 / 2) at the surface points (``surface_points``): the lattice
        density (nx, ny) sampled bilinearly, p = c_s^2 rho, p_inf = c_s^2 (Units.pressure_coefficient)."""
        return np.asarray(self.units.pressure_coefficient(self.surface(rho)), float).reshape(-1)

    def residual(self, t: float, rho: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """PyFR's residual of x- and y-momentum: sqrt(sum (q_n - q_{n-1})^2) / (t_n - t_{n-1}).

        Summed over every lattice node, q in rho_0 U, t in D/U. Returns (2,), NaN the first call.
        """
        u = self.units.u_lu
        mx, my = rho * ux / u, rho * uy / u
        out = np.full(2, np.nan)
        if self._prev is not None and t > self._prev[0]:
            t0, mx0, my0 = self._prev
            dt = t - t0
            out = np.array([np.sqrt(np.sum((mx - mx0) ** 2)), np.sqrt(np.sum((my - my0) ** 2))]) / dt
        self._prev = (t, mx, my)
        return out

    def residual_state(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(t, mx, my) of the last residual call, for checkpoints."""
        return self._prev

    def set_residual_state(self, t: float, mx: np.ndarray, my: np.ndarray) -> None:
        self._prev = (float(t), np.asarray(mx), np.asarray(my))


def velocity(x: np.ndarray, channels: list[str], axis: str) -> np.ndarray | None:
    """(..., C, H, W) snapshots -> (..., H, W) u / U (axis 'x') or v / U ('y'): the channel u<axis>
    itself, else m<axis> / rho - with rho = 1 where the rho channel is absent (the weakly
    compressible flow's density is 1 + O(Ma^2)); None when the channels give neither."""
    ch = list(channels)
    if f"u{axis}" in ch:
        return x[..., ch.index(f"u{axis}"), :, :]
    if f"m{axis}" in ch:
        rho = x[..., ch.index("rho"), :, :] if "rho" in ch else 1.0
        return x[..., ch.index(f"m{axis}"), :, :] / rho
    return None
