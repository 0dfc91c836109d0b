"""Linear latent dynamics c_{t+1} = A c_t + B u_t, fitted by (ridge) least squares.

Shapes: latents C (batch, T, k), inputs U (batch, T, m) or None, B (k, m).
In column form X = [c_1 .. c_n], Y = [c_2 .. c_{n+1}], Gamma = [u_1 .. u_n]:

    A = argmin ||Y - A X - B Gamma||^2 + lambda ||A||^2 = (Y - B Gamma) X^T (X X^T + lambda I)^-1

computed as (Y - B Gamma) (X^T X + lambda I)^-1 X^T when n < k (the same matrix by the
push-through identity; with lambda = 0 this is (Y - B Gamma) X^+ for full column rank).
Differentiable in C, U and B.
"""

from __future__ import annotations

import torch


def ridge_fit(x: torch.Tensor, y: torch.Tensor, ridge: float) -> torch.Tensor:
    """W (q, p) minimising ||Y - X W'||^2 + lambda ||W||^2 over rows x (N, p), y (N, q):
    W' = (X'X + lambda I)^-1 X'Y (the normal equations; ``fit_a`` is its batched, windowed form)."""
    gram = x.T @ x + ridge * torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    return torch.linalg.solve(gram, x.T @ y).T


def fit_a(latents: torch.Tensor, inputs: torch.Tensor | None = None, b: torch.Tensor | None = None,
          n: int | None = None, ridge: float = 0.0) -> torch.Tensor:
    """A (batch, k, k) from the first ``n`` transitions of each window (default all T - 1)."""
    bsz, t, k = latents.shape
    n = t - 1 if n is None else n
    if not 1 <= n <= t - 1:
        raise ValueError(f"need 1 <= n <= T - 1 = {t - 1} transitions, got {n}")
    x = latents[:, :n].transpose(1, 2)  # (batch, k, n)
    y = latents[:, 1: n + 1].transpose(1, 2)  # (batch, k, n)
    if b is not None:
        if inputs is None:
            raise ValueError("B given without inputs")
        y = y - b @ inputs[:, :n].transpose(1, 2)  # Y - B Gamma
    eye = torch.eye(min(n, k), dtype=latents.dtype, device=latents.device)
    if n >= k:  # A = R X^T (X X^T + lambda I_k)^-1  ->  A^T = (X X^T + lambda I)^-1 X R^T
        gram = x @ x.transpose(1, 2) + ridge * eye
        return torch.linalg.solve(gram, x @ y.transpose(1, 2)).transpose(1, 2)
    gram = x.transpose(1, 2) @ x + ridge * eye  # (batch, n, n)
    return y @ torch.linalg.solve(gram, x.transpose(1, 2))


def rollout(a: torch.Tensor, c1: torch.Tensor, steps: int, inputs: torch.Tensor | None = None,
            b: torch.Tensor | None = None) -> torch.Tensor:
    """c^_1 = c_1, c^_{t+1} = A c^_t + B u_t for t = 1..steps-1 (B u at every step, the first too).

    a (batch, k, k), c1 (batch, k), inputs (batch, >= steps - 1, m); returns (batch, steps, k).
    """
    out = [c1]
    c = c1
    for t in range(steps - 1):
        c = (a @ c.unsqueeze(-1)).squeeze(-1)
        if b is not None:
            c = c + inputs[:, t] @ b.T
        out.append(c)
    return torch.stack(out, dim=1)


def clip_spectral_radius(a: torch.Tensor, radius: float) -> torch.Tensor:
    """A (batch, k, k) with every eigenvalue of modulus > ``radius`` scaled onto that circle.

    A = V diag(lambda) V^-1 -> V diag(lambda') V^-1, lambda' = lambda min(1, radius / |lambda|),
    in complex128; conjugate pairs stay pairs, so the result is real. Matrices already inside
    are returned unchanged.
    """
    lam, v = torch.linalg.eig(a.double())
    mag = lam.abs()
    out = a.clone()
    grow = (mag > radius).any(-1)  # (batch,)
    if grow.any():
        lam2 = torch.where(mag > radius, lam * (radius / mag), lam)[grow]
        vg = v[grow]
        out[grow] = (vg @ torch.diag_embed(lam2) @ torch.linalg.inv(vg)).real.to(a.dtype)
    return out


def pod(z: torch.Tensor, k: int) -> tuple[torch.Tensor, float]:
    """The first ``k`` POD modes of snapshots ``z`` (N, D): the leading right singular vectors Vt_k
    (k, D), and the fraction of sum z^2 they hold. For N < D from the N x N Gram matrix,

        z z' = U S^2 U'   =>   Vt_k = S_k^-1 U_k' z,

    in float64 (~15x faster than an SVD of z on the demo's 1750 x 32768 frames; the same
    subspace). Each mode's sign is fixed so that its largest entry is positive."""
    z = z.double()
    if z.shape[0] > z.shape[1]:  # more snapshots than entries: the SVD is the cheap side
        _, s, vt = torch.linalg.svd(z, full_matrices=False)
        lam, vt = s[:k] ** 2, vt[:k]
    else:
        w, u = torch.linalg.eigh(z @ z.T)  # ascending
        lam, u = w.flip(0)[:k].clamp_min(0.0), u.flip(1)[:, :k]
        vt = (u.T @ z) / lam.clamp_min(1e-300).sqrt()[:, None]
    sign = torch.sign(vt.gather(1, vt.abs().argmax(1, keepdim=True)))
    return vt * sign, float(lam.sum() / (z * z).sum().clamp_min(1e-300))
