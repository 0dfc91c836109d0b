"""The model registry: ``model.kind`` -> class, and loading a saved model folder.

Kept apart from ``learn.dynamics`` (the interface every model builds on), so that imports run
one way: dynamics <- koopman, dmd, vbf <- registry <- pipeline, mpc.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from learn.dmd import DMDModel
from learn.dynamics import DynamicsModel, ModelError
from learn.koopman import KoopmanModel, TakeishiModel
from learn.vbf import VBFModel


def model_classes() -> dict[str, type]:
    """The registry: model.kind -> class (each has train_new, from_blob and the interface)."""
    return {"koopman": KoopmanModel, "takeishi": TakeishiModel, "vbf": VBFModel, "dmd": DMDModel}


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
