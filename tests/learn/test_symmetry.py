"""The reflection about y = 0 (``learn.symmetry``), the mirrored data (``train.mirror``), the centred
normalisation (``train.centre``) and the MPC's parity metric (``mpc.symmetric_weight``)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from learn.config import LearnConfig, ModelConfig, TrainConfig
from learn.data import EpisodeArrays, Normaliser, split_windows
from learn.hankel import HankelDMDModel
from learn.symmetry import SymmetryError, check_extent, mirrored, parity_metric, reflect
from mpc.config import MPCConfig
from taichi_cfd.errors import ConfigError

CH = ["rho", "mx", "my", "energy"]


def _field(seed=0, shape=(4, 6, 5)):
    return np.random.default_rng(seed).normal(size=shape)


def test_the_reflection_is_an_involution_that_flips_rows_and_the_odd_channels():
    x = _field()
    rx = reflect(x, CH)
    np.testing.assert_array_equal(reflect(rx, CH), x)  # R^2 = I
    np.testing.assert_array_equal(rx[1, 0], x[1, -1])  # mx even: row 0 <- the last row
    np.testing.assert_array_equal(rx[2, 0], -x[2, -1])  # my odd: negated
    assert np.isclose(np.sum(x * x), np.sum(rx * rx))  # orthogonal


def test_the_parity_metric_weighs_each_part_of_a_field_change():
    """With rows J = [a, s] (a antisymmetric, s symmetric): Q = J'(P_a + w P_s)J gives |a|^2, w |s|^2 and no cross term."""
    x = _field(1)
    anti, sym = (x - reflect(x, CH)) / 2, (x + reflect(x, CH)) / 2
    jac = np.stack([anti, sym])
    q = parity_metric(jac, CH, 0.25)
    np.testing.assert_allclose(q, np.diag([np.sum(anti**2), 0.25 * np.sum(sym**2)]), atol=1e-12)
    full = parity_metric(jac, CH, 1.0)  # w = 1: the plain metric J'J
    flat = jac.reshape(2, -1)
    np.testing.assert_allclose(full, flat @ flat.T, atol=1e-12)


def test_a_mirrored_episode_negates_the_input_and_lift_and_reflects_the_frames():
    frames = _field(2, (7, 4, 6, 5)).astype(np.float32)
    ep = EpisodeArrays(Path("a.h5"), frames, np.linspace(-1, 1, 7).astype(np.float32), CH, "h",
                       extent=(-2.0, 10.0, -3.0, 3.0), probe_xy=np.array([[2.0, 0.5]]), cl=np.arange(7.0))
    m = mirrored(ep)
    np.testing.assert_array_equal(m.u, -ep.u)
    np.testing.assert_array_equal(m.cl, -ep.cl)
    np.testing.assert_array_equal(m.frames, reflect(frames, CH))
    np.testing.assert_array_equal(m.probe_xy, [[2.0, -0.5]])
    assert m.content_hash != ep.content_hash and str(m.path).endswith("#mirror")
    with pytest.raises(SymmetryError, match="not symmetric about the centreline"):
        mirrored(replace(ep, extent=(-2.0, 10.0, -3.0, 2.0)))
    with pytest.raises(SymmetryError, match="no known sign"):
        reflect(frames, ["rho", "mx", "my", "temperature"])
    check_extent(-3.0, 3.0)


def test_mirrored_data_give_a_delay_model_that_commutes_with_the_reflection():
    """A linear system equivariant under R (x -> R x, u -> -u) fitted from data of one sense of input and their
    mirror image: the fitted model maps R x, -u to R of its prediction."""
    rng = np.random.default_rng(3)
    shape = (2, 4, 3)
    ch = ["mx", "my"]
    n = 120
    # modes: two antisymmetric (the input acts on them), one symmetric (decays on its own)
    base = [rng.normal(size=shape) for _ in range(3)]
    anti = [(b - reflect(b, ch)) / 2 for b in base[:2]]
    sym = (base[2] + reflect(base[2], ch)) / 2
    modes = np.stack([anti[0], anti[1], sym]).reshape(3, -1)
    a_true = np.array([[0.9, -0.3, 0.0], [0.3, 0.9, 0.0], [0.0, 0.0, 0.7]])
    b_true = np.array([0.5, 0.2, 0.0])
    u = np.clip(rng.normal(size=n), -1, 1) * (rng.uniform(size=n) > 0.5)  # inputs of one sign pattern
    c = np.zeros((n, 3))
    c[0] = [0.1, 0.0, 1.0]
    for t in range(n - 1):
        c[t + 1] = a_true @ c[t] + b_true * u[t]
    frames = (c @ modes).reshape(n, *shape).astype(np.float32)
    ep = EpisodeArrays(Path("x.h5"), frames, u.astype(np.float32), ch, "x", extent=(0.0, 1.0, -1.0, 1.0))
    eps = [ep, mirrored(ep)]
    tc = TrainConfig(window=20, stride=1, fractions=(1.0, 0.0, 0.0), ridge=1e-10)
    cfg = LearnConfig(model=ModelConfig(kind="hdmd", latent=3, delays=0, max_radius=0.0), train=tc)
    split = split_windows([n, n], window=20, stride=1, fractions=tc.fractions)
    norm = Normaliser(np.zeros(shape, np.float32), np.ones(2, np.float32))
    frames_fit = sorted({(e, i + j) for e, i in split["train"] for j in range(20)})
    meta = {"observation": {"channels": ch, "nx": 3, "ny": 4}, "channels": ch, "grid": [4, 3]}
    m = HankelDMDModel.fit(cfg, eps, frames_fit, norm, meta)
    x0 = torch.from_numpy(frames[10:11])
    for x, uu in ((x0, 0.7), (torch.from_numpy(np.ascontiguousarray(reflect(frames[10:11], ch))), -0.7)):
        s = m.encode(x)
        nxt = m.decode(m.step(s.double(), torch.tensor([uu], dtype=torch.float64)).float())
        if uu > 0:
            first = nxt.numpy()
        else:
            np.testing.assert_allclose(nxt.numpy(), reflect(first, ch), atol=1e-4)


def test_a_centred_normaliser_subtracts_the_centre_and_scales_by_the_deviation_from_it():
    frames = _field(4, (10, 2, 3, 4)).astype(np.float32)
    ep = EpisodeArrays(Path("c.h5"), frames, np.zeros(10, np.float32), ["mx", "my"], "c")
    centre = np.full((2, 3, 4), 0.5)
    norm = Normaliser.fit([ep], [(0, 0)], 10, "field", centre=centre)
    np.testing.assert_allclose(norm.mean, centre)
    dev = frames.astype(np.float64) - centre
    np.testing.assert_allclose(norm.std, np.sqrt((dev**2).mean(axis=(0, 2, 3))), rtol=1e-5)
    z = norm.apply(torch.from_numpy(centre.astype(np.float32)))
    assert float(z.abs().max()) == 0.0  # the centre is the origin of the model's coordinates


def test_centre_and_symmetric_weight_refuse_the_channel_scale():
    with pytest.raises(ConfigError, match="train.centre .* needs train.normalise"):
        TrainConfig(centre="base.h5", normalise="channel")
    with pytest.raises(ConfigError, match="mpc.symmetric_weight .* needs mpc.scale"):
        MPCConfig(symmetric_weight=0.1, scale="step")
    with pytest.raises(ConfigError, match="must lie in"):
        MPCConfig(symmetric_weight=-1.0, scale="field")
