"""The model registry: ``model.kind`` -> class, and loading a saved model folder.

Kept apart from ``learn.dynamics`` (the interface every model builds on), so that imports run
one way: dynamics <- koopman, dmd, vbf <- registry <- pipeline, mpc.
"""

from __future__ import annotations

import json
from pathlib import Path

from learn.dmd import DMDModel
from learn.hankel import HankelDMDModel
from learn.dynamics import DynamicsModel, ModelError
from learn.files import load_torch, require_finite
from learn.koopman import KoopmanModel, TakeishiModel
from learn.vbf import VBFModel


def model_classes() -> dict[str, type]:
    """The registry: model.kind -> class (each has from_blob and the interface; a new one comes from
    ``learn.pipeline.train_model``: ``for_training`` and ``learn.train`` for networks, ``fit_new`` for DMD)."""
    return {"koopman": KoopmanModel, "takeishi": TakeishiModel, "vbf": VBFModel, "dmd": DMDModel,
            "hdmd": HankelDMDModel}


def load_model(folder: str | Path, device: str = "cpu") -> DynamicsModel:
    """A saved model folder -> its ``DynamicsModel``; clear errors for what is missing."""
    path = Path(folder) / "model.pt"
    if not path.is_file():
        raise ModelError(f"{path} not found: train a model first (koop train --out {folder})")
    hint = f"train it again (koop train --out {folder})"
    blob = load_torch(path, hint, device)
    try:
        meta = json.loads(blob["meta"])
    except (KeyError, TypeError, ValueError):
        raise ModelError(f"{path}: its metadata ('meta') is missing or not JSON; {hint}") from None
    kind, classes = meta.get("kind"), model_classes()
    if kind not in classes:
        raise ModelError(f"{path}: model kind {kind!r} is not one of {', '.join(classes)}")
    require_finite({**blob, **(blob["state"] if isinstance(blob.get("state"), dict) else {})}, path, hint)
    try:
        model = classes[kind].from_blob(blob, meta)
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        if isinstance(e, ModelError):
            raise
        first = str(e).strip().splitlines()[0][:160]
        raise ModelError(f"{path}: its weights do not fit the architecture in its metadata ({first}); {hint}") from None
    return model.to(device)
