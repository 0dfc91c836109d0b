"""Where to put the probes: QR pivoting on POD modes (Manohar, Brunton, Kutz & Brunton, "Data-driven
sparse sensor placement for reconstruction", IEEE Control Systems Magazine 38(3), 2018).

Candidates are the points of the observation grid (H x W, row i at y_i, column j at x_j, as
``taichi_cfd.observation.Observer``) outside the cylinder (x^2 + y^2 > 1/4, radius 0.5 D at the
origin), D of them. One channel of N snapshots, flattened to X (N, D) and less its mean x_bar (D,),
has the SVD X - 1 x_bar^T = V S U^T; the first r POD modes are Psi = U[:, :r] (D, r).

Probes at the points gamma (p indices) measure y = x[gamma] = x_bar[gamma] + Theta a with Theta =
Psi[gamma] (p, r); the reconstruction x_hat = x_bar + Psi Theta^+ (y - x_bar[gamma]) is exact for
every x in x_bar + span(Psi) once Theta has rank r (p >= r). The rule picks gamma to make Theta well
conditioned: the column-pivoted QR Psi^T Pi = Q R (``scipy.linalg.qr(..., pivoting=True)``) takes at
each step the candidate whose column of Psi^T has the largest norm left after projecting out the
columns taken so far - a greedy maximisation of |det Theta| - and its first p = r pivots are the
points. For p > r (oversampling) each further point is the candidate that most increases
det(Theta^T Theta), the one with the largest psi_j^T (Theta^T Theta)^{-1} psi_j (in place of the
paper's QR of Psi Psi^T, whose pivots after the r-th act on a numerically zero remainder).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from taichi_cfd.config import ObservationConfig
from taichi_cfd.datafile import open_episode
from taichi_cfd.observation import velocity

VELOCITY = {"u": "x", "v": "y"}  # channel names read as velocities (taichi_cfd.observation.velocity)


def _channel(x: np.ndarray, channels: list[str], channel: str | int, where: str) -> np.ndarray:
    """(N, C, H, W) -> (N, H, W): velocity u / U or v / U (channel 'u' / 'v'), a named channel, or an index."""
    if isinstance(channel, (int, np.integer)) and not isinstance(channel, bool):
        return x[:, int(channel)]
    if channel in VELOCITY and channel not in channels:
        v = velocity(x, channels, VELOCITY[channel])
        if v is None:
            raise ValueError(f"{where}: channels {channels} give no velocity {channel!r} (need u{VELOCITY[channel]} "
                             f"or m{VELOCITY[channel]})")
        return v
    if channel not in channels:
        raise ValueError(f"{where}: channel {channel!r} is not one of {channels} (or 'u', 'v')")
    return x[:, channels.index(channel)]


def _extent(extent) -> tuple[float, float, float, float]:
    if isinstance(extent, ObservationConfig):
        return (extent.x_min, extent.x_max, extent.y_min, extent.y_max)
    x0, x1, y0, y1 = (float(v) for v in extent)
    return (x0, x1, y0, y1)


def snapshot_channel(source, channel: str | int = "v", channels: list[str] | None = None,
                     extent=None) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """One channel of snapshots, (N, H, W) float64, and the grid's extent (x_min, x_max, y_min, y_max) in D.

    ``source``: an array (N, C, H, W) (``channels`` names its C channels, default the
    ``[observation]`` defaults) or (N, H, W) (one channel already), with ``extent`` (a 4-tuple or an
    ObservationConfig); or episode files (a path or a list of paths) or ``learn.data.EpisodeArrays``,
    whose channels and ``grid_extent`` are read from them (their frames stacked in order; the
    grids must agree)."""
    if isinstance(source, np.ndarray):
        if extent is None:
            raise ValueError("snapshot_channel: an array of snapshots needs its grid extent "
                             "(x_min, x_max, y_min, y_max) in D, or the ObservationConfig")
        x = np.asarray(source, float)
        if x.ndim == 3:
            return x, _extent(extent)
        if x.ndim != 4:
            raise ValueError(f"snapshot_channel: snapshots of shape {x.shape}: give (N, C, H, W) or (N, H, W)")
        chans = list(channels) if channels is not None else list(ObservationConfig().channels)
        return np.asarray(_channel(x, chans, channel, "snapshots"), float), _extent(extent)
    items = [source] if isinstance(source, (str, Path)) or hasattr(source, "frames") else list(source)
    if not items:
        raise ValueError("snapshot_channel: no episodes given")
    parts, ext = [], None
    for item in items:
        if hasattr(item, "frames"):  # learn.data.EpisodeArrays
            part, e = _channel(item.frames, list(item.channels), channel, str(item.path)), tuple(item.extent)
        else:
            with open_episode(item) as ep:
                ch, e = ep.channels, tuple(float(v) for v in ep.attrs["grid_extent"])
                if channel in VELOCITY and channel not in ch:  # only the channels the velocity needs
                    need = [c for c in ("rho", f"u{VELOCITY[channel]}", f"m{VELOCITY[channel]}") if c in ch]
                else:
                    need = [channel] if not isinstance(channel, (int, np.integer)) else [ch[int(channel)]]
                need = [c for c in need if c in ch] or ch
                idx = [ch.index(c) for c in need]
                x = np.stack([ep.snapshots[:, i] for i in idx], axis=1)
                part = _channel(x, need, channel if not isinstance(channel, (int, np.integer)) else need[0], str(item))
        if ext is not None and (np.shape(part)[1:] != np.shape(parts[0])[1:] or not np.allclose(e, ext)):
            raise ValueError(f"{getattr(item, 'path', item)}: observation grid differs from the first episode's")
        parts.append(np.asarray(part, float))
        ext = ext or e
    return np.concatenate(parts), _extent(ext)


def grid_points(shape: tuple[int, int], extent) -> np.ndarray:
    """(H W, 2) points (x, y) in D of the observation grid, row-major (index i W + j at (x_j, y_i))."""
    h, w = shape
    x0, x1, y0, y1 = _extent(extent)
    xx, yy = np.meshgrid(np.linspace(x0, x1, w), np.linspace(y0, y1, h))
    return np.stack([xx.reshape(-1), yy.reshape(-1)], axis=-1)


def pod_modes(frames: np.ndarray, r: int, center: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames (N, D) -> mean (D,) (zeros unless ``center``), the first r POD modes Psi (D, r) (orthonormal
    columns) and all singular values (min(N, D),)."""
    x = np.asarray(frames, float)
    mean = x.mean(axis=0) if center else np.zeros(x.shape[1])
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    if not 1 <= r <= len(s):
        raise ValueError(f"r = {r}: need 1 <= r <= {len(s)} (the rank the {x.shape[0]} snapshots allow)")
    return mean, vt[:r].T, s


def qr_pivots(psi: np.ndarray, count: int) -> np.ndarray:
    """(count,) row indices of Psi (D, r): the first min(count, r) pivots of the column-pivoted QR of
    Psi^T, then (count > r) greedy D-optimal rows, argmax_j psi_j^T (Theta^T Theta)^{-1} psi_j."""
    d, r = psi.shape
    if not 1 <= count <= d:
        raise ValueError(f"count = {count}: need 1 <= count <= {d} candidate points")
    _, _, piv = scipy.linalg.qr(psi.T, mode="economic", pivoting=True)
    picked = [int(i) for i in piv[:min(count, r)]]
    free = np.ones(d, bool)
    free[picked] = False
    theta = psi[picked]
    while len(picked) < count:
        m_inv = np.linalg.inv(theta.T @ theta)
        score = np.einsum("ij,jk,ik->i", psi, m_inv, psi)
        score[~free] = -np.inf
        j = int(np.argmax(score))
        picked.append(j)
        free[j] = False
        theta = psi[picked]
    return np.asarray(picked, int)


@dataclass(frozen=True)
class Placement:
    """The probes ``qr_placement`` picked and the POD basis they reconstruct from.

    points (p, 2) (x, y) in D; index (p,) flat indices i W + j into the H x W grid; mean (H W,) the
    snapshots' mean (zeros unless centred) and modes (H W, r) on the whole grid (zero inside the
    cylinder, where no candidate lies: the reconstruction there is the mean, the free stream);
    singular (min(N, D),) the singular values of the centred candidates' data."""

    points: np.ndarray
    index: np.ndarray
    mean: np.ndarray
    modes: np.ndarray
    singular: np.ndarray
    shape: tuple[int, int]
    extent: tuple[float, float, float, float]

    def reconstruct(self, values: np.ndarray) -> np.ndarray:
        """Probe values (p,) or (K, p) -> fields (H, W) or (K, H, W):
        x_hat = mean + Psi Theta^+ (y - mean[gamma]), Theta = Psi[gamma] (least squares for p > r)."""
        y = np.asarray(values, float)
        theta = self.modes[self.index]
        a = np.linalg.lstsq(theta, (y - self.mean[self.index]).T, rcond=None)[0]  # (r,) or (r, K)
        x = self.mean[:, None] + self.modes @ a.reshape(theta.shape[1], -1)
        return x.T.reshape(*y.shape[:-1], *self.shape)

    def condition(self) -> float:
        """Condition number of Theta = Psi[gamma] (p, r): how much probe noise the reconstruction amplifies."""
        return float(np.linalg.cond(self.modes[self.index]))


def qr_placement(source, r: int, count: int | None = None, channel: str | int = "v",
                 channels: list[str] | None = None, extent=None, center: bool = True) -> Placement:
    """The QR-pivoting placement of ``count`` (default r) probes from the first r POD modes of one
    channel of ``source`` (see ``snapshot_channel``: episode files, EpisodeArrays or an array with its
    extent); ``channel`` 'v' (default: v / U, what the probes' P-law reads; from my / rho when the
    channels are conservative), 'u', any channel name, or an index."""
    frames, ext = snapshot_channel(source, channel, channels, extent)
    n, h, w = frames.shape
    xy = grid_points((h, w), ext)
    cand = np.flatnonzero(xy[:, 0] ** 2 + xy[:, 1] ** 2 > 0.25)  # outside the cylinder
    _, psi_c, s = pod_modes(frames.reshape(n, -1)[:, cand], r, center)
    pick = qr_pivots(psi_c, r if count is None else count)
    flat = frames.reshape(n, -1)
    mean = flat.mean(axis=0) if center else np.zeros(h * w)  # inside too: the free stream there
    modes = np.zeros((h * w, r))
    modes[cand] = psi_c
    index = cand[pick]
    return Placement(points=xy[index], index=index, mean=mean, modes=modes, singular=s, shape=(h, w), extent=ext)


def qr_sensors(source, r: int, channel: str | int = "v", count: int | None = None, **kwargs) -> np.ndarray:
    """(count, 2) probe points (x, y) in D by QR pivoting on the first r POD modes (``qr_placement``),
    in pivot order (the most informative first): ready for ``[observation] probes``."""
    return qr_placement(source, r, count=count, channel=channel, **kwargs).points
