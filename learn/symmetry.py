"""The flow's reflection symmetry about the wake's centreline y = 0, and what koop builds on it.

The cylinder flow is equivariant under the mirror image R about y = 0: if (x_t, u_t) is a trajectory, so is
(R x_t, -u_t) - a rotation's sense flips in the mirror. On a snapshot (C, H, W) over a grid symmetric in y,
R reverses the rows and flips the sign of the channels odd under the reflection (the y-momentum, v, the
vorticity):

    (R x)[c, i, j] = s_c x[c, H - 1 - i, j],   s_c = -1 for my, uy, vorticity, +1 for rho, mx, energy, ux, p.

R is orthogonal and R^2 = I, so P_s = (I + R) / 2 and P_a = (I - R) / 2 split any field deviation into its
mirror-symmetric part (the base flow's own symmetry: the mean-flow deformation) and its antisymmetric part
(the shedding mode and a rotation's response, at first order). Two uses:

- ``train.mirror``: each training episode joins the data with its mirror image (``mirrored``), so that a
  fitted model sees both senses of every input and its POD modes split into symmetric and antisymmetric ones.
- ``mpc.symmetric_weight``: the MPC's field metric weighs the two parts, J'(P_a + w P_s)J (``parity_metric``):
  w < 1 prices the symmetric deviation - which a rotation does not move at first order - less than the
  antisymmetric one it must drive to zero.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from taichi_cfd.errors import ConfigError

# the sign of each observation channel under the mirror image about y = 0 (taichi_cfd.config.CHANNELS)
SIGNS = {"rho": 1.0, "mx": 1.0, "my": -1.0, "energy": 1.0, "ux": 1.0, "uy": -1.0, "p": 1.0, "vorticity": -1.0}


class SymmetryError(ConfigError):
    """The observation cannot be mirrored: a grid not symmetric about y = 0, or an unknown channel."""


def signs(channels: list[str] | tuple[str, ...]) -> np.ndarray:
    """s (C,): each channel's sign under the reflection; an unknown channel is refused."""
    unknown = [c for c in channels if c not in SIGNS]
    if unknown:
        raise SymmetryError(f"channels {unknown} have no known sign under the reflection about y = 0 "
                            f"(known: {', '.join(SIGNS)})")
    return np.array([SIGNS[c] for c in channels])


def check_extent(y_min: float, y_max: float) -> None:
    """The observation grid must be symmetric about y = 0 for R to map it onto itself."""
    if abs(y_min + y_max) > 1e-9 * max(1.0, abs(y_min), abs(y_max)):
        raise SymmetryError(f"the observation grid spans y = {y_min:g} .. {y_max:g} D, not symmetric about the "
                            "centreline: the mirror image needs observation.y_min = -observation.y_max")


def reflect(x: np.ndarray, channels: list[str] | tuple[str, ...]) -> np.ndarray:
    """R x for snapshots x (..., C, H, W): rows reversed, odd channels negated (a new array)."""
    s = signs(channels).astype(x.dtype)
    return x[..., ::-1, :] * s[:, None, None]


def mirrored(ep):
    """The mirror image of an ``learn.data.EpisodeArrays``: frames R x_t, inputs -u_t, lift -C_L, probes at
    (x, -y); its path and content hash marked '#mirror' so that files and caches tell the two apart."""
    y0, y1 = ep.extent[2], ep.extent[3]
    check_extent(y0, y1)
    probes = None if ep.probe_xy is None else ep.probe_xy * np.array([1.0, -1.0])
    return replace(ep, path=Path(f"{ep.path}#mirror"), frames=np.ascontiguousarray(reflect(ep.frames, ep.channels)),
                   u=-ep.u, content_hash=f"{ep.content_hash}#mirror", probe_xy=probes,
                   cl=None if ep.cl is None else -ep.cl)


def parity_metric(jac: np.ndarray, channels: list[str] | tuple[str, ...], weight: float) -> np.ndarray:
    """Q = J'(P_a + w P_s)J (k, k) from the decoder's Jacobian rows jac (k, C, H, W) (row i = dz / dc_i):
    the antisymmetric part of a field change at weight 1, the symmetric part at ``weight``."""
    rj = reflect(jac, channels)
    anti = ((jac - rj) / 2).reshape(len(jac), -1)
    sym = ((jac + rj) / 2).reshape(len(jac), -1)
    return anti @ anti.T + weight * (sym @ sym.T)
