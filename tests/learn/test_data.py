import numpy as np
import pytest
import torch

from learn.data import Normaliser, gather, load_episodes, split_windows
from taichi_cfd.datafile import DataFileError, EpisodeWriter


def _write(path, n=50, channels=("rho", "mx"), shape=(8, 16), seed=0):
    rng = np.random.default_rng(seed)
    w = EpisodeWriter(path, channels, shape, np.zeros((1, 2)), {"config": "{}", "kind": "episode", "re": 50.0,
                                                                 "grid_extent": [0, 1, 0, 1]})
    for k in range(n):
        w.append(rng.standard_normal((len(channels), *shape)) * (1 + np.arange(len(channels)))[:, None, None],
                 0.1 * k, 0.5 * k, 1.0, 0.0, np.zeros((1, 2)), np.zeros(2))
    return w.close(truncated=False)


def test_windows_never_straddle_episodes_or_splits():
    lengths = [100, 60]
    s = split_windows(lengths, window=33, stride=1)
    used = {name: {(e, i + k) for e, i in s[name] for k in range(33)} for name in s}
    assert not used["train"] & used["test"] and not used["train"] & used["val"] and not used["val"] & used["test"]
    for name in s:
        for e, i in s[name]:
            assert 0 <= i and i + 33 <= lengths[e]
    assert len(s["train"]) == (80 - 33 + 1) + (48 - 33 + 1)
    by_ep = split_windows([100, 100, 100, 100, 100, 100, 100, 100, 100, 100], window=33, by="episode")
    assert {e for e, _ in by_ep["test"]} == {9} and {e for e, _ in by_ep["val"]} == {8}


def test_normaliser_from_training_frames(tmp_path):
    eps = load_episodes([_write(tmp_path / "a.h5")])
    norm = Normaliser.fit(eps, [(0, 0)], window=50)
    x = torch.from_numpy(eps[0].frames)
    z = norm.apply(x)
    np.testing.assert_allclose(z.mean(dim=(0, 2, 3)).numpy(), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(dim=(0, 2, 3), unbiased=False).numpy(), 1, atol=1e-4)
    assert torch.allclose(norm.invert(z), x, atol=1e-5)
    field = Normaliser.fit(eps, [(0, 0)], window=50, mode="field")
    z = field.apply(x)  # fluctuations about the time-mean field, unit variance per channel
    np.testing.assert_allclose(z.mean(dim=0).numpy(), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(dim=(0, 2, 3), unbiased=False).numpy(), 1, atol=1e-4)
    assert torch.allclose(field.invert(z), x, atol=1e-5)
    xb, ub = gather(eps, [(0, 3), (0, 10)], 5)
    assert xb.shape == (2, 5, 2, 8, 16) and ub.shape == (2, 5)
    assert torch.allclose(ub[1], torch.tensor([1.0, 1.1, 1.2, 1.3, 1.4]))


def test_files_of_another_grid_or_channel_set_are_refused(tmp_path):
    a = _write(tmp_path / "a.h5")
    b = _write(tmp_path / "b.h5", shape=(8, 32))
    c = _write(tmp_path / "c.h5", channels=("rho", "my"))
    with pytest.raises(DataFileError, match="b.h5: grid 8 x 32 differs"):
        load_episodes([a, b])
    with pytest.raises(DataFileError, match="c.h5: channels"):
        load_episodes([a, c])
    with pytest.raises(DataFileError, match="no such episode file"):
        load_episodes([tmp_path / "nope.h5"])


@pytest.mark.parametrize("seed", range(6))
def test_episode_split_never_leaks_an_episode(seed):
    # random campaigns (episode lengths, fractions, strides): each episode lands in exactly one split, with
    # every window it can give; a test episode is refused by the evaluation of a model trained that way
    from learn.evaluate import unseen_range

    rng = np.random.default_rng(seed)
    lengths = rng.integers(20, 200, size=rng.integers(3, 12)).tolist()
    fr = rng.dirichlet([3, 1, 1])
    stride = int(rng.integers(1, 4))
    s = split_windows(lengths, window=17, stride=stride, fractions=tuple(fr), by="episode")
    eps = {k: {e for e, _ in v} for k, v in s.items()}
    assert not eps["train"] & eps["val"] and not eps["train"] & eps["test"] and not eps["val"] & eps["test"]
    for k, v in s.items():  # every window of a split's episodes, none of the others'
        assert sorted(v) == [(e, i) for e in sorted(eps[k]) for i in range(0, lengths[e] - 16, stride)]
    from learn.data import EpisodeArrays

    class Seen:  # a model that trained on the split's training episodes (its model.json's data block)
        meta = {"data": {"hashes": [f"h{e}" for e in eps["train"]], "split": "episode", "fractions": list(fr)}}

    for e in range(len(lengths)):
        ep = EpisodeArrays(f"e{e}.h5", np.zeros((lengths[e], 1, 2, 2), np.float32), np.zeros(lengths[e], np.float32),
                           ["rho"], f"h{e}")
        if e in eps["train"]:
            with pytest.raises(Exception, match="part of the model's training set"):
                unseen_range(ep, [Seen()])
        else:
            assert unseen_range(ep, [Seen()]) == (0, lengths[e])
