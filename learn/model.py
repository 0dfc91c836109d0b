"""The Deep Koopman autoencoder (Morton et al. 2018, Morton et al. 2018).

Encoder, per level: a 3x3 convolution with stride 2, then a pre-activation ResNet
bottleneck (BN-ReLU-1x1 n/2, BN-ReLU-3x3 n/2, BN-ReLU-1x1 n) added as a residual; then
flatten and a dense layer to the latent c (size ``latent``). The decoder mirrors it with
stride-2 transposed convolutions and a linear output.

Shapes: x (batch, C, H, W) -> c (batch, latent) -> x^ (batch, C, H, W); H and W must be
divisible by 2^levels.

With ``pod`` (``model.pod``), a linear path runs beside each network: with Phi (latent, D) the
leading POD modes of the normalised training frames (D = C H W, orthonormal rows),

    c = Phi x + E(x),        x^ = Phi^T c + G(c),

and the last layers of E and G start at zero, so training starts from the POD projection
(the best linear rank-k reconstruction) and the networks learn what it misses.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from learn.linear import pod, ridge_fit


class Bottleneck(nn.Module):
    """Pre-activation residual bottleneck: x + f(x), f = 1x1 n/2 -> 3x3 n/2 -> 1x1 n."""

    def __init__(self, n: int):
        super().__init__()
        h = max(n // 2, 1)
        self.f = nn.Sequential(
            nn.BatchNorm2d(n), nn.ReLU(), nn.Conv2d(n, h, 1),
            nn.BatchNorm2d(h), nn.ReLU(), nn.Conv2d(h, h, 3, padding=1),
            nn.BatchNorm2d(h), nn.ReLU(), nn.Conv2d(h, n, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.f(x)


def folded(module: nn.Module) -> nn.Module:
    """An eval-mode copy of ``module`` with every BatchNorm2d that directly follows a Conv2d in a
    Sequential folded into that convolution (W' = W gamma / sigma, b' = (b - mu) gamma / sigma + beta,
    ``torch.nn.utils.fusion.fuse_conv_bn_eval``): the same map to fp32 round-off, one layer fewer for
    each pair. The bottlenecks' leading BatchNorm (pre-activation, after the residual sum) stays."""
    out = copy.deepcopy(module).eval()
    for seq in [m for m in out.modules() if isinstance(m, nn.Sequential)]:
        layers = list(seq)
        for i in range(len(layers) - 1):
            if isinstance(layers[i], nn.Conv2d) and isinstance(layers[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(layers[i], layers[i + 1]), nn.Identity()
    return out


class Encoder(nn.Module):
    def __init__(self, channels: int, height: int, width: int, widths: tuple[int, ...], latent: int,
                 pod: bool = False):
        super().__init__()
        scale = 2 ** len(widths)
        if height % scale or width % scale:
            raise ValueError(f"input {height} x {width} is not divisible by 2^{len(widths)} = {scale}")
        layers, c = [], channels
        for n in widths:
            layers += [nn.Conv2d(c, n, 3, stride=2, padding=1), Bottleneck(n)]
            c = n
        self.features = nn.Sequential(*layers)
        self.grid = (widths[-1], height // scale, width // scale)
        self.dense = nn.Linear(widths[-1] * (height // scale) * (width // scale), latent)
        self.pod = nn.Buffer(torch.zeros(latent, channels * height * width)) if pod else None  # Phi (k, D)
        if pod:
            nn.init.zeros_(self.dense.weight), nn.init.zeros_(self.dense.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, H, W) -> (B, latent)
        c = self.dense(torch.relu(self.features(x)).flatten(1))
        return c if self.pod is None else c + x.flatten(1).to(self.pod.dtype) @ self.pod.T


class Decoder(nn.Module):
    def __init__(self, channels: int, height: int, width: int, widths: tuple[int, ...], latent: int,
                 pod: bool = False):
        super().__init__()
        scale = 2 ** len(widths)
        rev = tuple(reversed(widths))
        self.grid = (rev[0], height // scale, width // scale)
        self.dense = nn.Linear(latent, rev[0] * self.grid[1] * self.grid[2])
        layers = []
        for n, n_next in zip(rev, (*rev[1:], rev[-1])):
            layers += [Bottleneck(n), nn.ConvTranspose2d(n, n_next, 3, stride=2, padding=1, output_padding=1)]
        self.features = nn.Sequential(*layers)
        self.out = nn.Conv2d(rev[-1], channels, 3, padding=1)  # linear output
        self.shape = (channels, height, width)
        self.pod = nn.Buffer(torch.zeros(latent, channels * height * width)) if pod else None  # Phi (k, D)
        if pod:
            nn.init.zeros_(self.out.weight), nn.init.zeros_(self.out.bias)

    def forward(self, c: torch.Tensor) -> torch.Tensor:  # (B, latent) -> (B, C, H, W)
        x = self.out(torch.relu(self.features(self.dense(c).view(-1, *self.grid))))
        return x if self.pod is None else x + (c.to(self.pod.dtype) @ self.pod).view(-1, *self.shape)


class KoopmanAutoencoder(nn.Module):
    """Encoder g, decoder g^-1 and the global input matrix B (k x m; absent when unforced)."""

    def __init__(self, channels: int, height: int, width: int, widths: tuple[int, ...] = (32, 32, 64, 64),
                 latent: int = 32, inputs: int = 1, pod: bool = False, global_a: bool = False):
        super().__init__()
        self.encoder = Encoder(channels, height, width, widths, latent, pod)
        self.decoder = Decoder(channels, height, width, widths, latent, pod)
        self.b = nn.Parameter(torch.zeros(latent, inputs)) if inputs > 0 else None
        self.a = nn.Parameter(0.99 * torch.eye(latent)) if global_a else None  # the global A (k, k)

    @torch.no_grad()
    def set_dmd(self, pairs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]], ridge: float = 1.0) -> None:
        """A (and B) from ``dmd_fit`` of consecutive latents (with the POD path: DMD on its coefficients)."""
        a, b = dmd_fit(pairs, ridge, self.b is not None)
        self.a.copy_(a.float())
        if b is not None:
            self.b.copy_(b.float())

    @torch.no_grad()
    def set_pod(self, frames: torch.Tensor) -> float:
        return set_pod(self.encoder, self.decoder, frames)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(..., C, H, W) -> (..., latent), frames encoded as one batch."""
        lead = x.shape[:-3]
        return self.encoder(x.reshape(-1, *x.shape[-3:])).reshape(*lead, -1)

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        lead = c.shape[:-1]
        x = self.decoder(c.reshape(-1, c.shape[-1]))
        return x.reshape(*lead, *x.shape[-3:])


@torch.no_grad()
def set_pod(encoder: Encoder, decoder: Decoder, frames: torch.Tensor) -> float:
    """Phi of both POD paths from normalised training frames (N, C, H, W): the first ``latent`` right
    singular vectors; returns the fraction of their energy the modes hold."""
    vt, energy = pod(frames.flatten(1), encoder.pod.shape[0])
    encoder.pod.copy_(vt.float())
    decoder.pod.copy_(vt.float())
    return energy


def dmd_fit(pairs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]], ridge: float,
            forced: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(A (k, k), B (k, m) or None) by ridge least squares on consecutive latents: pairs of (c_t (N, k),
    c_{t+1} (N, k), u_t (N, m) or None), [A B] = C1 Z^T (Z Z^T + lambda I)^-1 with Z = [C0; U0]. The ridge
    keeps A small along modes the data hardly excite, where plain least squares leaves a large,
    non-normal A that the first training step blows up."""
    x = torch.cat([torch.cat([c0, u], 1) if (u is not None and forced) else c0 for c0, _, u in pairs]).double()
    y = torch.cat([c1 for _, c1, _ in pairs]).double()
    ab = ridge_fit(x, y, ridge)  # (k, k [+ m])
    k = y.shape[1]
    return ab[:, :k], (ab[:, k:] if forced and ab.shape[1] > k else None)


def pod_frames(episodes, split: dict, window: int, cap: int = 2000) -> list[tuple[int, int]]:
    """Up to ``cap`` evenly spaced (episode, index) frames of the training windows: what Phi is fitted on."""
    frames = sorted({(e, i + j) for e, i in split["train"] for j in range(window)})
    return [frames[k] for k in np.unique(np.linspace(0, len(frames) - 1, min(cap, len(frames))).astype(int))]


@torch.no_grad()
def pod_start(encoder: Encoder, decoder: Decoder, norm, episodes, split: dict,
              window: int) -> tuple[float, list[tuple[int, int]]]:
    """Both POD paths set from the normalised ``pod_frames`` of the training windows: (the energy fraction
    their modes hold, those frames - what a linear start's ``latent_pairs`` are taken over)."""
    frames = pod_frames(episodes, split, window)
    z = norm.apply(torch.from_numpy(np.stack([episodes[e].frames[i] for e, i in frames])))
    return set_pod(encoder, decoder, z), frames


@torch.no_grad()
def latent_pairs(encoder: nn.Module, norm, episodes, frames: list[tuple[int, int]]) -> list[tuple]:
    """(c_t, c_{t+1}, u_t (N, 1)) per episode over the consecutive pairs among ``frames``, each frame encoded
    once (in batches of 256) by ``encoder`` on normalised frames."""
    encoder.eval()
    pairs = []
    for e in sorted({e for e, _ in frames}):
        have = sorted(i for ee, i in frames if ee == e)
        c = torch.cat([encoder(norm.apply(torch.from_numpy(episodes[e].frames[have[j: j + 256]])))
                       for j in range(0, len(have), 256)])
        row = {i: r for r, i in enumerate(have)}
        idx = [i for i in have if i + 1 in row]
        if idx:
            pairs.append((c[[row[i] for i in idx]], c[[row[i + 1] for i in idx]],
                          torch.from_numpy(episodes[e].u[idx])[:, None]))
    return pairs
