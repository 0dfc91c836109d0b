"""The paper's control figures (its figures 5 and 6) from a closed-loop run folder."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mpc.config import D_STAR  # noqa: E402
from mpc.loop import ClosedLoopRun, load_run_json, residual_norm  # noqa: E402
from taichi_cfd.datafile import open_episode  # noqa: E402
from taichi_cfd.figures import save_figure  # noqa: E402


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path, dpi=130, bbox_inches="tight")


def loop_figures(run: Path, name: str, summary: "ClosedLoopRun") -> list[str]:
    """residual (and scaled cost) against t; lift beside the uncontrolled run (``summary``: the
    run's, naming its reference); x-momentum at four times."""
    run = Path(run)
    out = []
    with open_episode(run / "episode.h5") as ep, open_episode(summary.reference) as ref:
        n = len(ep.t)
        t, tr = ep.t, ref.t[:n]
        fig, ax = plt.subplots(figsize=(6.5, 3.2))
        for axis, label in ((0, "x-momentum"), (1, "y-momentum")):
            ax.plot(t, ep.residual[:, axis] / ref.residual[:n, axis].max(), label=f"{label} residual")
        if ep.control and "cost" in ep.control:
            cost = ep.control["cost"]
            ax.plot(t, cost / cost.max(), "k--", lw=1, label="cost ||g(x) - g(x_goal)|| (scaled)")
        ax.plot(tr, residual_norm(ref.residual[:n]) / residual_norm(ref.residual[:n]).max(), color="0.6", lw=0.8,
                label="uncontrolled |residual|")
        ax.set(xlabel="t [D/U]", ylabel="scaled", title=f"{name}: residuals")
        ax.legend(fontsize=7)
        out.append(str(_save(fig, run / f"{name}_residual.png")))

        fig, ax = plt.subplots(2, 1, figsize=(6.5, 4.2), sharex=True)
        ax[0].plot(tr, ref.cl[:n], color="0.6", lw=0.8, label="uncontrolled")
        ax[0].plot(t, ep.cl, label="controlled")
        ax[0].set(ylabel="C_L", title=f"{name}: lift, lift ratio {summary.lift_ratio:.3f} over the last "
                                      f"{summary.window} intervals")
        ax[0].legend(fontsize=7)
        ax[1].step(t, ep.u, where="post")
        ax[1].set(xlabel="t [D/U]", ylabel="u = Omega D / U")
        out.append(str(_save(fig, run / f"{name}_lift.png")))

        channels = ep.channels
        shown = channels.index("mx") if "mx" in channels else channels.index("ux") if "ux" in channels else 0
        ext = [float(v) for v in ep.attrs["grid_extent"]]
        times = np.linspace(0, n - 1, 4).round().astype(int)
        fig, axs = plt.subplots(4, 1, figsize=(6, 7.5), sharex=True)
        for panel, i in zip(axs, times):
            panel.imshow(ep.snapshots[i, shown], origin="lower", extent=ext, cmap="RdBu_r", vmin=0.0, vmax=1.5)
            panel.set_title(f"t = {t[i]:.0f} D/U", fontsize=8)
            panel.set_ylabel("y/D")
        axs[-1].set_xlabel("x/D")
        fig.suptitle(f"{name}: {channels[shown]} snapshots")
        out.append(str(_save(fig, run / f"{name}_snapshots.png")))
    return out


def inputs_figure(run: Path, v: np.ndarray, gain: float, xy: tuple[float, float], lag: int) -> str:
    """MPC inputs against K v(d*) (the paper's figure 6, left)."""
    run = Path(run)
    with open_episode(run / "episode.h5") as ep:
        t, u = ep.t, ep.u
    fig, ax = plt.subplots(figsize=(6.5, 3))
    ax.step(t, u, where="post", label="MPC input u")
    law_u = np.full_like(u, np.nan)  # K v_{k-lag}
    law_u[lag:] = gain * v[: len(u) - lag]
    ax.plot(t, law_u, "--", label=f"{gain:.2f} v({xy[0]:.2f}, {xy[1]:.2f}) / U, lag {lag}")
    ax.set(xlabel="t [D/U]", ylabel="u", title="MPC inputs and the proportional law")
    ax.legend(fontsize=7)
    return str(_save(fig, run / "mpc_inputs.png"))


def law_figure(path: Path, xs: np.ndarray, ys: np.ndarray, score: np.ndarray, grad: np.ndarray, channel: str,
               analysis: dict) -> str:
    """The score of the P-law u = K v(x) at the analysis' lag (top) beside the MPC's sensitivity
    du_0 / d channel (bottom), d* (star) and the analysis' point (circle) marked on both."""
    ext = [xs[0], xs[-1], ys[0], ys[-1]]
    fig, axs = plt.subplots(2, 1, figsize=(6.5, 5.6), sharex=True)
    im = axs[0].imshow(np.clip(score, 0, 1), origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=1)
    fig.colorbar(im, ax=axs[0], label="R^2 of u = K v(x)")
    lim = float(np.abs(grad).max()) or 1.0
    im = axs[1].imshow(grad, origin="lower", extent=ext, cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=axs[1], label=f"std({channel}) du_0 / d{channel}")
    for ax in axs:
        ax.plot(*D_STAR, "*", color="gold", ms=11, mec="k", label="d* (the paper)")
        if analysis:
            ax.plot(analysis["x_over_d"], analysis["y_over_d"], "o", mfc="none", mec="k", ms=9, mew=1.5,
                    label=f"analysis: K {analysis['gain']:.3f}, lag {analysis['lag']}")
        ax.set_ylabel("y/D")
    axs[0].set_title(f"the P-law's fit to the MPC's inputs (lag {analysis.get('lag', 0)})", fontsize=9)
    axs[1].set_title("the MPC's exact law: sensitivity of its first input", fontsize=9)
    axs[1].set_xlabel("x/D")
    axs[0].legend(fontsize=7, loc="lower right")
    return str(_save(fig, Path(path)))


def compare_figure(runs: list[Path], out: Path, labels: list[str] | None = None,
                   title: str = "closed loops against the uncontrolled run") -> Path:
    """Residuals against t for several runs on one plot (the paper's figure 6, right); a folder that
    is not a finished run is refused before anything is drawn."""
    summaries = [load_run_json(run) for run in runs]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    ref_drawn = False
    for k, (run, summary) in enumerate(zip(runs, summaries)):
        with open_episode(Path(run) / "episode.h5") as ep:
            label = labels[k] if labels else (f"probe x = {summary.get('probe_xy', ['?'])[0]:.2f} D, "
                                              f"K = {summary.get('gain', '?')}")
            ax.plot(ep.t, residual_norm(ep.residual), label=f"{label} (lift ratio {summary['lift_ratio']:.2f})")
            if not ref_drawn:
                with open_episode(summary["reference"]) as ref:
                    n = len(ep.t)
                    ax.plot(ref.t[:n], residual_norm(ref.residual[:n]), color="0.6", lw=0.8, label="uncontrolled")
                ref_drawn = True
    ax.set(xlabel="t [D/U]", ylabel="|momentum residual|", yscale="log", title=title)
    ax.legend(fontsize=7)
    return _save(fig, Path(out))
