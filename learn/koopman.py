"""Deep Koopman (Morton et al. 2018) and the Takeishi et al. (2017) baseline: one autoencoder, two losses.

Per window of T + 1 frames x_1..x_{T+1} with latents c_t = g(x_t), X~ = [c_1..c_T] and
Y~ = [c_2..c_{T+1}], A is fitted by ridge least squares given the global B (``learn.linear``)
and the loss is, on standardised frames (mean squares),

    L = ||X - g^-1(X~)||^2 + ||Y - g^-1(Y~_pred)||^2

- Deep Koopman: A from the first ``fit_fraction`` T transitions (the paper: T / 2), and
  Y~_pred by the recursive rollout c^_1 = c_1, c^_{t+1} = A c^_t + B u_t, so that the second
  half of every window is pure prediction. At test time A comes from ``eval.history`` steps.
- Takeishi: A from all T transitions and the one-step Y~_pred = A X~ + B Gamma. At test time
  A comes from the first T = window - 1 steps (the paper: 32), then the same rollout.

Eigenvalues of the fitted A beyond ``model.max_radius`` are scaled back onto it at prediction
(a short history cannot tell slow growth from noise; one growing mode ruins a long rollout).
"""

from __future__ import annotations

import torch

from learn.config import LearnConfig, TrainConfig
from learn.dynamics import LinearDynamics, NetworkModel
from learn.linear import clip_spectral_radius, fit_a, rollout
from learn.model import KoopmanAutoencoder, latent_pairs, pod_start


def koopman_loss(net: KoopmanAutoencoder, frames: torch.Tensor, idx: torch.Tensor, u: torch.Tensor | None,
                 cfg: TrainConfig, n: int, recursive: bool = True) -> torch.Tensor:
    """L for windows ``frames[idx]``: frames (M, C, H, W) distinct and normalised, idx (B, T+1), u (B, T+1).

    The distinct frames are encoded and reconstructed once (convolutions under bf16 autocast
    when ``cfg.bf16``); least squares and rollout stay fp32.
    """
    dev = frames.device.type
    with torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.bf16):
        c_all = net.encode(frames.contiguous(memory_format=torch.channels_last)).float()  # (M, k)
        rec = net.decode(c_all).float()  # (M, C, H, W): g^-1(g(x))
    c = c_all[idx]  # (B, T+1, k)
    t = idx.shape[1] - 1
    uu = u[..., None] if (u is not None and net.b is not None) else None  # (B, T+1, 1)
    if getattr(net, "a", None) is not None:  # one learned A for every window
        a = net.a.expand(c.shape[0], -1, -1)
    else:
        a = fit_a(c, uu, net.b, n=min(n, t), ridge=cfg.ridge)  # (B, k, k)
    if recursive:
        y_pred = rollout(a, c[:, 0], t + 1, uu, net.b)[:, 1:]  # (B, T, k): c^_2..c^_{T+1}
    else:
        y_pred = c[:, :-1] @ a.transpose(1, 2)  # A c_t
        if uu is not None:
            y_pred = y_pred + uu[:, :-1] @ net.b.T  # + B u_t
    with torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.bf16):
        pred = net.decode(y_pred).float()  # (B, T, C, H, W)
    rec_err = ((rec - frames) ** 2).mean(dim=(1, 2, 3))  # (M,) per distinct frame
    loss = rec_err[idx[:, :-1]].mean() + ((pred - frames[idx[:, 1:]]) ** 2).mean()
    if cfg.latent_weight > 0:
        loss = loss + cfg.latent_weight * ((y_pred - c[:, 1:]) ** 2).mean()
    return loss


class KoopmanModel(NetworkModel):
    """Deep Koopman with control behind the ``DynamicsModel`` interface."""

    name = "koopman"
    recursive = True
    linear_dynamics = True  # fit_dynamics gives c_{t+1} = A c_t + B u_t (MPC can use it)

    @classmethod
    def make_net(cls, config: LearnConfig, channels: int, grid: tuple[int, int]) -> KoopmanAutoencoder:
        m = config.model
        return KoopmanAutoencoder(channels, grid[0], grid[1], m.widths, m.latent, 1 if m.forced else 0, m.pod,
                                  m.global_a)

    @torch.no_grad()
    def prepare(self, episodes, split) -> None:
        """``model.pod``: Phi from (up to 2000 evenly spaced) normalised training frames, so that
        training starts at the POD; with ``model.global_a`` also A, B by DMD on its coefficients
        (consecutive training frames of each episode, ridge ``train.ridge``)."""
        if not self.config.model.pod:
            return
        self.meta["pod_energy"], frames = pod_start(self.net.encoder, self.net.decoder, self.norm, episodes, split,
                                                    self.config.train.window)
        if self.net.a is not None:  # the networks' parts are still zero: c = Phi z exactly
            self.net.set_dmd(latent_pairs(self.net.encoder, self.norm, episodes, frames), self.config.train.ridge)

    @property
    def fixed_dynamics(self) -> bool:
        """With the learned global A (``model.global_a``) fit_dynamics' A is that A whatever the history."""
        return getattr(self.net, "a", None) is not None

    def last_seen(self, history: int) -> int:
        """With the learned global A (``model.global_a``) the history gives the initial state only: frame 0;
        else A is fitted on the history's transitions: frame ``history``."""
        return 0 if getattr(self.net, "a", None) is not None else history

    def fit_steps(self, cfg: TrainConfig) -> int:
        """Transitions of a training window A is fitted on."""
        return cfg.fit_steps

    def loss(self, frames, idx, u, cfg: TrainConfig, progress=None) -> torch.Tensor:
        return koopman_loss(self.net, frames, idx, u, cfg, self.fit_steps(cfg), self.recursive)

    @torch.no_grad()
    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> LinearDynamics:
        """A from all n transitions of the history c (B, n + 1, k), inputs u (B, >= n), given the
        global B; ridge lambda ``ridge`` (default: the training's ``train.ridge``), eigenvalues
        clipped to ``max_radius`` (default: ``self.max_radius``; 0: as fitted)."""
        n = c.shape[1] - 1
        b = self.net.b
        uu = u[:, :n, None].to(c) if (b is not None and u is not None) else None
        lam = self.config.train.ridge if ridge is None else ridge
        if getattr(self.net, "a", None) is not None:  # the learned global A: the history gives c_1 only
            a = self.net.a.detach().to(c).expand(c.shape[0], -1, -1).contiguous()
        else:
            a = fit_a(c, uu, b if uu is not None else None, n=n, ridge=lam)
        radius = self.max_radius if max_radius is None else max_radius
        if radius > 0:
            a = clip_spectral_radius(a, radius)
        return LinearDynamics(a, b if uu is not None else None, c[:, 0])

    @torch.no_grad()
    def rollout(self, dyn: LinearDynamics, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        return dyn.rollout(u, steps)


class TakeishiModel(KoopmanModel):
    """Takeishi et al. 2017: A from all T steps of a window, trained on one-step predictions."""

    name = "takeishi"
    recursive = False

    def fit_steps(self, cfg: TrainConfig) -> int:
        return cfg.window - 1

    @property
    def history(self) -> int:
        return self.config.train.window - 1
