import numpy as np
import torch

from learn.config import LearnConfig, ModelConfig
from learn.data import EpisodeArrays, Normaliser
from learn.dmd import DMDModel
from learn.dynamics import DynamicsModel
from learn.registry import load_model
from learn.evaluate import predict


def _linear_episode(n=80, r=4, seed=0):
    """Frames z_t = Phi^T a_t with a_{t+1} = A a_t + B u_t: an exactly linear, rank-r system."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((r, r)))
    a_true = 0.97 * q  # a stable rotation-like A
    b_true = rng.standard_normal((r, 1))
    u = rng.uniform(-1, 1, n)
    coef = np.zeros((n, r))
    coef[0] = rng.standard_normal(r)
    for t in range(n - 1):
        coef[t + 1] = a_true @ coef[t] + b_true[:, 0] * u[t]
    phi = rng.standard_normal((r, 2 * 6 * 8))
    frames = (coef @ phi).reshape(n, 2, 6, 8).astype(np.float32)
    return EpisodeArrays("lin.h5", frames, u.astype(np.float32), ["a", "b"], "h"), a_true


def test_dmd_recovers_a_known_linear_system_exactly(tmp_path):
    ep, a_true = _linear_episode()
    cfg = LearnConfig(model=ModelConfig(kind="dmd", latent=4, max_radius=0.0))
    norm = Normaliser(np.zeros(2, np.float32), np.ones(2, np.float32))
    meta = {"channels": ["a", "b"], "grid": [6, 8]}
    m = DMDModel.fit(cfg, [ep], [(0, i) for i in range(60)], norm, meta)
    assert isinstance(m, DynamicsModel)
    # same spectrum as the true A (A in the POD basis is a similarity transform of it)
    ev = np.sort_complex(np.linalg.eigvals(m.a.double().numpy()))
    np.testing.assert_allclose(ev, np.sort_complex(np.linalg.eigvals(a_true)), atol=1e-4)
    # and a 20-step prediction beyond the training frames under the recorded inputs is exact
    x = torch.from_numpy(ep.frames[58:78][None])
    u = torch.from_numpy(ep.u[58:78][None])
    pred = predict(m, x, u, history=2, steps=20)
    np.testing.assert_allclose(pred.numpy(), x.numpy(), atol=1e-3 * np.abs(ep.frames).max())
    m.meta["kind"] = "dmd"
    m.meta["learn_config"] = cfg.to_dict()
    m.save(tmp_path)
    again = load_model(tmp_path)
    torch.testing.assert_close(predict(again, x, u, 2, 20), pred)
