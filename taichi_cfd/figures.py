"""Figures on disk: the one way koop saves a matplotlib figure (matplotlib is imported on call)."""

from __future__ import annotations

from pathlib import Path

from taichi_cfd.datafile import atomic_path

# matplotlib is imported where it is used: a module that saves figures starts without it


def save_figure(fig, path: Path | str, **savefig) -> Path:
    """Write a matplotlib figure through ``atomic_path`` (``savefig``: dpi, bbox_inches, ...) and
    close it: the one way koop saves a figure."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, **savefig)
    plt.close(fig)
    return Path(path)
