from dataclasses import replace

import numpy as np
import pytest
import torch

from learn.config import LearnConfig, ModelConfig, TrainConfig
from learn.data import EpisodeArrays, Normaliser, gather, split_windows
from learn.registry import load_model
from learn.koopman import KoopmanModel
from learn.pipeline import train_model
from learn.train import batch_frames, batches, train


def _episode(n=60, seed=0):
    """A travelling wave forced by a known input: frames (n, 2, 16, 32)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, n).astype(np.float32)
    yy, xx = np.meshgrid(np.linspace(-1, 1, 16), np.linspace(-1, 1, 32), indexing="ij")
    phase = 0.4 * np.arange(n) + 0.2 * np.cumsum(u)
    f = np.stack([np.sin(3 * xx[None] - phase[:, None, None]) * np.exp(-yy[None] ** 2),
                  np.cos(3 * xx[None] - phase[:, None, None]) * yy[None]], axis=1).astype(np.float32)
    return EpisodeArrays(path=None, frames=f, u=u, channels=["a", "b"], content_hash="x")


def _setup(epochs, bf16=False):
    eps = [_episode()]
    tc = TrainConfig(window=9, stride=2, batch=4, group=2, epochs=epochs, lr=2e-3, seed=1, bf16=bf16,
                     fractions=(0.7, 0.3, 0.0))
    cfg = LearnConfig(model=ModelConfig(widths=(8, 8), latent=8), train=tc)
    split = split_windows([60], window=9, stride=2, fractions=tc.fractions)
    norm = Normaliser.fit(eps, split["train"], 9)
    torch.manual_seed(0)
    model = KoopmanModel.build(cfg, ["a", "b"], (16, 32), {"data": {"hashes": ["x"]}}, norm)
    return eps, split, tc, model


def test_batches_encode_each_shared_frame_once():
    eps, split, tc, model = _setup(1)
    wins = next(iter(batches(split["train"], tc, None)))
    frames, idx, u = batch_frames(eps, wins, tc.window, model.norm, "cpu")
    x, uu = gather(eps, wins, tc.window)
    assert frames.shape[0] == len({(e, i + k) for e, i in wins for k in range(tc.window)}) < idx.numel()
    torch.testing.assert_close(frames[idx], model.norm.apply(x))  # the same windows, frame for frame
    torch.testing.assert_close(u, uu)


@pytest.mark.parametrize("bf16", [False, True])
def test_tiny_training_lowers_the_loss(tmp_path, bf16):
    eps, split, tc, model = _setup(8, bf16)
    hist = train(model, eps, split, tc, tmp_path)
    assert hist["train"][-1] < 0.8 * hist["train"][0]
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "model.pt").exists()


def test_checkpoint_resume_continues_the_same_run(tmp_path):
    from learn.train import resume_key

    eps, split, tc, model = _setup(4)
    full = train(model, eps, split, tc, tmp_path / "a")
    eps, split, tc2, model2 = _setup(2)
    train(model2, eps, split, tc2, tmp_path / "b")
    eps, split, tc, model3 = _setup(4)
    resumed = train(model3, eps, split, tc, tmp_path / "b", resume=True)
    np.testing.assert_allclose(resumed["train"], full["train"], rtol=1e-5)
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ck["epoch"] == 4 and ck["norm_std"].shape == (2,) and '"hashes": ["x"]' in ck["meta"]
    assert ck["updates"] == model3.meta["budget"]["updates"] == model.meta["budget"]["updates"]  # counted on across the resume
    eps, split, tc, model4 = _setup(4)
    model4.meta["data"] = {"hashes": ["other"]}
    with pytest.raises(ValueError, match="another config or data set"):
        train(model4, eps, split, tc, tmp_path / "b", resume=True)
    fresh = train(model4, eps, split, tc, tmp_path / "b", resume=True, restart_stale=True)  # a stage rerun on new data
    assert fresh["epoch"] == [1, 2, 3, 4]
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["meta"] == resume_key(model4.meta)


def test_saved_model_predicts_the_same_after_loading(tmp_path):
    eps, split, tc, model = _setup(2)
    train(model, eps, split, tc, tmp_path)
    again = load_model(tmp_path)
    x = torch.from_numpy(eps[0].frames[:12])
    u = torch.from_numpy(eps[0].u[:12])[None]
    for m in (model, again):
        c = m.encode(x)[None]
        m.pred = m.decode(m.rollout(m.fit_dynamics(c[:, :9], u), u, 12))
    torch.testing.assert_close(model.pred, again.pred)
    assert model.pred.shape == (1, 12, 2, 16, 32)


def test_shipped_configs_hold_valid_learning_sections():
    from learn.config import SECTIONS
    from taichi_cfd.config import load_raw

    for name, widths in (("quick", (16, 32, 64, 64)), ("paper", (256, 128, 64, 32, 16))):
        raw = load_raw(f"configs/{name}.toml")
        cfg = LearnConfig.from_dict({k: v for k, v in raw.items() if k in SECTIONS})
        assert cfg.model.widths == widths and cfg.train.window == 33 and cfg.eval.horizons == (32, 64, 128)


def test_resume_key_ignores_the_budget_and_the_spelling_of_paths():
    from learn.train import resume_key

    a = {"data": {"files": ["runs/demo/f.h5"], "hashes": ["h"]}, "learn_config": {"train": {"epochs": 5, "lr": 1}}}
    b = {"data": {"files": ["/abs/runs/demo/f.h5"], "hashes": ["h"]}, "learn_config": {"train": {"epochs": 9, "lr": 1}}}
    assert resume_key(a) == resume_key(b)
    b["data"]["hashes"] = ["other"]
    assert resume_key(a) != resume_key(b)


def test_pod_and_global_a_train_stably_and_ignore_the_history(tmp_path):
    # 8 POD modes of a travelling wave that excites ~4: plain least squares would leave a large,
    # non-normal A along the idle modes that the first Adam step blows up (measured: spectral radius
    # 0.99 -> 93 in one step, loss inf); the ridge of set_dmd keeps the start tame
    eps = [_episode()]
    tc = TrainConfig(window=9, stride=2, batch=4, group=2, epochs=3, lr=2e-3, seed=1, bf16=False,
                     fractions=(0.7, 0.3, 0.0))
    cfg = LearnConfig(model=ModelConfig(widths=(8, 8), latent=8, pod=True, global_a=True), train=tc)
    split = split_windows([60], window=9, stride=2, fractions=tc.fractions)
    norm = Normaliser.fit(eps, split["train"], 9, "field")
    meta = {"data": {"hashes": ["x"]}, "observation": {"ny": 16, "nx": 32, "channels": ["a", "b"]}}
    torch.manual_seed(0)
    trained, hist = train_model(cfg, eps, split, norm, meta, tmp_path / "m")
    assert all(np.isfinite(hist["train"])) and hist["train"][-1] < 0.5 and trained.meta["pod_energy"] > 0.99
    assert torch.linalg.eigvals(trained.net.a.detach().double()).abs().max() < 1.2
    # the history gives only the initial state: two histories with the same first latent, same A
    c = torch.randn(2, 17, 8)
    d1 = trained.fit_dynamics(c, torch.randn(2, 16))
    d2 = trained.fit_dynamics(torch.cat([c[:, :1], torch.randn(2, 16, 8)], 1), torch.randn(2, 16))
    torch.testing.assert_close(d1.a, d2.a)
    torch.testing.assert_close(d1.c1, d2.c1)
    assert trained.last_seen(16) == 0  # the evaluation counts its lead times from frame 0


def test_budgets_are_counts_and_the_time_cap_says_when_it_bites(tmp_path, capsys):
    import json
    from dataclasses import replace

    eps, split, tc, model = _setup(5)
    n_batches = len(list(batches(split["train"], tc, None)))
    train(model, eps, split, replace(tc, max_updates=n_batches + 1), tmp_path / "u")
    b = model.meta["budget"]  # the update budget ends the second epoch after its first batch
    assert (b["stopped_by"], b["epochs_run"], b["budget_cut"]) == ("updates", 2, False)
    assert b["updates"] == n_batches + 1  # the count of optimizer updates run, the unit a fair comparison matches
    assert json.loads((tmp_path / "u" / "model.json").read_text())["budget"] == b
    eps, split, tc, model = _setup(5)
    train(model, eps, split, tc, tmp_path / "e")
    assert model.meta["budget"]["stopped_by"] in ("epochs", "plateau") and not model.meta["budget"]["budget_cut"]
    assert model.meta["budget"]["updates"] == model.meta["budget"]["epochs_run"] * n_batches
    eps, split, tc, model = _setup(5)
    train(model, eps, split, replace(tc, max_minutes=1e-9), tmp_path / "t")  # the cap bites in the first batch
    b = model.meta["budget"]
    assert (b["stopped_by"], b["epochs_run"], b["budget_cut"]) == ("time cap", 1, True) and b["updates"] == 1
    assert "safety cap train.max_minutes" in capsys.readouterr().err


def test_two_trainings_on_the_same_inputs_give_the_same_weights(tmp_path):
    from learn.runtime import configure_torch

    configure_torch("cpu", 2)  # two threads: their order of work must not change the numbers
    runs = []
    for k in range(2):
        eps, split, tc, model = _setup(1)
        runs.append((train(model, eps, split, tc, tmp_path / str(k))["train"],
                     {n: p.detach().clone() for n, p in model.net.state_dict().items()}))
    assert runs[0][0] == runs[1][0]  # the loss history, to the bit
    for n, p in runs[0][1].items():
        assert torch.equal(p, runs[1][1][n]), n


def test_init_from_a_forced_model_keeps_its_input_matrix(tmp_path):
    """train_model(init=a forced model): every weight, B included, starts from it (a fine-tune, e.g. data
    aggregation); from an unforced model B starts at zero."""
    eps, split, tc, model = _setup(1)
    cfg = LearnConfig(model=ModelConfig(widths=(8, 8), latent=8, forced=True), train=replace(tc, epochs=1, lr=1e-12))
    with torch.no_grad():
        model.net.b.copy_(torch.arange(8, dtype=torch.float32)[:, None])  # a forced model's B, made recognisable
    meta = {"observation": {"ny": 16, "nx": 32, "channels": ["a", "b"]}, "data": {"hashes": ["x"]}}
    tuned, _ = train_model(cfg, eps, split, model.norm, meta, tmp_path / "tuned", init=model)
    assert torch.allclose(tuned.net.b, model.net.b, atol=1e-6)  # lr 1e-12: the init's B, to round-off
    mine = dict(model.net.named_parameters())  # the weights (batch-norm statistics move in one epoch)
    assert all(torch.allclose(p, mine[n], atol=1e-6) for n, p in tuned.net.named_parameters())
    unforced = LearnConfig(model=ModelConfig(widths=(8, 8), latent=8, forced=False), train=replace(tc, epochs=1, lr=1e-12))
    torch.manual_seed(0)
    free = KoopmanModel.build(unforced, ["a", "b"], (16, 32), {"data": {"hashes": ["x"]}}, model.norm)
    started, _ = train_model(cfg, eps, split, model.norm, meta, tmp_path / "from_free", init=free)
    assert started.net.b.abs().max() < 1e-6  # an unforced init has no B: it starts at zero


def test_the_progress_bar_ends_on_the_last_epochs_validation_loss(tmp_path, capsys, monkeypatch):
    """The bar's last state shows the last epoch's validation loss (it once kept the one before)."""
    monkeypatch.setenv("COLUMNS", "200")  # the whole info field on one line
    eps, split, tc, model = _setup(2)
    hist = train(model, eps, split, tc, tmp_path, progress=True)
    err = capsys.readouterr().err
    bar = [line for line in err.splitlines() if line.startswith("training")][-1]
    assert f"epoch 2/2  loss {hist['train'][-1]:.4f}  val {hist['val'][-1]:.4f}" in bar, err
    assert f"epoch 2: loss {hist['train'][-1]:.5f}  val {hist['val'][-1]:.5f}" in err


def test_the_stop_reason_is_the_first_that_holds():
    from learn.train import stop_reason

    assert stop_reason(cut=True, plateau=True, capped=True, by_updates=True) == "time cap"
    assert stop_reason(cut=False, plateau=True, capped=True, by_updates=True) == "plateau"
    assert stop_reason(cut=False, plateau=False, capped=True, by_updates=True) == "updates"
    assert stop_reason(cut=False, plateau=False, capped=True, by_updates=False) == "epochs"  # the epochs ran out
    assert stop_reason(cut=False, plateau=False, capped=False, by_updates=True) == "epochs"
