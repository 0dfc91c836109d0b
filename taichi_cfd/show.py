"""``koop show``: a file's summary, a figure of one snapshot's channels, a vorticity GIF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from taichi_cfd.datafile import DataFileError, Episode, atomic_path, open_episode
from taichi_cfd.errors import ConfigError
from taichi_cfd.figures import save_figure
from taichi_cfd.observation import velocity
from taichi_cfd.resources import check_output_folder
from taichi_cfd.xdmf import write_xdmf

# matplotlib and PIL are imported where they draw: the readers here (vorticity_of for learn.evaluate) start without them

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


def nonfinite_rows(ep: Episode, block: int = 64) -> np.ndarray:
    """Indices of the snapshot rows that hold NaN or inf, read ``block`` rows at a time (N, C, H, W)."""
    snaps, bad = ep.snapshots, []
    for a in range(0, snaps.shape[0], block):
        rows = snaps[a:a + block]
        bad.extend(a + np.flatnonzero(~np.isfinite(rows).reshape(len(rows), -1).all(axis=1)))
    return np.asarray(bad, dtype=int)


def vorticity_of(snaps: np.ndarray, channels: list[str], extent) -> np.ndarray:
    """(..., C, H, W) snapshots -> (..., H, W) vorticity dv/dx - du/dy in U/D on the grid ``extent``."""
    if "vorticity" in channels:
        return snaps[..., channels.index("vorticity"), :, :]
    x0, x1, y0, y1 = extent
    h, w = snaps.shape[-2:]
    dx, dy = (x1 - x0) / (w - 1), (y1 - y0) / (h - 1)
    u, v = velocity(snaps, channels, "x"), velocity(snaps, channels, "y")
    if u is None or v is None:
        raise DataFileError(f"channels {list(channels)} give no velocity (need ux, uy or mx, my) for the vorticity")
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
    return save_figure(fig, path, dpi=130)


def field_gif(panels: list[tuple[str, np.ndarray]], extent, captions: list[str], path: Path, fps: int = 12,
              scale: int = 3, vmax: float = 3.0, trace: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> Path:
    """An animation written frame by frame with Pillow (no figure redrawn per frame: ~100x faster
    than matplotlib's writer). ``panels``: (label, fields (F, H, W)) stacked top to bottom, each
    coloured RdBu_r in [-vmax, vmax] with the cylinder (radius D/2 at the origin) grey and
    enlarged ``scale`` times; ``captions`` (F,): the line above every frame; ``trace`` (t, u,
    frame times): the input signal in a strip below, with a marker at the frame's time."""
    from matplotlib import colormaps
    from PIL import Image, ImageDraw

    x0, x1, y0, y1 = extent
    h, w = panels[0][1].shape[1:]
    xs, ys = np.linspace(x0, x1, w), np.linspace(y0, y1, h)
    solid = (xs[None, :] ** 2 + ys[:, None] ** 2 <= 0.25)[::-1]  # image rows run top-down
    cmap = colormaps["RdBu_r"]
    rgb = []
    for _, f in panels:  # (F, H, W) -> (F, H*s, W*s, 3) uint8
        c = (cmap(np.clip(f[:, ::-1] / (2 * vmax) + 0.5, 0, 1))[..., :3] * 255).astype(np.uint8)
        c[:, solid] = 90
        rgb.append(c.repeat(scale, axis=1).repeat(scale, axis=2))
    top, strip, gap = 14, (48 if trace is not None else 0), 2
    width, ph = w * scale, h * scale
    height = top + len(panels) * (ph + gap) + strip
    frames = []
    for i, text in enumerate(captions):
        im = Image.new("RGB", (width, height), "white")
        d = ImageDraw.Draw(im)
        d.text((4, 1), text, fill="black")
        for k, ((label, _), c) in enumerate(zip(panels, rgb)):
            y = top + k * (ph + gap)
            im.paste(Image.fromarray(c[i]), (0, y))
            d.text((4, y + 2), label, fill="black")
        if trace is not None:
            t, u, tf = trace
            y = height - strip
            span = max(float(np.max(np.abs(u))), 1e-9)
            px = (t - tf[0]) / max(tf[-1] - tf[0], 1e-9) * (width - 1)
            py = y + strip / 2 - u / span * (strip / 2 - 4)
            keep = (px >= 0) & (px <= width - 1)
            d.line([(0, y + strip / 2), (width - 1, y + strip / 2)], fill=(200, 200, 200))  # u = 0
            d.line(list(zip(px[keep], py[keep])), fill=(31, 119, 180))
            xm = (tf[i] - tf[0]) / max(tf[-1] - tf[0], 1e-9) * (width - 1)
            d.line([(xm, y), (xm, height - 1)], fill=(214, 39, 40))
            d.text((4, y + 1), f"u (max |u| {span:.2f})", fill="black")
        frames.append(im.convert("P", palette=Image.ADAPTIVE))
    path = Path(path)
    with atomic_path(path) as tmp:
        frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return path


def vorticity_gif(ep: Episode, path: Path, max_frames: int = 120, fps: int = 12) -> Path:
    """Vorticity (colour: -3..3 U/D) of the first ``max_frames`` snapshots above the input signal."""
    frames = np.arange(min(ep.snapshots.shape[0], max_frames))  # consecutive: ~16 frames per shedding period
    tf = ep.t[frames]
    captions = [f"t = {ep.t[k]:.1f} D/U, u = {ep.u[k]:+.2f}" for k in frames]
    return field_gif([("vorticity", vorticity(ep, frames))], ep.attrs["grid_extent"], captions, path, fps=fps,
                     trace=(np.asarray(ep.t), np.asarray(ep.u), tf))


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
    return save_figure(fig, path, dpi=130)


def show_file(path: str | Path, out_dir: str | Path | None = None, index: int = 0, gif: bool = True,
              xdmf: bool = False) -> dict:
    """``koop show``: a data file's summary rows, snapshot ``index``'s channels figure, the residual
    history, the vorticity GIF (``gif``) and an XDMF index for ParaView (``xdmf``), in ``out_dir``
    (default: beside the file)."""
    path = Path(path)
    with open_episode(path) as ep:
        r = {"rows": summary_rows(ep)}
        folder = check_output_folder(out_dir or path.parent)
        n = ep.snapshots.shape[0]
        if not 0 <= index < n:
            raise ConfigError(f"--index {index} is outside 0..{n - 1} (the file has {n} snapshots)")
        bad = nonfinite_rows(ep)
        if len(bad):  # drawn, they would be blank or one colour without a word
            raise DataFileError(f"{path}: snapshot row {bad[0]} holds NaN or inf ({len(bad)} rows in all); the run "
                                "that wrote it blew up: simulate it again")
        folder.mkdir(parents=True, exist_ok=True)
        r["figure"] = str(channels_figure(ep, index, folder / f"{path.stem}_channels.png"))
        res = residual_figure(ep, folder / f"{path.stem}_residual.png")
        r["residual"] = str(res) if res is not None else None
        if gif and n > 1:
            r["animation"] = str(vorticity_gif(ep, folder / f"{path.stem}_vorticity.gif"))
    if xdmf:
        r["xdmf"] = str(write_xdmf(path))
    return r
