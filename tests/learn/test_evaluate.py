import csv

import numpy as np
import pytest

from learn.config import EvalConfig
from learn.data import EpisodeArrays
from learn.dynamics import DynamicsModel, ModelError
from learn.evaluate import error_figures, evaluate, sequence_starts, unseen_range, write_errors_csv


class Persistence:
    """The simplest model behind the interface: the latent is the frame, the prediction repeats frame 1."""

    name = "persistence"
    history = None  # the evaluation's eval.history
    linear_dynamics, max_radius = False, 0.0

    def __init__(self, channels, grid, hashes=()):
        self.meta = {"channels": channels, "grid": list(grid), "data": {"hashes": list(hashes),
                                                                       "fractions": [0.5, 0.25, 0.25]}}
        self.shape = (len(channels), *grid)

    def encode(self, x):
        return x.reshape(*x.shape[:-3], -1)

    def fit_dynamics(self, c, u, ridge=None, max_radius=None):
        return c[:, 0]

    def input_matrix(self):
        return None

    def rollout(self, dyn, u, steps):
        return dyn[:, None].expand(-1, steps, -1)

    def decode(self, c):
        return c.reshape(*c.shape[:-1], *self.shape)


def _episode(n=40, h="h"):
    rng = np.random.default_rng(1)
    f = (1.0 + 0.1 * rng.standard_normal((n, 2, 4, 6))).astype(np.float32)
    return EpisodeArrays(path="e.h5", frames=f, u=np.zeros(n, np.float32), channels=["rho", "my"],
                         content_hash=h, extent=(-1.0, 1.0, -1.0, 1.0), probe_xy=np.array([[0.0, 0.0]]))


def test_relative_error_matches_a_hand_computation(tmp_path):
    ep = _episode()
    m = Persistence(["rho", "my"], (4, 6))
    assert isinstance(m, DynamicsModel)
    r = evaluate({"first_frame": m}, [ep], EvalConfig(sequences=3, history=2, horizons=(4, 8)))
    starts = [s for _, s in r.starts]
    assert starts == [0, 18, 27] and r.length == 9  # three of the four frame-disjoint tiles 0, 9, 18, 27
    for k, s in enumerate(starts):
        x = ep.frames[s: s + 9].astype(np.float64)
        want = np.abs(x - x[0]).sum(axis=(1, 2, 3)) / np.abs(x).sum(axis=(1, 2, 3))
        np.testing.assert_allclose(r.errors["first_frame"]["rel"][k], want, rtol=1e-5)
        fl = np.abs(x - ep.frames.mean(0)).sum(axis=(1, 2, 3))
        np.testing.assert_allclose(r.errors["first_frame"]["fluct"][k], want * np.abs(x).sum(axis=(1, 2, 3)) / fl,
                                   rtol=1e-5)
    mean = r.errors["first_frame"]["rel"].mean(0)
    s4 = r.summary["first_frame"]["4"]
    assert s4["rel_err_mean"] == pytest.approx(mean[1:5].mean()) and s4["rel_err_max"] == pytest.approx(mean[1:5].max())
    fluct = r.errors["first_frame"]["fluct"].mean(0)  # counted from its last seen frame, the history's 2:
    assert s4["ahead_from"] == r.seen["first_frame"] == 2
    assert s4["ahead_fluct_mean"] == pytest.approx(fluct[3:7].mean())
    assert "ahead_fluct_mean" not in r.summary["first_frame"]["8"]  # steps 3..10 do not fit a sequence of 9
    assert r.summary["mean_field"]["8"]["ahead_fluct_mean"] == pytest.approx(r.summary["mean_field"]["8"]["fluct_err_mean"])

    class FromFirstFrame(Persistence):
        def last_seen(self, history):  # a global model: only the initial state
            return 0

    g = evaluate({"global": FromFirstFrame(["rho", "my"], (4, 6))}, [ep],
                 EvalConfig(sequences=3, history=2, horizons=(4, 8)))
    assert g.seen["global"] == 0 and g.summary["global"]["8"]["ahead_fluct_mean"] == pytest.approx(
        g.summary["global"]["8"]["fluct_err_mean"])
    path = write_errors_csv(r, tmp_path / "errors.csv")
    rows = list(csv.reader(path.open()))
    assert rows[0][:3] == ["t", "error_first_frame_mean", "error_first_frame_std"] and len(rows) == 10
    assert "error_mean_field_mean" in rows[0] and "error_persistence_mean" in rows[0]  # the reference rows
    assert all(p.stat().st_size > 5000 for p in error_figures(r, tmp_path))


def test_training_data_is_used_only_from_its_test_block():
    ep = _episode(h="seen")
    m = Persistence(["rho", "my"], (4, 6), hashes=["seen"])
    assert unseen_range(ep, [m]) == (30, 40)
    assert unseen_range(_episode(h="new"), [m]) == (0, 40)
    assert sequence_starts([(30, 40)], 9, 20) == [(0, 30), (0, 31)]
    with pytest.raises(ModelError, match="simulate a longer test episode"):
        evaluate({"p": m}, [ep], EvalConfig(sequences=2, history=2, horizons=(16,)))


def test_data_of_another_grid_is_refused():
    m = Persistence(["rho", "my"], (8, 6))
    with pytest.raises(ModelError, match="trained on another observation grid"):
        evaluate({"p": m}, [_episode()], EvalConfig(sequences=2, history=2, horizons=(4,)))


def test_sequences_start_with_frame_disjoint_tiles_then_fill_between():
    from learn.evaluate import blocks, n_blocks

    starts = sequence_starts([(0, 100), (10, 60)], 20, 12)
    tiles = [(0, 0), (0, 20), (0, 40), (0, 60), (0, 80), (1, 10), (1, 30)]
    assert set(tiles) <= set(starts) and len(starts) == 12  # every tile is in, then 5 between them
    assert n_blocks(blocks(starts, 20)) == 7 and all(s + 20 <= (100, 60)[e] for e, s in starts)
    assert sequence_starts([(0, 100)], 20, 3) == [(0, 0), (0, 40), (0, 80)]  # fewer than the tiles: spread


def test_block_bootstrap_interval_counts_blocks_not_overlapping_sequences():
    from learn.evaluate import blocks, bootstrap_ci

    starts = [(0, 0), (0, 5), (0, 10), (0, 20), (0, 25), (1, 0)]
    lab = blocks(starts, 10)
    assert lab.tolist() == [0, 0, 1, 2, 2, 3]  # a new block where a sequence shares no frame with the last
    rng = np.random.default_rng(1)
    x = rng.normal(1.0, 0.2, 400)
    lo, hi = bootstrap_ci(x, np.arange(400))  # independent samples: ~ mean +- 1.645 sigma / sqrt(n)
    assert lo < x.mean() < hi and abs((hi - lo) / 2 - 1.645 * 0.2 / 20) < 0.004
    same = np.repeat(x[:40], 10)  # each value 10 times, in 40 blocks: the interval of 40 samples, not 400
    lo4, hi4 = bootstrap_ci(same, np.repeat(np.arange(40), 10))
    assert (hi4 - lo4) > 2.5 * (hi - lo)
    assert bootstrap_ci(np.array([1.0, 3.0]), np.array([0, 0])) == (2.0, 2.0)  # one block: no spread to show
