"""Model folders on disk: ``model.pt`` (torch.save, written atomically) and ``model.json``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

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
