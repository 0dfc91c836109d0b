"""Result records: a typed result (a dataclass) as the JSON record of a summary or ``--json``."""

from __future__ import annotations

from dataclasses import asdict


def set_fields(result) -> dict:
    """A typed result's JSON record: its dataclass fields, less those left None (not this kind of run)."""
    return {k: v for k, v in asdict(result).items() if v is not None}
