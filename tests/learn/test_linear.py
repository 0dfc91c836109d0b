"""Least squares recovers known linear latent dynamics; the rollout applies B u every step."""

import math

import pytest
import torch

from learn.linear import fit_a, ridge_fit, rollout


def _system(k=6, m=1, t=40, batch=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(k, k, generator=g, dtype=torch.float64))
    a = 0.97 * q  # a stable rotation-like map
    b = torch.randn(k, m, generator=g, dtype=torch.float64)
    u = torch.randn(batch, t, m, generator=g, dtype=torch.float64)
    c = [torch.randn(batch, k, generator=g, dtype=torch.float64)]
    for i in range(t - 1):
        c.append(c[-1] @ a.T + u[:, i] @ b.T)
    return a, b, u, torch.stack(c, 1)


def test_least_squares_recovers_a_known_a():
    a, _, _, c = _system(m=1)
    free = [c[:, 0]]
    for _ in range(39):  # unforced: c_{t+1} = A c_t
        free.append(free[-1] @ a.T)
    est = fit_a(torch.stack(free, 1))
    assert torch.allclose(est, a.expand_as(est), atol=1e-6)


def test_least_squares_recovers_a_given_b():
    a, b, u, c = _system(m=2)
    est = fit_a(c, u, b)
    assert torch.allclose(est, a.expand_as(est), atol=1e-6)
    # on fewer transitions than latent dims (the paper's 16 < 32) A fits those transitions exactly
    a16 = fit_a(c, u, b, n=4)
    pred = c[:, :4] @ a16.transpose(1, 2) + u[:, :4] @ b.T
    assert torch.allclose(pred, c[:, 1:5], atol=1e-8)


def test_ridge_shrinks_towards_zero():
    _, b, u, c = _system(m=1)
    assert fit_a(c, u, b, ridge=1e3).norm() < fit_a(c, u, b).norm()


def test_ridge_fit_is_fit_a_on_stacked_pairs():
    """[A B] by ridge_fit on all (c_t, u_t) -> c_{t+1} rows recovers the system; with B known it
    equals fit_a of one window (the same normal equations)."""
    a, b, u, c = _system(m=2, batch=1)
    x = torch.cat([c[0, :-1], u[0, :-1]], 1)  # (N, k + m)
    ab = ridge_fit(x, c[0, 1:], 0.0)
    assert torch.allclose(ab, torch.cat([a, b], 1), atol=1e-8)
    y = c[0, 1:] - u[0, :-1] @ b.T
    assert torch.allclose(ridge_fit(c[0, :-1], y, 0.5), fit_a(c, u, b, ridge=0.5)[0], atol=1e-10)


def test_gradients_flow_through_the_fit():
    _, b, u, c = _system(m=1)
    c = c.clone().requires_grad_(True)
    bb = b.clone().requires_grad_(True)
    a = fit_a(c, u, bb, n=16, ridge=1.0)
    pred = rollout(a, c[:, 0], 32, u, bb)
    loss = ((pred - c[:, :32]) ** 2).sum() + a.square().sum()
    loss.backward()
    assert torch.isfinite(c.grad).all() and c.grad.abs().sum() > 0
    assert torch.isfinite(bb.grad).all() and bb.grad.abs().sum() > 0


def test_rollout_applies_b_u_at_every_step_including_the_first():
    k, m = 3, 1
    a = torch.zeros(1, k, k, dtype=torch.float64)
    b = torch.ones(k, m, dtype=torch.float64)
    u = torch.arange(1.0, 6.0, dtype=torch.float64).reshape(1, 5, 1)
    out = rollout(a, torch.zeros(1, k, dtype=torch.float64), 5, u, b)
    # with A = 0: c^_{t+1} = B u_t, so c^_2 = u_1 (the first input is not dropped)
    assert torch.equal(out[0, :, 0], torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0], dtype=torch.float64))
    a, b, u, c = _system(m=1)
    assert torch.allclose(rollout(a.expand(3, -1, -1), c[:, 0], 40, u, b), c, atol=1e-10)


def test_spectral_clip_scales_only_the_growing_eigenvalues():
    from learn.linear import clip_spectral_radius

    th = 0.3
    rot = 1.1 * torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    a = torch.zeros(2, 3, 3)
    a[0, :2, :2], a[0, 2, 2] = rot, 0.5  # eigenvalues 1.1 e^{+-i th} and 0.5
    a[1] = torch.diag(torch.tensor([0.9, -0.2, 0.3]))  # already inside: unchanged
    out = clip_spectral_radius(a, 1.0)
    lam = torch.linalg.eigvals(out[0].double())
    assert sorted(lam.abs().tolist()) == pytest.approx([0.5, 1.0, 1.0], abs=1e-6)
    assert sorted(lam.angle().abs().tolist()) == pytest.approx([0.0, th, th], abs=1e-6)  # phases kept
    assert torch.equal(out[1], a[1]) and out.dtype == a.dtype


def test_pod_from_the_gram_matrix_is_the_svds_leading_subspace():
    """learn.linear.pod (the N x N Gram route) against torch's SVD: the same modes (up to sign, which
    pod fixes: each mode's largest entry positive) and the same energy fraction."""
    from learn.linear import pod

    g = torch.Generator().manual_seed(0)
    u = torch.linalg.qr(torch.randn(300, 40, generator=g, dtype=torch.float64))[0]
    v = torch.linalg.qr(torch.randn(5000, 40, generator=g, dtype=torch.float64))[0]
    z = (u * torch.logspace(0, -5, 40, dtype=torch.float64)) @ v.T  # (N, D), N < D, decaying spectrum
    vt, energy = pod(z.float(), 12)
    _, s, ref = torch.linalg.svd(z, full_matrices=False)
    assert vt.shape == (12, 5000)
    assert torch.allclose((vt * ref[:12]).sum(1).abs(), torch.ones(12, dtype=torch.float64), atol=1e-6)
    assert abs(energy - float((s[:12] ** 2).sum() / (s**2).sum())) < 1e-9
    assert (vt.gather(1, vt.abs().argmax(1, keepdim=True)) > 0).all()
    tall, _ = pod(z[:, :100].T.contiguous(), 5)  # N > D: the SVD branch, same conventions
    assert tall.shape == (5, 300) and (tall.gather(1, tall.abs().argmax(1, keepdim=True)) > 0).all()
