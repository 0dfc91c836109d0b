"""The paper's baselines (Takeishi, Deep VBF) and DMD behind the same interface as Deep Koopman."""

import csv

import numpy as np
import pytest
import torch

from learn.config import EvalConfig, LearnConfig, ModelConfig, TrainConfig
from learn.data import Normaliser, split_windows
from learn.dynamics import DynamicsModel
from learn.registry import model_classes
from learn.evaluate import evaluate, write_errors_csv
from learn.koopman import TakeishiModel, koopman_loss
from learn.pipeline import train_model
from learn.train import batch_frames, batches, train
from learn.vbf import VBFModel, kl_standard_normal
from tests.learn.test_train import _episode

N = 90


def _data(kind, epochs=6):
    eps = [_episode(N)]
    tc = TrainConfig(window=9, stride=2, batch=4, group=2, epochs=epochs, lr=2e-3, seed=1, bf16=False,
                     fractions=(0.7, 0.3, 0.0), kl_anneal=2.0)
    cfg = LearnConfig(model=ModelConfig(kind=kind, widths=(8, 8), latent=8, noise=4, hidden=16), train=tc)
    split = split_windows([N], window=9, stride=2, fractions=tc.fractions)
    return eps, split, cfg, Normaliser.fit(eps, split["train"], 9)


def _setup(kind, epochs=6):
    eps, split, cfg, norm = _data(kind, epochs)
    torch.manual_seed(0)
    model = model_classes()[kind].build(cfg, ["a", "b"], (16, 32), {"data": {"hashes": ["x"]}}, norm)
    return eps, split, cfg.train, model


@pytest.mark.parametrize("kind", ["takeishi", "vbf"])
def test_baseline_training_lowers_its_loss(tmp_path, kind):
    eps, split, tc, model = _setup(kind, epochs=12)  # the VBF sits on a plateau for ~7 epochs first
    hist = train(model, eps, split, tc, tmp_path)
    assert hist["train"][-1] < 0.8 * hist["train"][0]
    assert (tmp_path / "model.pt").exists()
    assert model.history == tc.window - 1  # the paper: both fit on the first 32 steps at test time


def test_takeishi_loss_is_the_one_step_prediction_of_a_fitted_on_the_whole_window():
    eps, split, tc, model = _setup("takeishi")
    net = model.net.eval()
    frames, idx, u = batch_frames(eps, next(iter(batches(split["train"], tc, None))), tc.window, model.norm, "cpu")
    with torch.no_grad():
        c = net.encode(frames)[idx]  # (B, T+1, k)
        x, y = c[:, :-1].transpose(1, 2), c[:, 1:].transpose(1, 2) - net.b @ u[:, None, :-1]
        a = y @ x.transpose(1, 2) @ torch.linalg.inv(x @ x.transpose(1, 2) + tc.ridge * torch.eye(8))
        y_pred = (a @ x).transpose(1, 2) + u[:, :-1, None] @ net.b.T
        want = ((net.decode(c[:, :-1]) - frames[idx[:, :-1]]) ** 2).mean() + \
            ((net.decode(y_pred) - frames[idx[:, 1:]]) ** 2).mean()
        got = model.loss(frames, idx, u, tc)
        recursive = koopman_loss(net, frames, idx, u, tc, n=tc.window - 1, recursive=True)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    assert not torch.isclose(got, recursive)  # the recursive loss differs once A is not exact


def test_vbf_kl_is_non_negative_and_zero_only_at_the_prior():
    g = torch.Generator().manual_seed(0)
    mean, std = torch.randn(500, 6, generator=g), torch.rand(500, 6, generator=g) * 3 + 1e-3
    assert (kl_standard_normal(mean, std) >= 0).all()
    assert kl_standard_normal(torch.zeros(1, 6), torch.ones(1, 6)).abs().item() < 1e-7


def test_vbf_transitions_have_the_right_shapes_and_sample_only_in_training():
    eps, split, tc, model = _setup("vbf")
    net = model.net
    f = torch.randn(3, 9, 8)  # (B, n + 1, F)
    u = torch.randn(3, 8, 1)
    net.train()
    z, w, kl = net.filter(f, u, 8, sample=True)
    assert z.shape == (3, 9, 8) and w.shape == (3, 8, 4) and kl.shape == (3, 9) and (kl >= 0).all()
    z2, _, _ = net.filter(f, u, 8, sample=True)
    assert not torch.allclose(z, z2)  # sampled
    assert net.step(z[:, 0], u[:, 0], w[:, 0]).shape == (3, 8)
    za, _, _ = net.filter(f, u, 8, sample=False)
    zb, _, _ = net.filter(f, u, 8, sample=False)
    torch.testing.assert_close(za, zb)  # posterior means: deterministic


def test_vbf_reconstructs_its_history_then_predicts_with_the_prior_mean():
    eps, split, tc, model = _setup("vbf")
    x = torch.from_numpy(eps[0].frames[:20])[None]
    u = torch.from_numpy(eps[0].u[:20])[None]
    f = model.encode(x)
    dyn = model.fit_dynamics(f[:, :9], u[:, :8])
    z = model.rollout(dyn, u, 20)
    torch.testing.assert_close(z[:, :9], dyn.z)  # the filtered history
    zt = z[:, 8]
    for t in range(8, 19):  # beyond it: z_{t+1} = A_t z_t + B_t u_t, w = 0
        zt = model.net.step(zt, u[:, t, None], torch.zeros(1, 4))
        torch.testing.assert_close(z[:, t + 1], zt)
    assert model.decode(z).shape == (1, 20, 2, 16, 32)


def test_every_model_is_evaluated_through_the_same_interface(tmp_path):
    """Four kinds in one evaluation; a model's name is a label only (renaming changes no number)."""
    models = {}
    for kind in ("koopman", "takeishi", "vbf", "dmd"):
        eps, split, cfg, norm = _data(kind, epochs=1)
        meta = {"data": {"hashes": ["x"], "fractions": [0.7, 0.3, 0.0]},
                "observation": {"ny": 16, "nx": 32, "channels": ["a", "b"]}}
        m, _ = train_model(cfg, eps, split, norm, meta, tmp_path / kind)
        assert isinstance(m, DynamicsModel)
        models[kind] = m
    test = [_episode(N, seed=5)]
    test[0].content_hash = "unseen"
    cfg = EvalConfig(sequences=3, history=4, horizons=(20, 40), table_steps=(4, 8, 16, 32))
    r = evaluate(models, test, cfg)
    assert r.history == {"koopman": 4, "takeishi": 8, "vbf": 8, "dmd": 4, "mean_field": 0, "persistence": 4}
    # the reference rows, by hand: persistence is exact on the history and holds frame 4 after it;
    # the mean field: here the models standardise per channel, so it is the test data's time-mean (and says so)
    per = r.errors["persistence"]["rel"]
    assert np.all(per[:, :5] == 0) and np.all(per[:, 6:] > 0)
    e, s0 = r.starts[0]
    truth = test[e].frames[s0: s0 + r.length].astype(np.float64)
    assert models["koopman"].norm.mean.ndim == 1 and r.mean_field_from.startswith("test data")
    mean = test[0].frames.mean(0).astype(np.float64)
    hand = np.abs(mean - truth).sum(axis=(1, 2, 3)) / np.abs(truth).sum(axis=(1, 2, 3))
    np.testing.assert_allclose(r.errors["mean_field"]["rel"][0], hand, rtol=1e-5)
    assert set(r.table["vbf"]) == {"4", "8", "16", "32"}
    with open(write_errors_csv(r, tmp_path / "errors.csv")) as fh:
        cols = next(csv.reader(fh))
    for kind in models:
        assert {f"error_{kind}_mean", f"error_{kind}_std"} <= set(cols)
    renamed = evaluate({"zzz": models["vbf"], "yyy": models["takeishi"]}, test, cfg)
    np.testing.assert_array_equal(renamed.errors["zzz"]["rel"], r.errors["vbf"]["rel"])
    np.testing.assert_array_equal(renamed.errors["yyy"]["fluct"], r.errors["takeishi"]["fluct"])
    assert isinstance(models["takeishi"], TakeishiModel) and isinstance(models["vbf"], VBFModel)


def test_the_vbf_with_the_pod_path_starts_as_the_linear_filter_of_dmd_and_predicts_before_training():
    """``model.pod``: z_1 is the first frame's POD coefficients, every A_k, B_k the DMD fit on them, so that
    the untrained filter predicts like DMD; Karl et al.'s start (no POD path) predicts the mean field."""
    import dataclasses

    from learn.model import dmd_fit, latent_pairs, pod_frames

    err = {}
    for pod in (False, True):
        eps, split, cfg, norm = _data("vbf")
        cfg = LearnConfig(model=dataclasses.replace(cfg.model, pod=pod), train=cfg.train)
        torch.manual_seed(0)
        model = VBFModel.build(cfg, ["a", "b"], (16, 32), {"data": {"hashes": ["x"]}}, norm)
        model.prepare(eps, split)
        x, u = torch.from_numpy(eps[0].frames[None, 60:90]), torch.from_numpy(eps[0].u[None, 60:90])
        f = model.encode(x)
        dyn = model.fit_dynamics(f[:, :9], u[:, :8])
        pred = model.decode(model.rollout(dyn, u, 30))
        err[pod] = float((pred - x).abs().mean() / (x - x.mean(1, keepdim=True)).abs().mean())
        if pod:
            z = norm.apply(x[0]).flatten(1) @ model.net.encoder.pod.T.double().float()
            torch.testing.assert_close(f[0], z, atol=1e-5, rtol=1e-4)  # the networks' parts start at zero
            torch.testing.assert_close(dyn.z[:, 0], f[:, 0], atol=1e-5, rtol=1e-4)  # z_1 = f_1
            a, b = dmd_fit(latent_pairs(model.net.encoder, norm, eps, pod_frames(eps, split, 9)), cfg.train.ridge, True)
            for k in range(cfg.model.mixtures):
                torch.testing.assert_close(model.net.a[k], a.float())
                torch.testing.assert_close(model.net.b[k], b.float())
    assert err[True] < 0.5 * err[False] and err[False] > 0.8, err
