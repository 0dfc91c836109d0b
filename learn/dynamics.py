"""The one interface evaluation and MPC use, whatever model they hold.

A ``DynamicsModel`` maps physical snapshots to latent states, fits its dynamics from a
history of latents and inputs, rolls them out under given inputs and decodes them back::

    c = model.encode(x)                 # (..., C, H, W) physical  -> (..., k)
    dyn = model.fit_dynamics(c, u)      # c (B, n + 1, k), u (B, n)  -> model-specific state
                                        #   (LinearDynamics: A (B, k, k), B (k, m) for linear models)
    c_hat = model.rollout(dyn, u, T)    # (B, T, k): latents of frames 1..T of the history's start
    x_hat = model.decode(c_hat)         # (..., k) -> (..., C, H, W) physical

A linear model (``linear_dynamics``: Deep Koopman, Takeishi, DMD) fits c_{t+1} = A c_t + B u_t:
its ``fit_dynamics`` returns ``LinearDynamics`` with A clipped to ``max_radius`` (the model's own
``model.max_radius`` unless the caller names one: the MPC's ``mpc.max_radius``), and
``input_matrix()`` is its B (None when trained without inputs). MPC needs both.
``encode`` may return features rather than the state itself (the VBF's recognition inputs);
``history`` says how many transitions a model fits on at test time (None: ``eval.history``).
The models: ``learn.koopman`` (Deep Koopman, Morton et al. 2018, and the Takeishi et al.
2017 baseline), ``learn.vbf`` (Deep Variational Bayes Filter, Karl et al. 2017) and
``learn.dmd`` (DMDc on POD coefficients); ``learn.registry`` maps ``model.kind`` to them
and loads model folders (so that the arrows run one way: the models import this module,
the registry imports the models). Models are saved as a folder: ``model.pt`` (weights, normaliser and metadata
as tensors and strings, loaded with ``weights_only=True``) and ``model.json`` (the same
metadata, readable).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from learn.config import LearnConfig
from learn.data import Normaliser
from learn.files import save_folder
from learn.linear import rollout
from taichi_cfd.errors import ModelError



@runtime_checkable
class DynamicsModel(Protocol):
    name: str
    meta: dict
    history: int | None
    linear_dynamics: bool  # fit_dynamics gives LinearDynamics (c_{t+1} = A c_t + B u_t)
    max_radius: float  # the eigenvalue clip of A at prediction (0: A as fitted)

    def encode(self, x: torch.Tensor, grad: bool = False) -> torch.Tensor: ...

    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> Any: ...

    def input_matrix(self) -> torch.Tensor | None: ...

    def rollout(self, dyn: Any, u: torch.Tensor | None, steps: int) -> torch.Tensor: ...

    def decode(self, c: torch.Tensor) -> torch.Tensor: ...


@dataclass
class LinearDynamics:
    """c_{t+1} = A c_t + B u_t from c_1: a (B, k, k), b (k, m) or None, c1 (B, k)."""

    a: torch.Tensor
    b: torch.Tensor | None
    c1: torch.Tensor

    def rollout(self, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        """(B, steps, k) from c_1 under the inputs u (B, >= steps - 1); B u only where B exists."""
        uu = u[:, :steps - 1, None].to(self.c1) if self.b is not None else None
        return rollout(self.a, self.c1, steps, uu, self.b)


class NetworkModel:
    """A trained network behind the interface: weights, normaliser, config and metadata.

    Subclasses give ``name``, ``make_net`` (a module with ``encoder`` and ``decoder``, for a
    config, channels and grid), ``loss`` (the training objective of a batch, see
    ``learn.train``), ``fit_dynamics`` and ``rollout``. ``history``: the transitions the model fits its dynamics on at test time (None:
    the evaluation's ``eval.history``).
    """

    name = "network"
    history: int | None = None
    linear_dynamics = False
    fixed_dynamics = False  # True: fit_dynamics' A does not depend on the history (a learned global A)

    def __init__(self, net: torch.nn.Module, norm: Normaliser, config: LearnConfig, meta: dict):
        self.net, self.norm, self.config, self.meta = net, norm, config, meta
        self.max_radius = config.model.max_radius  # eigenvalue clip at prediction; 0: A as fitted

    @classmethod
    def make_net(cls, config: LearnConfig, channels: int, grid: tuple[int, int]) -> torch.nn.Module:
        raise NotImplementedError

    def loss(self, frames: torch.Tensor, idx: torch.Tensor, u: torch.Tensor | None, cfg,
             progress: float | None = None) -> torch.Tensor:
        """Training objective for windows ``frames[idx]``; ``progress`` = epochs done (None: validation)."""
        raise NotImplementedError

    def prepare(self, episodes, split) -> None:
        """Set up from the training data before the first epoch (a fresh model only; default: nothing)."""

    @classmethod
    def build(cls, config: LearnConfig, channels: list[str], grid: tuple[int, int], meta: dict,
              norm: Normaliser) -> "NetworkModel":
        net = cls.make_net(config, len(channels), tuple(grid))
        meta = {**meta, "kind": cls.name, "channels": list(channels), "grid": list(grid),
                "learn_config": config.to_dict()}
        return cls(net, norm, config, meta)

    @classmethod
    def for_training(cls, config: LearnConfig, episodes, split, norm: Normaliser, meta: dict,
                     init: "NetworkModel | None" = None) -> "NetworkModel":
        """The model a training run starts from (``learn.train.train`` then trains it): built for the
        config and ``meta['observation']``, with ``init``'s weights (its B included; an input matrix B it
        lacks starts at zero), else set up from the training data (``prepare``)."""
        grid = (meta["observation"]["ny"], meta["observation"]["nx"])
        model = cls.build(config, list(meta["observation"]["channels"]), grid, meta, norm)
        if init is not None:
            if not isinstance(init, NetworkModel) or init.name != cls.name:
                raise ModelError(f"--init needs a {cls.name} model folder, got {getattr(init, 'name', '?')}")
            # every weight, B too when both have one (a forced model fine-tuned); an unforced init has no B
            # (it starts at zero), and a forced init's B is dropped for an unforced model
            keep_b = getattr(model.net, "b", None) is not None
            state = {k: v for k, v in init.net.state_dict().items() if k != "b" or keep_b}
            try:
                missing, unexpected = model.net.load_state_dict(state, strict=False)
            except RuntimeError:  # tensors of other shapes
                missing, unexpected = ["?"], ["?"]
            if unexpected or set(missing) - {"b"}:
                raise ModelError("the --init model has another architecture (model.widths / model.latent) "
                                 "than the config's")
        if init is None:
            model.prepare(episodes, split)
        return model

    def input_matrix(self) -> torch.Tensor | None:
        """B (k, m) of the network (None: trained without inputs, or no linear dynamics)."""
        return getattr(self.net, "b", None)

    def to(self, device: str) -> "NetworkModel":
        self.net.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def encode(self, x: torch.Tensor, grad: bool = False) -> torch.Tensor:
        """(..., C, H, W) physical -> (..., k) by ``net.encoder``, 256 frames at a time; ``grad``: keep
        the graph (the MPC's sensitivity map, ``mpc.law``)."""
        self.net.eval()
        with torch.set_grad_enabled(grad):
            x = self.norm.apply(x.to(self.device, torch.float32))
            flat = x.reshape(-1, *x.shape[-3:])
            return torch.cat([self.net.encoder(part) for part in torch.split(flat, 256)]).reshape(*x.shape[:-3], -1)

    @torch.no_grad()
    def decode(self, c: torch.Tensor) -> torch.Tensor:
        """(..., k) -> (..., C, H, W) physical by ``net.decoder``."""
        self.net.eval()
        flat = c.reshape(-1, c.shape[-1]).to(self.device)
        x = torch.cat([self.net.decoder(part) for part in torch.split(flat, 256)])
        return self.norm.invert(x).reshape(*c.shape[:-1], *x.shape[1:])

    def save(self, folder: Path) -> Path:
        return save_folder(folder, {"state": self.net.state_dict(), "norm_mean": torch.from_numpy(self.norm.mean),
                                    "norm_std": torch.from_numpy(self.norm.std)}, self.meta)

    @classmethod
    def from_blob(cls, blob: dict, meta: dict) -> "NetworkModel":
        cfg = LearnConfig.from_dict(meta["learn_config"])
        norm = Normaliser(blob["norm_mean"].numpy(), blob["norm_std"].numpy())
        model = cls.build(cfg, meta["channels"], tuple(meta["grid"]), meta, norm)
        model.net.load_state_dict(blob["state"])
        return model


def check_data(model: DynamicsModel, channels: list[str], grid: tuple[int, int], source: str) -> None:
    """Refuse data whose channels or grid differ from what the model was trained on."""
    if list(channels) != list(model.meta["channels"]):
        raise ModelError(f"{source}: channels {list(channels)} differ from the model's {model.meta['channels']}; "
                         "simulate with the model's observation settings or train on this data")
    if tuple(grid) != tuple(model.meta["grid"]):
        g = model.meta["grid"]
        raise ModelError(f"{source}: grid {grid[0]} x {grid[1]} differs from the model's {g[0]} x {g[1]} "
                         "(it was trained on another observation grid); resimulate or retrain")
