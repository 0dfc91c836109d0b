"""DMD with control on POD coefficients: the classical linear answer (issue: baselines).

Training frames, normalised and flattened, z_t (D,); the first r right singular vectors of
the training matrix Z (N, D) are the POD modes Phi (r, D); coefficients a_t = Phi z_t. One
global linear model a_{t+1} = A a_t + B u_t is fitted by least squares over every pair of
consecutive training frames:

    [A B] = argmin sum_t ||a_{t+1} - A a_t - B u_t||^2 = A1 [A0; U0]^+ .

Behind the ``DynamicsModel`` interface the history only supplies the initial state (A and B
are global); ``max_radius`` clips A's eigenvalues at prediction like the Koopman model.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import torch

from learn.config import LearnConfig
from learn.data import EpisodeArrays, Normaliser
from learn.dynamics import LinearDynamics, ModelError
from learn.files import save_folder
from learn.linear import clip_spectral_radius, pod

CHUNK = 256  # frames (or delay runs) of the one-step error evaluated at once: a bounded memory for any data size
_POD: dict[str, tuple[torch.Tensor, float, torch.Tensor]] = {}  # the last POD ``frame_pod`` computed, by its inputs


def frame_pod(episodes: list[EpisodeArrays], frames: list[tuple[int, int]], norm: Normaliser,
              r: int) -> tuple[torch.Tensor, float, torch.Tensor]:
    """(modes Phi (r, D), their energy fraction, coefficients (N, r) of the listed frames) of the normalised frames
    ``frames`` (episode, index): ``pod`` of z (N, D), float64. The last result is kept, keyed by the frames' bytes,
    the normaliser and r: the demo fits DMD and both delay models on the same frames, and the POD - the Gram
    matrix of some 3300 x 32768 frames and its eigenvectors - is then computed once instead of three times."""
    h = hashlib.sha256(f"{r} {len(frames)}".encode())
    for a in (norm.mean, norm.std):
        h.update(np.ascontiguousarray(a).tobytes())
    for e, i in frames:
        h.update(np.ascontiguousarray(episodes[e].frames[i]).tobytes())
    key = h.hexdigest()
    if key not in _POD:
        z = norm.apply(torch.from_numpy(np.stack([episodes[e].frames[i] for e, i in frames]))).flatten(1).double()
        modes, energy = pod(z, r)
        _POD.clear()  # one entry: a bounded memory
        _POD[key] = (modes, energy, z @ modes.T)
    return _POD[key]


class DMDModel:
    name = "dmd"
    linear_dynamics = True  # MPC can use it
    history = None  # A and B are global: the history only gives the initial state
    fixed_dynamics = True  # fit_dynamics' A is the same whatever the history (the MPC forms it once)

    def __init__(self, modes: torch.Tensor, a: torch.Tensor, b: torch.Tensor | None, norm: Normaliser,
                 config: LearnConfig, meta: dict):
        self.modes, self.a, self.b, self.norm, self.config, self.meta = modes, a, b, norm, config, meta
        self.shape = (len(meta["channels"]), *meta["grid"])  # (C, H, W)
        self.max_radius = config.model.max_radius

    @classmethod
    def fit(cls, config: LearnConfig, episodes: list[EpisodeArrays], frames: list[tuple[int, int]],
            norm: Normaliser, meta: dict, val_frames: list[tuple[int, int]] | None = None) -> "DMDModel":
        """POD of the given training frames (episode, index), then least squares on their consecutive pairs
        (``val_frames`` unused: nothing is selected)."""
        r, forced = config.model.latent, config.model.forced
        modes, energy, coef = frame_pod(episodes, frames, norm, r)  # (r, D), (N, r)
        pos = {f: k for k, f in enumerate(frames)}
        pairs = [(pos[(e, i)], pos[(e, i + 1)]) for e, i in frames if (e, i + 1) in pos]
        src, dst = zip(*pairs)
        x0 = coef[list(src)]  # (P, r)
        if forced:
            u0 = torch.tensor([float(episodes[frames[k][0]].u[frames[k][1]]) for k in src], dtype=torch.float64)
            x0 = torch.cat([x0, u0[:, None]], dim=1)  # (P, r + 1)
        ab = torch.linalg.lstsq(x0, coef[list(dst)]).solution.T  # (r, r [+ 1])
        a, b = ab[:, :r], (ab[:, r:] if forced else None)
        meta = {**meta, "kind": cls.name, "learn_config": config.to_dict(),
                "pod_energy": energy}
        return cls(modes.float(), a.float(), None if b is None else b.float(), norm, config, meta)

    @classmethod
    def fit_new(cls, config: LearnConfig, episodes, split, norm: Normaliser, meta: dict, out_dir: Path,
                init=None) -> tuple["DMDModel", dict]:
        """Closed-form fit on the training frames and, where it selects nothing on them, the validation frames
        (``selects_on_validation``), saved as the model folder ``out_dir`` (no training run: nothing to resume, CPU
        only); the one-step error on train and validation frames as history (``meta['fit_frames']`` says which
        frames the fit saw)."""
        if init is not None:
            raise ModelError("--init applies to trained networks, not to DMD")
        t0 = time.perf_counter()
        window = config.train.window
        obs = meta["observation"]
        meta = {**meta, "channels": list(obs["channels"]), "grid": [obs["ny"], obs["nx"]]}
        frames = {k: sorted({(e, i + j) for e, i in split[k] for j in range(window)}) for k in ("train", "val")}
        # a closed-form fit that selects nothing on the validation frames fits on them too, so that it uses every
        # non-test frame (its validation error is then in-sample); only hdmd's rollout refinement picks its iterate
        # there and keeps them out
        held = cls.selects_on_validation(config)
        fit_frames = frames["train"] if held else sorted(set(frames["train"]) | set(frames["val"]))
        model = cls.fit(config, episodes, fit_frames, norm, {**meta, "fit_frames": "train" if held else "train + val"},
                        val_frames=frames["val"] if held else None)
        errs = [model.one_step_error(episodes, frames[k] or frames["train"]) for k in ("train", "val")]
        hist = {"epoch": [1], "train": [errs[0]], "val": [errs[1]], "lr": [0.0], "wall_s": [time.perf_counter() - t0]}
        model.meta["history"] = hist
        model.save(out_dir)
        return model, hist

    @staticmethod
    def selects_on_validation(config: LearnConfig) -> bool:
        """Whether the fit picks anything on the validation frames (DMD: no, they join the fit)."""
        return False

    def one_step_error(self, episodes: list[EpisodeArrays], frames: list[tuple[int, int]]) -> float:
        """Mean squared one-step prediction error on normalised frames (the decoded a_{t+1} vs z_{t+1})."""
        pos = set(frames)
        pairs = [(e, i) for e, i in frames if (e, i + 1) in pos]
        total = 0.0
        for j in range(0, len(pairs), CHUNK):  # in chunks: every frame twice at once would not fit in memory
            part = pairs[j: j + CHUNK]
            x0 = torch.from_numpy(np.stack([episodes[e].frames[i] for e, i in part]))
            x1 = torch.from_numpy(np.stack([episodes[e].frames[i + 1] for e, i in part]))
            u = torch.tensor([[float(episodes[e].u[i])] for e, i in part])
            c1 = self.encode(x0) @ self.a.T + (u @ self.b.T if self.b is not None else 0.0)
            total += float(((self.norm.apply(self.decode(c1)) - self.norm.apply(x1)) ** 2).sum())
        return total / (len(pairs) * int(np.prod(episodes[0].frames.shape[1:])))

    def last_seen(self, history: int) -> int:
        """The prediction starts from the first frame's coefficients (A and B are global): frame 0."""
        return 0

    def to(self, device: str) -> "DMDModel":
        return self  # a few small matrices: stays on the CPU

    def encode(self, x: torch.Tensor, grad: bool = False) -> torch.Tensor:  # (..., C, H, W) -> (..., r); linear
        z = self.norm.apply(x.float())
        return z.reshape(*x.shape[:-3], -1) @ self.modes.T

    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> LinearDynamics:
        """The global A and B (``ridge`` is unused: nothing is refitted); A clipped to ``max_radius``
        (default: ``self.max_radius``)."""
        a = self.a.expand(c.shape[0], -1, -1)
        radius = self.max_radius if max_radius is None else max_radius
        if radius > 0:
            a = clip_spectral_radius(a.contiguous(), radius)
        return LinearDynamics(a, self.b if u is not None else None, c[:, 0])

    def rollout(self, dyn: LinearDynamics, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        return dyn.rollout(u, steps)

    def input_matrix(self) -> torch.Tensor | None:
        return self.b

    def decode(self, c: torch.Tensor) -> torch.Tensor:  # (..., r) -> (..., C, H, W)
        z = (c.float() @ self.modes).reshape(*c.shape[:-1], *self.shape)
        return self.norm.invert(z)

    def save(self, folder: Path) -> Path:
        return save_folder(folder, {"modes": self.modes, "a": self.a,
                                    "b": self.b if self.b is not None else torch.zeros(0),
                                    "norm_mean": torch.from_numpy(self.norm.mean),
                                    "norm_std": torch.from_numpy(self.norm.std)}, self.meta)

    @classmethod
    def from_blob(cls, blob: dict, meta: dict) -> "DMDModel":
        cfg = LearnConfig.from_dict(meta["learn_config"])
        norm = Normaliser(blob["norm_mean"].numpy(), blob["norm_std"].numpy())
        b = blob["b"] if blob["b"].numel() else None
        return cls(blob["modes"], blob["a"], b, norm, cfg, meta)
