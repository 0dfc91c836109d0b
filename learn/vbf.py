"""Deep Variational Bayes Filter (Karl et al. 2017) as the paper's baseline ran it.

The same convolutional feature extractor and decoder as the Deep Koopman model; f_t =
features(x_t) (size ``model.latent``), latent state z_t (size ``model.latent``), process
noise w_t (size ``model.noise``). Shapes: batch B, window T + 1 frames.

    w_1 ~ q(w_1 | f_1..f_T)              a bidirectional LSTM over the first T steps' features
    z_1 = h(w_1)                          one hidden layer
    alpha_t = softmax(MLP(z_t, u_t))      weights of K = ``model.mixtures`` base matrices
    A_t, B_t, C_t = sum_k alpha_tk (A_k, B_k, C_k)
    w_t ~ q(w_t | f_{t+1}, z_t)           the recognition network, t = 1..T
    z_{t+1} = A_t z_t + B_t u_t + C_t w_t
    x_t ~ N(decoder(z_t), 1/2)            on standardised frames

trained on the negative ELBO, sum_t ||x_t - x^_t||^2 + beta sum_t KL(q(w_t) || N(0, I)),
reported per pixel (divided by C H W, so that it reads like the Koopman loss) with beta
rising linearly from 0.01 to 1 over the first ``train.kl_anneal`` epochs (1 in validation).
The standard deviations are exp(log sigma) + 1e-3 and samples are clipped to [-10, 10], as
in the paper's code; the posterior heads start at sigma ~ 0.05 (log sigma bias -3).

With ``model.pod`` (as Deep Koopman's and Takeishi's) the encoder and decoder get the same linear POD
path (``learn.model``), z_1 = f_1 + h(w_1) starts at the first frame's features (h's last layer at
zero), and every base A_k, B_k starts at the DMD fit of the POD coefficients (``learn.model.dmd_fit``,
as Deep Koopman's global A), C_k at a hundredth of its random start: training starts from the linear
filter that predicts like DMD instead of from the mean field. ``model.pod = false`` is Karl et al.'s
network.

At test time (``history`` = T steps, the paper: 32) the filter reconstructs the steps it saw
with the posterior means of w, then predicts with w_t = 0, the prior mean (deterministic, so
that every evaluation of a model gives the same numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from learn.config import LearnConfig, TrainConfig
from learn.dynamics import NetworkModel
from learn.model import Decoder, Encoder, dmd_fit, latent_pairs, pod_start


def _gaussian(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 2 n) -> mean, std (..., n); std = exp(log sigma) + 1e-3."""
    mean, log_std = params.chunk(2, dim=-1)
    return mean, log_std.clamp(max=10.0).exp() + 1e-3


def kl_standard_normal(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std^2) || N(0, 1)) summed over the last axis: 1/2 sum(std^2 + mean^2 - 1) - sum log std."""
    return (0.5 * (std**2 + mean**2 - 1.0) - std.log()).sum(-1)


class VBFNet(nn.Module):
    def __init__(self, channels: int, height: int, width: int, widths: tuple[int, ...], latent: int,
                 noise: int, mixtures: int, hidden: int, inputs: int, pod: bool = False):
        super().__init__()
        self.encoder = Encoder(channels, height, width, widths, latent, pod)  # x -> f
        self.decoder = Decoder(channels, height, width, widths, latent, pod)  # z -> x^
        self.pod = pod  # z_1 = f_1 + h(w_1)
        self.lstm = nn.LSTM(latent, hidden, batch_first=True, bidirectional=True)
        self.to_w1 = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2 * noise))
        self.to_z1 = nn.Sequential(nn.Linear(noise, hidden), nn.ReLU(), nn.Linear(hidden, latent))
        self.weights = nn.Sequential(nn.Linear(latent + inputs, hidden), nn.ReLU(), nn.Linear(hidden, mixtures))
        self.recognition = nn.Sequential(nn.Linear(2 * latent, hidden), nn.ReLU(), nn.Linear(hidden, 2 * noise))
        # base matrices: A_k near the identity (a slowly varying state), B_k and C_k small
        self.a = nn.Parameter(torch.eye(latent).repeat(mixtures, 1, 1) + 0.01 * torch.randn(mixtures, latent, latent))
        self.b = nn.Parameter(0.01 * torch.randn(mixtures, latent, inputs)) if inputs else None
        self.c = nn.Parameter(torch.randn(mixtures, latent, noise) / noise**0.5)
        self.inputs = inputs
        for head in (self.to_w1[-1], self.recognition[-1]):  # start from narrow posteriors, std ~ 0.05:
            nn.init.constant_(head.bias[noise:], -3.0)  # unit-variance samples would drown z_1 at first
        if pod:  # z_1 starts at f_1
            nn.init.zeros_(self.to_z1[-1].weight), nn.init.zeros_(self.to_z1[-1].bias)

    @torch.no_grad()
    def set_linear_start(self, a: torch.Tensor, b: torch.Tensor | None) -> None:
        """Every base A_k = a (k, k), B_k = b (k, m); C_k scaled by 1/100: the filter starts as the linear model."""
        self.a.copy_(a.float().expand_as(self.a))
        if b is not None and self.b is not None:
            self.b.copy_(b.float().expand_as(self.b))
        self.c.mul_(0.01)

    def initial(self, f: torch.Tensor, sample: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """f (B, T, F) -> z_1 (B, k) and q(w_1) mean, std (B, noise)."""
        out, _ = self.lstm(f)
        h = out.shape[-1] // 2
        mean, std = _gaussian(self.to_w1(torch.cat([out[:, -1, :h], out[:, 0, h:]], dim=-1)))
        w1 = (mean + std * torch.randn_like(std)).clamp(-10, 10) if sample else mean
        z1 = self.to_z1(w1)
        return (z1 + f[:, 0] if self.pod else z1), mean, std

    def step(self, z: torch.Tensor, u: torch.Tensor | None, w: torch.Tensor) -> torch.Tensor:
        """z_{t+1} = A_t z_t + B_t u_t + C_t w_t; z (B, k), u (B, m) or None, w (B, noise)."""
        inp = torch.cat([z, u], dim=-1) if self.inputs else z
        alpha = torch.softmax(self.weights(inp), dim=-1)  # (B, K)
        nxt = torch.einsum("bk,kij,bj->bi", alpha, self.a, z) + torch.einsum("bk,kij,bj->bi", alpha, self.c, w)
        if self.inputs:
            nxt = nxt + torch.einsum("bk,kij,bj->bi", alpha, self.b, u)
        return nxt

    def filter(self, f: torch.Tensor, u: torch.Tensor | None, n: int, sample: bool):
        """Posterior pass over n transitions: f (B, n + 1, F), u (B, >= n, m).

        Returns z (B, n + 1, k), the w used (B, n, noise) and the KL per step (B, n + 1).
        """
        z, mean, std = self.initial(f[:, :n], sample)
        zs, ws, kls = [z], [], [kl_standard_normal(mean, std)]
        for t in range(n):
            mean, std = _gaussian(self.recognition(torch.cat([f[:, t + 1], z], dim=-1)))
            w = (mean + std * torch.randn_like(std)).clamp(-10, 10) if sample else mean
            z = self.step(z, u[:, t] if self.inputs else None, w)
            zs.append(z)
            ws.append(w)
            kls.append(kl_standard_normal(mean, std))
        return torch.stack(zs, 1), torch.stack(ws, 1), torch.stack(kls, 1)


@dataclass
class FilterState:
    """The reconstructed latents z (B, n + 1, k) and the noise w (B, n, noise) that produced them."""

    z: torch.Tensor
    w: torch.Tensor


class VBFModel(NetworkModel):
    name = "vbf"

    @classmethod
    def make_net(cls, config: LearnConfig, channels: int, grid: tuple[int, int]) -> VBFNet:
        m = config.model
        return VBFNet(channels, grid[0], grid[1], m.widths, m.latent, m.noise, m.mixtures, m.hidden,
                      1 if m.forced else 0, m.pod)

    @torch.no_grad()
    def prepare(self, episodes, split) -> None:
        """``model.pod``: Phi from the training frames, then every A_k, B_k at the DMD fit of their POD
        coefficients (ridge ``train.ridge``), as Deep Koopman's ``prepare``."""
        if not self.config.model.pod:
            return
        self.meta["pod_energy"], frames = pod_start(self.net.encoder, self.net.decoder, self.norm, episodes, split,
                                                    self.config.train.window)
        pairs = latent_pairs(self.net.encoder, self.norm, episodes, frames)
        self.net.set_linear_start(*dmd_fit(pairs, self.config.train.ridge, self.net.inputs > 0))

    @property
    def history(self) -> int:
        return self.config.train.window - 1

    def loss(self, frames, idx, u, cfg: TrainConfig, progress: float | None = None) -> torch.Tensor:
        """Negative ELBO per pixel of windows ``frames[idx]`` (frames (M, C, H, W), idx (B, T+1), u (B, T+1))."""
        net, dev, t = self.net, frames.device.type, idx.shape[1] - 1
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.bf16):
            f = net.encoder(frames.contiguous(memory_format=torch.channels_last)).float()[idx]  # (B, T+1, F)
        uu = u[..., None] if (u is not None and net.inputs) else None
        z, _, kl = net.filter(f, uu, t, sample=net.training)
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.bf16):
            x_hat = net.decoder(z.flatten(0, 1)).float()  # (B (T+1), C, H, W)
        pixels = frames[0].numel()
        beta = 1.0 if progress is None else min(1.0, 0.01 + progress / max(cfg.kl_anneal, 1e-9))
        return ((x_hat - frames[idx.flatten()]) ** 2).mean() + beta * kl.mean() / pixels

    # encode (x -> the features f the filter reads) and decode (z -> x) are NetworkModel's

    @torch.no_grad()
    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> FilterState:
        """Reconstruct the history: features c (B, n + 1, F), inputs u (B, >= n)."""
        self.net.eval()
        uu = u[..., None].to(c) if (u is not None and self.net.inputs) else None
        z, w, _ = self.net.filter(c, uu, c.shape[1] - 1, sample=False)
        return FilterState(z, w)

    @torch.no_grad()
    def rollout(self, dyn: FilterState, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        """z (B, steps, k): the reconstruction for the history, then w = 0 (the prior mean)."""
        n = dyn.w.shape[1]
        uu = u[..., None].to(dyn.z) if (u is not None and self.net.inputs) else None
        zs, z = [dyn.z[:, 0]], dyn.z[:, 0]
        for t in range(steps - 1):
            w = dyn.w[:, t] if t < n else torch.zeros_like(dyn.w[:, 0])
            z = self.net.step(z, uu[:, t] if uu is not None else None, w)
            zs.append(z)
        return torch.stack(zs, 1)
