"""The one interface evaluation and MPC use, whatever model they hold.

A ``DynamicsModel`` maps physical snapshots to latent states, fits its dynamics from a
history of latents and inputs, rolls them out under given inputs and decodes them back::

    c = model.encode(x)                 # (..., C, H, W) physical  -> (..., k)
    dyn = model.fit_dynamics(c, u)      # c (B, n + 1, k), u (B, n)  -> model-specific state
    c_hat = model.rollout(dyn, u, T)    # (B, T, k): latents of frames 1..T of the history's start
    x_hat = model.decode(c_hat)         # (..., k) -> (..., C, H, W) physical

``KoopmanModel`` is the Deep Koopman model: c_{t+1} = A c_t + B u_t with A fitted by ridge
least squares on the history and the global B learned in training; eigenvalues of A beyond
``model.max_radius`` are scaled back onto it (a 16-step history cannot tell slow growth
from noise, and one growing mode ruins a 128-step prediction). Models are saved as a
folder: ``model.pt`` (weights, normaliser and metadata as tensors and strings, loaded with
``weights_only=True``) and ``model.json`` (the same metadata, readable).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from learn.config import LearnConfig
from learn.data import Normaliser
from learn.linear import clip_spectral_radius, fit_a, rollout
from learn.model import KoopmanAutoencoder
from taichi_cfd.datafile import write_json_atomic


def save_atomic(obj: dict, path: Path) -> None:
    """torch.save to a temp file beside ``path``, then rename over it."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_folder(folder: Path, blob: dict, meta: dict) -> Path:
    """A model folder: ``model.pt`` (the blob plus the metadata as JSON text) and ``model.json``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_atomic({**blob, "meta": json.dumps(meta, sort_keys=True)}, folder / "model.pt")
    write_json_atomic(folder / "model.json", meta)
    return folder / "model.pt"


class ModelError(ValueError):
    """A model folder that is missing, malformed or does not fit the data; says what to do."""


@runtime_checkable
class DynamicsModel(Protocol):
    name: str
    meta: dict

    def encode(self, x: torch.Tensor) -> torch.Tensor: ...

    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None) -> Any: ...

    def rollout(self, dyn: Any, u: torch.Tensor | None, steps: int) -> torch.Tensor: ...

    def decode(self, c: torch.Tensor) -> torch.Tensor: ...


@dataclass
class LinearDynamics:
    """c_{t+1} = A c_t + B u_t from c_1: a (B, k, k), b (k, m) or None, c1 (B, k)."""

    a: torch.Tensor
    b: torch.Tensor | None
    c1: torch.Tensor


class KoopmanModel:
    """Deep Koopman with control (Morton et al. 2018) behind the ``DynamicsModel`` interface."""

    name = "koopman"

    def __init__(self, net: KoopmanAutoencoder, norm: Normaliser, config: LearnConfig, meta: dict):
        self.net, self.norm, self.config, self.meta = net, norm, config, meta
        self.max_radius = config.model.max_radius  # eigenvalue clip at prediction; 0: A as fitted

    @classmethod
    def build(cls, config: LearnConfig, channels: list[str], grid: tuple[int, int], meta: dict,
              norm: Normaliser) -> "KoopmanModel":
        m = config.model
        net = KoopmanAutoencoder(len(channels), grid[0], grid[1], m.widths, m.latent, 1 if m.forced else 0)
        meta = {**meta, "kind": cls.name, "channels": list(channels), "grid": list(grid),
                "learn_config": config.to_dict()}
        return cls(net, norm, config, meta)

    @classmethod
    def train_new(cls, config: LearnConfig, episodes, split, norm: Normaliser, meta: dict, out_dir: Path,
                  resume: bool = False, device: str = "cpu", progress: bool = False,
                  init: "KoopmanModel | None" = None) -> tuple["KoopmanModel", dict]:
        """Build (optionally from ``init``'s weights; a B it lacks starts at zero) and train; the folder is ``out_dir``."""
        from learn.train import train  # the trainer knows this class, not the other way round

        grid = (meta["observation"]["ny"], meta["observation"]["nx"])
        model = cls.build(config, list(meta["observation"]["channels"]), grid, meta, norm)
        if init is not None:
            state = {k: v for k, v in init.net.state_dict().items() if k != "b"}
            try:
                missing, unexpected = model.net.load_state_dict(state, strict=False)
            except RuntimeError:  # tensors of other shapes
                missing, unexpected = ["?"], ["?"]
            if unexpected or set(missing) - {"b"}:
                raise ModelError("the --init model has another architecture (model.widths / model.latent) "
                                 "than the config's")
        hist = train(model, episodes, split, config.train, out_dir, resume=resume, device=device, progress=progress)
        return model, hist

    def to(self, device: str) -> "KoopmanModel":
        self.net.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> torch.Tensor:
        self.net.eval()
        x = self.norm.apply(x.to(self.device, torch.float32))
        return torch.cat([self.net.encode(part) for part in torch.split(x, 256)])

    @torch.no_grad()
    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None) -> LinearDynamics:
        """A from all n transitions of the history c (B, n + 1, k), inputs u (B, >= n)."""
        n = c.shape[1] - 1
        b = self.net.b
        uu = u[:, :n, None].to(c) if (b is not None and u is not None) else None
        a = fit_a(c, uu, b if uu is not None else None, n=n, ridge=self.config.train.ridge)
        if self.max_radius > 0:
            a = clip_spectral_radius(a, self.max_radius)
        return LinearDynamics(a, b if uu is not None else None, c[:, 0])

    @torch.no_grad()
    def rollout(self, dyn: LinearDynamics, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        uu = u[:, :steps - 1, None].to(dyn.c1) if dyn.b is not None else None
        return rollout(dyn.a, dyn.c1, steps, uu, dyn.b)

    @torch.no_grad()
    def decode(self, c: torch.Tensor) -> torch.Tensor:
        self.net.eval()
        lead = c.shape[:-1]
        flat = c.reshape(-1, c.shape[-1]).to(self.device)
        x = torch.cat([self.net.decode(part) for part in torch.split(flat, 256)])
        return self.norm.invert(x).reshape(*lead, *x.shape[1:])

    # -- files -------------------------------------------------------------------------
    def save(self, folder: Path) -> Path:
        return save_folder(folder, {"state": self.net.state_dict(), "norm_mean": torch.from_numpy(self.norm.mean),
                                    "norm_std": torch.from_numpy(self.norm.std)}, self.meta)

    @classmethod
    def from_blob(cls, blob: dict, meta: dict) -> "KoopmanModel":
        cfg = LearnConfig.from_dict(meta["learn_config"])
        norm = Normaliser(blob["norm_mean"].numpy(), blob["norm_std"].numpy())
        model = cls.build(cfg, meta["channels"], tuple(meta["grid"]), meta, norm)
        model.net.load_state_dict(blob["state"])
        return model


def model_classes() -> dict[str, type]:
    """The registry: model.kind -> class (each has train_new, from_blob and the interface)."""
    from learn.dmd import DMDModel  # imported here: learn.dmd builds on this module

    return {"koopman": KoopmanModel, "dmd": DMDModel}


def load_model(folder: str | Path, device: str = "cpu") -> DynamicsModel:
    """A saved model folder -> its ``DynamicsModel``; clear errors for what is missing."""
    path = Path(folder) / "model.pt"
    if not path.is_file():
        raise ModelError(f"{path} not found: train a model first (koop train --out {folder})")
    try:
        blob = torch.load(path, weights_only=True, map_location=device)
        meta = json.loads(blob["meta"])
    except Exception as e:  # a foreign or damaged file
        raise ModelError(f"{path}: not a koop model file ({e})") from None
    kind, classes = meta.get("kind"), model_classes()
    if kind not in classes:
        raise ModelError(f"{path}: model kind {kind!r} is not one of {', '.join(classes)}")
    return classes[kind].from_blob(blob, meta).to(device)


def check_data(model: DynamicsModel, channels: list[str], grid: tuple[int, int], source: str) -> None:
    """Refuse data whose channels or grid differ from what the model was trained on."""
    if list(channels) != list(model.meta["channels"]):
        raise ModelError(f"{source}: channels {list(channels)} differ from the model's {model.meta['channels']}; "
                         "simulate with the model's observation settings or train on this data")
    if tuple(grid) != tuple(model.meta["grid"]):
        g = model.meta["grid"]
        raise ModelError(f"{source}: grid {grid[0]} x {grid[1]} differs from the model's {g[0]} x {g[1]} "
                         "(it was trained on another observation grid); resimulate or retrain")
