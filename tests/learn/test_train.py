import numpy as np
import pytest
import torch

from learn.data import EpisodeArrays, Normaliser, split_windows
from learn.model import KoopmanAutoencoder
from learn.train import TrainConfig, train


def _episode(n=60, seed=0):
    """A travelling wave forced by a known input: frames (n, 2, 16, 32)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, n).astype(np.float32)
    yy, xx = np.meshgrid(np.linspace(-1, 1, 16), np.linspace(-1, 1, 32), indexing="ij")
    phase = 0.4 * np.arange(n) + 0.2 * np.cumsum(u)
    f = np.stack([np.sin(3 * xx[None] - phase[:, None, None]) * np.exp(-yy[None] ** 2),
                  np.cos(3 * xx[None] - phase[:, None, None]) * yy[None]], axis=1).astype(np.float32)
    return EpisodeArrays(path=None, frames=f, u=u, channels=["a", "b"], content_hash="x")


def _setup(tmp_path, epochs):
    eps = [_episode()]
    split = split_windows([60], window=9, stride=2, fractions=(0.7, 0.3, 0.0))
    norm = Normaliser.fit(eps, split["train"], 9)
    cfg = TrainConfig(window=9, stride=2, batch=4, epochs=epochs, lr=2e-3, seed=1)
    torch.manual_seed(0)
    model = KoopmanAutoencoder(2, 16, 32, widths=(8, 8), latent=8, inputs=1)
    return eps, split, norm, cfg, model


def test_tiny_training_lowers_the_loss(tmp_path):
    eps, split, norm, cfg, model = _setup(tmp_path, 8)
    hist = train(model, eps, split, norm, cfg, tmp_path, meta={"data": "x"})
    assert hist["train"][-1] < 0.8 * hist["train"][0]
    assert (tmp_path / "checkpoint.pt").exists()


def test_checkpoint_resume_continues_the_same_run(tmp_path):
    eps, split, norm, cfg, model = _setup(tmp_path, 4)
    full = train(model, eps, split, norm, cfg, tmp_path / "a", meta={"data": "x"})
    eps, split, norm, cfg2, model2 = _setup(tmp_path, 2)
    train(model2, eps, split, norm, cfg2, tmp_path / "b", meta={"data": "x"})
    eps, split, norm, cfg, model3 = _setup(tmp_path, 4)
    resumed = train(model3, eps, split, norm, cfg, tmp_path / "b", meta={"data": "x"}, resume=True)
    np.testing.assert_allclose(resumed["train"], full["train"], rtol=1e-5)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ck["epoch"] == 4 and ck["norm_mean"].shape == (2,)
    with pytest.raises(ValueError, match="another config or data set"):
        train(model3, eps, split, norm, cfg, tmp_path / "b", meta={"data": "other"}, resume=True)
