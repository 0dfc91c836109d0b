"""Training data from ``koop sim`` episode files: staggered windows, splits, normalisation.

A window is T + 1 consecutive snapshots of one episode (the paper: T + 1 = 33) with the
inputs applied after each; windows never straddle two episodes. The split is by
contiguous time blocks of each episode (train | validation | test) or by whole episodes,
so that no test window shares a snapshot with a training window. Per-channel mean and
standard deviation come from the training frames only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from taichi_cfd.campaign import MANIFEST
from taichi_cfd.datafile import DataFileError, open_episode


@dataclass
class EpisodeArrays:
    """One episode in memory: frames (N, C, H, W) float32, inputs u (N,) float32."""

    path: Path
    frames: np.ndarray
    u: np.ndarray
    channels: list[str]
    content_hash: str
    extent: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    """Observation grid x_min, x_max, y_min, y_max in D."""
    probe_xy: np.ndarray | None = None
    """Probe points (P, 2) in D."""
    truncated: bool = False
    """The run that wrote it was interrupted (Ctrl-C): fewer snapshots than it was set up for."""
    signal: str = ""
    """What drove the input: the open-loop signal (chirp, steps, ...) or the policy (feedback, mpc, ...)."""
    cl: np.ndarray | None = None
    """Lift coefficient (N,) at the snapshots."""


def signal_kind(attrs: dict, config: dict) -> str:
    """The signal kind of an episode file: its policy's kind, or the open-loop signal's."""
    try:
        pol = json.loads(attrs.get("policy", "{}"))
    except (TypeError, ValueError):
        pol = {}
    if pol.get("kind") and pol["kind"] != "signal":
        return str(pol["kind"])
    return str(pol.get("signal") or config.get("forcing", {}).get("kind", "unknown"))


def truncation_warnings(episodes: list[EpisodeArrays]) -> list[str]:
    """One line per interrupted episode: it is used as it is, and how to finish it."""
    return [f"{ep.path}: interrupted (marked truncated, {len(ep.frames)} snapshots); used as it is - finish it "
            "with koop sim --resume" for ep in episodes if ep.truncated]


class ObservationMismatch(DataFileError):
    """A readable episode whose channels or observation grid differ from the expected ones (given, or
    the first file's): the one refusal of ``load_episodes`` that is about the observation settings."""


def folder_refusal(folder: Path) -> str:
    """What to say of a folder given as an episode file: a campaign's manifest, or its episode files."""
    if (folder / MANIFEST).is_file():
        return (f"{folder}: is a campaign folder, not an episode file; give {folder / MANIFEST} "
                "(its finished episodes)")
    return f"{folder}: is a folder, not an episode file; give the episode files (.h5) in it"


def load_episodes(paths: list[str | Path], channels: list[str] | None = None,
                  grid_shape: tuple[int, int] | None = None) -> list[EpisodeArrays]:
    """Read episode files; refuse (naming the file) a folder, a file that is not a readable episode
    (``open_episode``), one holding NaN or inf, and (``ObservationMismatch``) one whose channels or grid differ.
    A file listed n times (data weighted n times) is read once and stands n times in the list: the same arrays."""
    out, seen = [], {}
    for p in paths:
        key = Path(p).resolve()
        if key in seen:  # a file listed again (weighted data): the same arrays, not a second copy in memory
            out.append(seen[key])
            continue
        if Path(p).is_dir():
            raise DataFileError(folder_refusal(Path(p)))
        with open_episode(p) as ep:
            ch = ep.channels
            shape = tuple(ep.snapshots.shape[2:])
            want_ch = channels if channels is not None else (out[0].channels if out else ch)
            want_shape = grid_shape if grid_shape is not None else (out[0].frames.shape[2:] if out else shape)
            if list(ch) != list(want_ch):
                raise ObservationMismatch(f"{p}: channels {ch} differ from the expected {list(want_ch)}")
            if tuple(shape) != tuple(want_shape):
                raise ObservationMismatch(f"{p}: grid {shape[0]} x {shape[1]} differs from the expected "
                                          f"{want_shape[0]} x {want_shape[1]}")
            frames = ep.snapshots[...].astype(np.float32)
            bad = ~np.isfinite(frames).reshape(len(frames), -1).all(axis=1) | ~np.isfinite(ep.u)
            if bad.any():
                raise DataFileError(f"{p}: snapshot row {int(np.argmax(bad))} holds NaN or inf ({int(bad.sum())} rows "
                                    "in all); the run that wrote it blew up: simulate it again")
            out.append(EpisodeArrays(Path(p), frames, ep.u.astype(np.float32),
                                     list(ch), str(ep.attrs.get("content_hash", "")),
                                     tuple(float(v) for v in ep.attrs["grid_extent"]), ep.probe_xy.copy(),
                                     ep.truncated, signal_kind(ep.attrs, ep.config), ep.cl.astype(np.float64)))
            seen[key] = out[-1]
    return out


def split_windows(lengths: list[int], window: int, stride: int = 1, fractions=(0.8, 0.1, 0.1),
                  by: str = "time") -> dict[str, list[tuple[int, int]]]:
    """(episode, start) of every window in each split.

    ``by='time'``: each episode is cut into contiguous blocks in the given fractions and
    windows lie inside one block; ``by='episode'``: whole episodes go to the splits in order.
    """
    if by not in ("time", "episode"):
        raise ValueError(f"split by {by!r}: use 'time' or 'episode'")
    names = ("train", "val", "test")
    out: dict[str, list[tuple[int, int]]] = {k: [] for k in names}
    if by == "episode":
        cuts = np.round(np.cumsum((0.0, *fractions)) * len(lengths)).astype(int)
        for s, name in enumerate(names):
            for e in range(cuts[s], cuts[s + 1]):
                out[name] += [(e, i) for i in range(0, lengths[e] - window + 1, stride)]
        return out
    for e, n in enumerate(lengths):
        cuts = np.round(np.cumsum((0.0, *fractions)) * n).astype(int)
        for s, name in enumerate(names):
            out[name] += [(e, i) for i in range(cuts[s], cuts[s + 1] - window + 1, stride)]
    return out


@dataclass(frozen=True)
class Normaliser:
    """Standardisation x' = (x - mean) / std with std per channel (C,).

    ``mean`` is per channel (C,) - the paper's standardisation - or per point (C, H, W), the
    time-mean field, so that the network sees the fluctuations about it at unit variance.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, episodes: list[EpisodeArrays], windows: list[tuple[int, int]], window: int,
            mode: str = "channel", centre: np.ndarray | None = None) -> "Normaliser":
        """The standardisation of the listed windows' frames; ``centre`` (C, H, W), with mode 'field': the
        point subtracted in place of their time-mean field (the std then of the deviations from it)."""
        if mode not in ("channel", "field"):
            raise ValueError(f"normalisation {mode!r}: use 'channel' or 'field'")
        frames = sorted({(e, i + k) for e, i in windows for k in range(window)})
        shape = episodes[0].frames.shape[1:]
        s1, s2 = np.zeros(shape), np.zeros(shape)
        for e, i in frames:  # float64 sums, frame by frame
            f = episodes[e].frames[i].astype(np.float64)
            s1 += f
            s2 += f * f
        n = len(frames)
        field_mean = s1 / n  # (C, H, W)
        if mode == "field" and centre is not None:  # the mean square deviation from the centre
            c = np.asarray(centre, np.float64)
            var = (s2 / n - 2 * c * field_mean + c**2).mean(axis=(1, 2))
            mean = c
        elif mode == "field":  # variance of the fluctuations about the time-mean field
            var = (s2 / n - field_mean**2).mean(axis=(1, 2))
            mean = field_mean
        else:
            mean = field_mean.mean(axis=(1, 2))
            var = (s2 / n).mean(axis=(1, 2)) - mean**2
        std = np.sqrt(np.maximum(var, 0.0))
        return cls(mean.astype(np.float32), np.where(std > 0, std, 1.0).astype(np.float32))

    def _ms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = torch.as_tensor(self.mean, device=x.device)
        m = m[:, None, None] if m.ndim == 1 else m
        return m, torch.as_tensor(self.std, device=x.device)[:, None, None]

    def apply(self, x: torch.Tensor) -> torch.Tensor:  # (..., C, H, W)
        m, s = self._ms(x)
        return (x - m) / s

    def invert(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self._ms(x)
        return x * s + m


def gather(episodes: list[EpisodeArrays], windows: list[tuple[int, int]], window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames (B, window, C, H, W) and inputs (B, window) of the given windows."""
    x = np.stack([episodes[e].frames[i: i + window] for e, i in windows])
    u = np.stack([episodes[e].u[i: i + window] for e, i in windows])
    return torch.from_numpy(x), torch.from_numpy(u)
