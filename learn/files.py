"""Model folders on disk: ``model.pt`` (torch.save, written atomically) and ``model.json``."""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path

import torch

from taichi_cfd.datafile import atomic_path, write_json_atomic
from taichi_cfd.errors import ModelError


def save_atomic(obj: dict, path: Path) -> None:
    """torch.save to a temp file beside ``path``, flushed to disk, then renamed over it."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_torch(path: Path, hint: str, device: str = "cpu") -> dict:
    """``torch.load(weights_only=True)`` of a file koop wrote; a damaged, truncated or foreign file
    is a ``ModelError`` that names it and says what to do (``hint``), never torch's own advice."""

    path = Path(path)
    if path.stat().st_size == 0:
        raise ModelError(f"{path}: the file is empty (0 bytes); {hint}")
    try:
        with warnings.catch_warnings():  # torch's own advice about weights_only is not for koop's users
            warnings.simplefilter("ignore")
            blob = torch.load(path, weights_only=True, map_location=device)
    except pickle.UnpicklingError as e:
        if "unsupported global" not in str(e).lower():  # not a forbidden object: damaged bytes
            raise ModelError(f"{path}: damaged or not written by koop (UnpicklingError); {hint}") from None
        raise ModelError(f"{path}: holds objects other than tensors and plain data, so koop refuses to load it "
                         f"(loading it could run code); {hint}") from None
    except Exception as e:  # truncated, garbage, another format
        raise ModelError(f"{path}: damaged or not written by koop ({type(e).__name__}); {hint}") from None
    if not isinstance(blob, dict):
        raise ModelError(f"{path}: holds a {type(blob).__name__}, not a koop dictionary; {hint}")
    return blob


def require_finite(state: dict, path: Path, hint: str) -> None:
    """Every tensor of a state dict is finite, else a ``ModelError`` naming the first that is not."""

    for name, t in state.items():
        if torch.is_tensor(t) and t.is_floating_point() and not torch.isfinite(t).all():
            raise ModelError(f"{path}: weight {name!r} holds NaN or inf; {hint}")


def save_folder(folder: Path, blob: dict, meta: dict) -> Path:
    """A model folder: ``model.pt`` (the blob plus the metadata as JSON text) and ``model.json``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_atomic({**blob, "meta": json.dumps(meta, sort_keys=True)}, folder / "model.pt")
    write_json_atomic(folder / "model.json", meta)
    return folder / "model.pt"
