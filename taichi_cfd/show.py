"""``koop show``: a file's summary, a figure of one snapshot's channels, a vorticity GIF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from taichi_cfd.datafile import Episode

LABELS = {"rho": "$\\rho/\\rho_0$", "mx": "$\\rho u/\\rho_0 U$", "my": "$\\rho v/\\rho_0 U$",
          "energy": "$E/\\rho_0 U^2$", "ux": "$u/U$", "uy": "$v/U$", "p": "$p/\\rho_0 U^2$",
          "vorticity": "$\\omega_z D/U$"}


def summary_rows(ep: Episode) -> list[tuple[str, str]]:
    a = ep.attrs
    info = json.loads(a.get("summary", "{}"))
    h, w = ep.snapshots.shape[2:]
    rows = [("file", str(ep.path)), ("kind", str(a.get("kind"))), ("Re", f"{a.get('re'):g}"),
            ("snapshots", f"{ep.snapshots.shape[0]} x {len(ep.channels)} x {h} x {w}"),
            ("channels", ", ".join(ep.channels)), ("grid extent [D]", str([float(x) for x in a.get("grid_extent")])),
            ("t [D/U]", f"{ep.t[0]:.2f} .. {ep.t[-1]:.2f}" if len(ep.t) else "-"),
            ("u range", f"{ep.u.min():+.3f} .. {ep.u.max():+.3f}" if len(ep.u) else "-"),
            ("C_D mean", f"{np.mean(ep.cd):.4f}" if len(ep.cd) else "-"),
            ("truncated", str(ep.truncated)), ("content hash", str(a.get("content_hash", ""))[:16] + "..."),
            ("version", str(a.get("version")))]
    for k in ("st", "cl_amplitude", "developed", "warmup_t", "residual_last", "converged", "asymmetry", "wall_s"):
        if k in info:
            v = info[k]
            rows.append((k, f"{v:.5g}" if isinstance(v, float) else str(v)))
    return rows


def vorticity_of(snaps: np.ndarray, channels: list[str], extent) -> np.ndarray:
    """(..., C, H, W) snapshots -> (..., H, W) vorticity dv/dx - du/dy in U/D on the grid ``extent``."""
    if "vorticity" in channels:
        return snaps[..., channels.index("vorticity"), :, :]
    x0, x1, y0, y1 = extent
    h, w = snaps.shape[-2:]
    dx, dy = (x1 - x0) / (w - 1), (y1 - y0) / (h - 1)
    if "ux" in channels:
        u, v = snaps[..., channels.index("ux"), :, :], snaps[..., channels.index("uy"), :, :]
    else:
        rho = snaps[..., channels.index("rho"), :, :] if "rho" in channels else 1.0
        u, v = snaps[..., channels.index("mx"), :, :] / rho, snaps[..., channels.index("my"), :, :] / rho
    return np.gradient(v, dx, axis=-1) - np.gradient(u, dy, axis=-2)


def vorticity(ep: Episode, frames: np.ndarray) -> np.ndarray:
    """(F, H, W) vorticity of the given snapshots of an episode."""
    return np.array([vorticity_of(ep.snapshots[int(k)], ep.channels, ep.attrs["grid_extent"]) for k in frames])


def channels_figure(ep: Episode, index: int, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    snap = ep.snapshots[index]
    x0, x1, y0, y1 = ep.attrs["grid_extent"]
    n = len(ep.channels)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 2.6 * rows), squeeze=False)
    for c, name in enumerate(ep.channels):
        ax = axes[c // cols][c % cols]
        im = ax.imshow(snap[c], origin="lower", extent=(x0, x1, y0, y1), cmap="viridis")
        ax.add_patch(plt.Circle((0, 0), 0.5, color="w"))
        ax.set_title(LABELS.get(name, name))
        fig.colorbar(im, ax=ax, shrink=0.85)
    for c in range(n, rows * cols):
        axes[c // cols][c % cols].axis("off")
    fig.suptitle(f"{ep.path.name}: snapshot {index}, t = {ep.t[index]:.1f} D/U, u = {ep.u[index]:+.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def vorticity_gif(ep: Episode, path: Path, max_frames: int = 120, fps: int = 12, dpi: int = 72) -> Path:
    """Vorticity of the first ``max_frames`` snapshots above the input signal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    n = ep.snapshots.shape[0]
    frames = np.arange(min(n, max_frames))  # consecutive snapshots: ~16 frames per shedding period
    wz = vorticity(ep, frames)
    x0, x1, y0, y1 = ep.attrs["grid_extent"]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(7, 5), gridspec_kw={"height_ratios": [2.2, 1]})
    im = a0.imshow(wz[0], origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r", vmin=-3, vmax=3)
    a0.add_patch(plt.Circle((0, 0), 0.5, color="0.3"))
    a0.set_ylabel("$y/D$")
    fig.colorbar(im, ax=a0, label="$\\omega_z D/U$", shrink=0.8)
    a1.step(ep.t, ep.u, where="post", lw=0.8)
    marker = a1.axvline(ep.t[0], color="C3")
    a1.set_xlim(ep.t[frames[0]], ep.t[frames[-1]])
    a1.set_xlabel("$t\\,U/D$")
    a1.set_ylabel("input $u = \\Omega D/U$")
    title = a0.set_title("")

    def draw(i):
        im.set_data(wz[i])
        marker.set_xdata([ep.t[frames[i]]] * 2)
        title.set_text(f"t = {ep.t[frames[i]]:.1f} D/U, u = {ep.u[frames[i]]:+.2f}")
        return im, marker, title

    fig.tight_layout()
    FuncAnimation(fig, draw, frames=len(frames), blit=False).save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
    return path


def residual_figure(ep: Episode, path: Path) -> Path | None:
    """Residual history of a --steady / --base-flow run (None if the file has none)."""
    if "residual_history" not in ep.file:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = ep.file["residual_history"][...]  # (M, 4): t, residual x, residual y, C_L
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].semilogy(h[:, 0], h[:, 1], label="x-momentum")
    ax[0].semilogy(h[:, 0], h[:, 2], label="y-momentum")
    ax[0].set_xlabel("$t\\,U/D$")
    ax[0].set_ylabel("residual")
    ax[0].legend()
    ax[1].plot(h[:, 0], h[:, 3], lw=0.8)
    ax[1].set_xlabel("$t\\,U/D$")
    ax[1].set_ylabel("$C_L$")
    fig.suptitle(f"{ep.path.name}: {ep.attrs.get('kind')} at Re {ep.attrs.get('re'):g}")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
