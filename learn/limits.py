"""What limits a latent linear model's predictions: the error each factor alone leaves.

Scored by the evaluation's protocol (``learn.evaluate``) on the same test sequences as the
model itself, for a model M with latents c = g(x) and input matrix B:

    <M>+globalA      A fitted once by ridge least squares over every consecutive pair of the
                     training frames, A = (Y - B U) X^T (X X^T + lambda I)^-1; the history only
                     gives c_0 - a predictor like any other (no future frames)
    <M>:hindsight    oracle: A fitted on the sequence's own L - 1 transitions, then the same
                     rollout from c_0 - the best single linear A for this sequence (reads the future)
    <M>:recon        oracle: g^-1(g(x_t)) - the floor of any prediction through the latent space

So protocol - globalA is what fitting A on 16 steps costs, hindsight what one linear A per
sequence can reach in the latent space at all, recon what the autoencoder (or the POD basis)
loses before any dynamics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from learn.data import EpisodeArrays, load_episodes
from learn.dynamics import DynamicsModel, LinearDynamics, ModelError
from learn.linear import clip_spectral_radius, fit_a, ridge_fit, rollout


class GlobalA:
    """A model's encoder, decoder and B with one A fitted over its training data."""

    linear_dynamics = True
    history = None

    def __init__(self, model: DynamicsModel, a: torch.Tensor):
        self.model, self.a = model, a
        self.name, self.meta = f"{model.name}+globalA", model.meta
        self.norm = getattr(model, "norm", None)
        self.max_radius = model.max_radius

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.encode(x)

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        return self.model.decode(c)

    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> LinearDynamics:
        a = self.a.to(c).expand(c.shape[0], -1, -1).contiguous()
        radius = self.max_radius if max_radius is None else max_radius
        if radius > 0:
            a = clip_spectral_radius(a, radius)
        return LinearDynamics(a, self.model.input_matrix() if u is not None else None, c[:, 0])

    def input_matrix(self) -> torch.Tensor | None:
        return self.model.input_matrix()

    def rollout(self, dyn: LinearDynamics, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        return dyn.rollout(u, steps)


def training_frames(model: DynamicsModel, data: list[Path] | None = None) -> list[EpisodeArrays]:
    """The model's training episodes (its ``model.json`` files, or ``data``), cut to the training block."""
    info = model.meta.get("data", {})
    paths = [Path(p) for p in (data or info.get("files", []))]
    missing = [str(p) for p in paths if not p.is_file()]
    if not paths or missing:
        raise ModelError(f"the model's training files {missing or '(none recorded)'} are not here: run from the "
                         "folder it was trained in, or give them with --train-data")
    eps = load_episodes(paths)
    frac = info.get("fractions", (1.0, 0.0, 0.0))
    if info.get("split", "time") == "time" and not data:
        for ep in eps:
            n = int(round(frac[0] * len(ep.frames)))
            ep.frames, ep.u = ep.frames[:n], ep.u[:n]
    return eps


@torch.no_grad()
def global_a(model: DynamicsModel, episodes: list[EpisodeArrays], ridge: float = 1.0) -> torch.Tensor:
    """A (k, k) by ridge least squares over every consecutive pair of frames of ``episodes``."""
    b = model.input_matrix()
    xs, ys = [], []
    for ep in episodes:
        c = model.encode(torch.from_numpy(ep.frames)).double()  # (N, k)
        y = c[1:]
        if b is not None:
            y = y - torch.from_numpy(ep.u[:-1]).double()[:, None] @ b.double().T
        xs.append(c[:-1])
        ys.append(y)
    x, y = torch.cat(xs), torch.cat(ys)  # (P, k)
    return ridge_fit(x, y, ridge).float()


def oracles(name: str, model: DynamicsModel, ridge: float = 1.0, max_radius: float | None = None) -> dict:
    """name:hindsight and name:recon, as ``evaluate(oracles=...)`` predictors f(truth, u); the
    hindsight A clipped to ``max_radius`` (None: the model's own)."""
    b = model.input_matrix()
    if b is not None and getattr(model, "delays", 0):  # a delay state's B: its first r rows act on the latent
        b = b[: model.r]
    radius = model.max_radius if max_radius is None else max_radius

    @torch.no_grad()
    def hindsight(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        c = model.encode(torch.from_numpy(x))  # (S, L, k)
        uu = torch.from_numpy(u)[..., None].to(c) if b is not None else None
        a = fit_a(c, uu, b, ridge=ridge)
        if radius > 0:
            a = clip_spectral_radius(a, radius)
        return model.decode(rollout(a, c[:, 0], c.shape[1], uu, b)).cpu().numpy()

    @torch.no_grad()
    def recon(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return model.decode(model.encode(torch.from_numpy(x))).cpu().numpy()

    return {f"{name}:hindsight": hindsight, f"{name}:recon": recon}


def limit_models(models: dict[str, DynamicsModel], train_data: list[Path] | None = None,
                 max_radius: float | None = None) -> tuple[dict, dict]:
    """The +globalA predictors (for models that refit A on the history) and the oracles of every
    linear model and of the delay model with mean-field terms - on its POD basis the floor and the best
    linear A in hindsight are those of the linear delay model (the hindsight A clipped to ``max_radius``;
    None: each model's own)."""
    extra, oracle_fns = {}, {}
    for name, m in models.items():
        if not m.linear_dynamics and not callable(getattr(m, "linearise", None)):  # the VBF: no latent to refit
            continue
        ridge = float(getattr(getattr(m, "config", None), "train", None).ridge) if hasattr(m, "config") else 1.0
        if m.name not in ("dmd", "hdmd", "hdmd_mf") and getattr(getattr(m, "net", None), "a", None) is None:  # not global already
            extra[f"{name}+globalA"] = GlobalA(m, global_a(m, training_frames(m, train_data), ridge))
        oracle_fns.update(oracles(name, m, ridge, max_radius))
    return extra, oracle_fns
