import pytest
import torch

from learn.linear import fit_a, rollout
from learn.model import KoopmanAutoencoder


def test_shapes_round_trip():
    m = KoopmanAutoencoder(4, 32, 64, widths=(8, 16), latent=12)
    x = torch.randn(2, 5, 4, 32, 64)
    c = m.encode(x)
    assert c.shape == (2, 5, 12)
    assert m.decode(c).shape == x.shape
    with pytest.raises(ValueError, match="divisible"):
        KoopmanAutoencoder(4, 30, 64, widths=(8, 16))


def test_a_few_steps_of_recursive_training_lower_the_loss():
    """The paper's loss: A from the first half of each window, recursive rollout, decode."""
    torch.manual_seed(0)
    t = torch.arange(17.0)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 16), torch.linspace(-1, 1, 32), indexing="ij")
    # travelling waves, a toy wake: (batch 4, T 17, C 2, 16, 32)
    phase = 0.4 * t[None, :, None, None] + torch.rand(4, 1, 1, 1) * 6
    x = torch.stack([torch.sin(3 * xx - phase) * torch.exp(-yy**2), torch.cos(3 * xx - phase) * yy], dim=2)
    m = KoopmanAutoencoder(2, 16, 32, widths=(8, 8), latent=8, inputs=0)
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)

    def loss_fn():
        c = m.encode(x)
        a = fit_a(c, n=8, ridge=1.0)
        pred = m.decode(rollout(a, c[:, 0], 17))
        return ((pred - x) ** 2).mean()

    first = loss_fn().item()
    for _ in range(60):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    assert loss_fn().item() < 0.5 * first


def test_pod_path_starts_training_at_the_pod_projection():
    # rank-5 frames and 5 latents: the untrained POD autoencoder reconstructs them exactly, and
    # the latent is the POD coefficient vector (the networks' last layers start at zero)
    from learn.model import KoopmanAutoencoder

    torch.manual_seed(0)
    basis = torch.randn(5, 2 * 16 * 16)
    frames = (torch.randn(40, 5) @ basis).reshape(40, 2, 16, 16)
    net = KoopmanAutoencoder(2, 16, 16, (4, 8), latent=5, inputs=1, pod=True).eval()
    assert net.set_pod(frames) == pytest.approx(1.0, abs=1e-6)
    c = net.encode(frames)
    torch.testing.assert_close(c, frames.flatten(1) @ net.encoder.pod.T)
    torch.testing.assert_close(net.decode(c), frames, atol=1e-4, rtol=1e-4)
    # the modes are saved with the weights
    again = KoopmanAutoencoder(2, 16, 16, (4, 8), latent=5, inputs=1, pod=True)
    again.load_state_dict(net.state_dict())
    torch.testing.assert_close(again.eval().decode(again.encode(frames)), frames, atol=1e-4, rtol=1e-4)


def test_global_a_starts_at_the_dmd_fit_of_the_pod_coefficients():
    # an exactly linear rank-4 system: with pod + global_a the untrained model is DMD, and predicts exactly
    from learn.model import KoopmanAutoencoder

    torch.manual_seed(1)
    q, _ = torch.linalg.qr(torch.randn(4, 4, dtype=torch.float64))
    a_true, b_true = 0.97 * q, torch.randn(4, 1, dtype=torch.float64)
    u = torch.rand(60, 1, dtype=torch.float64) * 2 - 1
    coef = [torch.randn(4, dtype=torch.float64)]
    for t in range(59):
        coef.append(a_true @ coef[-1] + b_true[:, 0] * u[t, 0])
    basis = torch.linalg.qr(torch.randn(2 * 8 * 8, 4, dtype=torch.float64))[0].T  # orthonormal rows
    frames = (torch.stack(coef) @ basis).reshape(60, 2, 8, 8).float()
    net = KoopmanAutoencoder(2, 8, 8, (4,), latent=4, inputs=1, pod=True, global_a=True).eval()
    net.set_pod(frames)
    c = net.encode(frames)
    net.set_dmd([(c[:-1], c[1:], u[:-1].float())], ridge=0.0)  # plain least squares: the exact system
    eig = lambda m: sorted(abs(complex(x)) for x in torch.linalg.eigvals(m.double()))
    assert eig(net.a) == pytest.approx(eig(a_true), abs=1e-4)
    pred = rollout(net.a[None], c[:1], 60, u[None, :-1].float(), net.b)
    torch.testing.assert_close(net.decode(pred[0]), frames, atol=2e-3, rtol=1e-3)
