"""What the evaluation promises, each in a test that fails if the promise is broken:

- A is fitted from the first ``fit_steps`` transitions of a training window only;
- ``predict`` never reads a frame after the history (the future is not seen);
- the normaliser is fitted on training frames only;
- the eigenvalue clip never acts in training, only where a model is used (evaluate, MPC).
"""

import numpy as np
import torch

from learn.config import LearnConfig
from learn.data import EpisodeArrays, Normaliser, split_windows
from learn.evaluate import predict
from learn.koopman import KoopmanModel, koopman_loss
from learn.linear import fit_a


def _model(max_radius: float = 0.0) -> KoopmanModel:
    cfg = LearnConfig.from_dict({"model": {"widths": [4, 8], "latent": 6, "forced": True, "max_radius": max_radius},
                                 "train": {"window": 9, "bf16": False, "ridge": 1e-3}})
    torch.manual_seed(0)
    norm = Normaliser(np.zeros((2, 1, 1), np.float32) + 1.0, np.ones(2, np.float32))
    return KoopmanModel.build(cfg, ["rho", "my"], (16, 16), {"channels": ["rho", "my"], "grid": [16, 16]}, norm)


def _frames(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 1.0 + 0.1 * torch.randn(1, n, 2, 16, 16, generator=g)


def test_a_depends_only_on_the_first_fit_steps_transitions():
    torch.manual_seed(0)
    c = torch.randn(3, 33, 6, dtype=torch.float64)
    u = torch.randn(3, 33, 1, dtype=torch.float64)
    b = torch.randn(6, 1, dtype=torch.float64)
    a = fit_a(c, u, b, n=16, ridge=0.1)
    c2, u2 = c.clone(), u.clone()
    c2[:, 17:] = 1e6  # everything after transition 16 changed
    u2[:, 16:] = -1e6
    assert torch.equal(fit_a(c2, u2, b, n=16, ridge=0.1), a)
    c2[:, 16] += 1.0  # the 16th transition's end point is used
    assert not torch.allclose(fit_a(c2, u2, b, n=16, ridge=0.1), a)


def test_training_loss_fits_a_on_fit_steps_then_predicts_the_rest():
    """The loss's A comes from the first fit_steps transitions; the later frames only enter as
    prediction targets - so changing the targets changes the loss, but not the A the loss uses.
    (In train mode the encoder's BatchNorm normalises by the batch's statistics, which do include
    the later frames; this test holds the statistics fixed - eval mode - to isolate the fit.)"""
    m = _model()
    m.net.eval()
    cfg = m.config.train
    frames = _frames(9)[0]
    idx = torch.arange(9)[None]
    u = torch.zeros(1, 9)
    base = koopman_loss(m.net, frames, idx, u, cfg, n=4).item()
    other = frames.clone()
    other[6:] += 0.5
    assert koopman_loss(m.net, other, idx, u, cfg, n=4).item() != base
    c = m.net.encode(frames)[None].double()
    a4 = fit_a(c, None, None, n=4, ridge=cfg.ridge)
    c_other = m.net.encode(other)[None].double()
    assert torch.allclose(fit_a(c_other, None, None, n=4, ridge=cfg.ridge), a4)


def test_predict_never_reads_a_frame_after_the_history():
    m = _model()
    x = _frames(20)
    u = torch.randn(1, 20) * 0.3
    ref = predict(m, x, u, history=8, steps=12)
    future = x.clone()
    future[:, 9:] = float("nan")  # frames 9.. are the future the prediction must not see
    out = predict(m, future, u, history=8, steps=12)
    assert torch.isfinite(out).all() and torch.equal(out, ref)


def test_normaliser_is_fitted_on_training_frames_only():
    rng = np.random.default_rng(0)
    frames = rng.normal(1.0, 0.1, (100, 2, 4, 4)).astype(np.float32)
    ep = EpisodeArrays(path="e.h5", frames=frames, u=np.zeros(100, np.float32), channels=["rho", "my"], content_hash="h")
    split = split_windows([100], window=9, stride=1, fractions=(0.6, 0.2, 0.2))
    n1 = Normaliser.fit([ep], split["train"], 9, "field")
    used = max(i for _, i in split["train"]) + 9  # frames 0..used-1 are training frames
    frames2 = frames.copy()
    frames2[used:] = 1e3  # validation and test frames changed beyond recognition
    ep2 = EpisodeArrays(path="e.h5", frames=frames2, u=ep.u, channels=ep.channels, content_hash="h")
    n2 = Normaliser.fit([ep2], split["train"], 9, "field")
    assert np.array_equal(n1.mean, n2.mean) and np.array_equal(n1.std, n2.std)
    assert np.allclose(n1.mean, frames[:used].mean(axis=0), atol=1e-6)


def test_the_eigenvalue_clip_never_acts_in_training_but_does_in_use():
    clipped, free = _model(max_radius=0.5), _model(max_radius=0.0)
    free.net.load_state_dict(clipped.net.state_dict())
    cfg = clipped.config.train
    frames = _frames(9)[0]
    idx, u = torch.arange(9)[None], torch.zeros(1, 9)
    assert koopman_loss(clipped.net, frames, idx, u, cfg, n=8).item() == koopman_loss(free.net, frames, idx, u, cfg, n=8).item()
    # in use, the clip bounds the fitted A's spectral radius (a random net's A is not inside 0.5)
    c = clipped.encode(_frames(9))
    a_free = free.fit_dynamics(c, u).a
    a_clip = clipped.fit_dynamics(c, u).a
    rho = lambda a: torch.linalg.eigvals(a.double()).abs().max().item()
    assert rho(a_free) > 0.5 and abs(rho(a_clip) - 0.5) < 1e-6
    # a caller's clip (the MPC's mpc.max_radius) acts on that fit alone: the model's own is untouched
    a_call = free.fit_dynamics(c, u, max_radius=0.5).a
    assert abs(rho(a_call) - 0.5) < 1e-6 and free.max_radius == 0.0
    assert rho(clipped.fit_dynamics(c, u, max_radius=0.0).a) > 0.5 and clipped.max_radius == 0.5


def test_every_model_kind_meets_the_dynamics_protocol():
    """DynamicsModel names what MPC and evaluation use: linear_dynamics, max_radius, input_matrix()."""
    from learn.dynamics import DynamicsModel
    from learn.registry import model_classes

    for kind, cls in model_classes().items():
        for name in ("linear_dynamics", "input_matrix", "fit_dynamics", "encode", "decode", "rollout"):
            assert hasattr(cls, name), (kind, name)
    m = _model()
    assert isinstance(m, DynamicsModel) and m.linear_dynamics
    assert m.input_matrix() is m.net.b and m.input_matrix().shape == (6, 1)
