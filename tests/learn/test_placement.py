"""Sensor placement by QR pivoting on POD modes (learn/placement.py): known answers."""

import json

import numpy as np
import pytest

from learn.placement import grid_points, qr_placement, qr_sensors
from taichi_cfd.datafile import EpisodeWriter

H, W = 21, 41
EXTENT = (-2.0, 8.0, -2.5, 2.5)  # grid spacing 0.25 D both ways
# the peaks of the modes, (row i, column j): (x, y) = (-2 + 0.25 j, -2.5 + 0.25 i), all outside the cylinder
PEAKS = [(10, 16), (4, 24), (16, 30), (7, 36)]


def modes() -> np.ndarray:
    """(r, H, W) separable modes of disjoint 3 x 3 support: b(i) b(j) with b = (0.4 + 0.1 k, 1, 0.3), so each
    peaks (value 1) at its known point and the normalised peaks differ (no ties)."""
    out = np.zeros((len(PEAKS), H, W))
    for k, (i, j) in enumerate(PEAKS):
        b = np.array([0.4 + 0.1 * k, 1.0, 0.3])
        out[k, i - 1:i + 2, j - 1:j + 2] = np.outer(b, b)
    return out


def low_rank_frames(n=60, seed=0):
    rng = np.random.default_rng(seed)
    mean = rng.standard_normal((H, W))  # a mean field outside the span: centring must remove it
    a = rng.standard_normal((n, len(PEAKS))) * np.array([3.0, 2.0, 1.5, 1.0])
    return mean, np.einsum("nk,khw->nhw", a, modes()) + mean


def peak_points():
    xy = grid_points((H, W), EXTENT)
    return xy[[i * W + j for i, j in PEAKS]]


def as_set(points):
    return {tuple(np.round(p, 9)) for p in points}


def test_qr_picks_exactly_the_peaks_of_the_modes_and_reconstructs_their_span():
    mean, frames = low_rank_frames()
    pl = qr_placement(frames, r=4, extent=EXTENT)
    assert pl.points.shape == (4, 2) and as_set(pl.points) == as_set(peak_points())
    assert pl.singular[4] < 1e-10 * pl.singular[0]  # the data are rank 4 after centring
    new = mean + np.einsum("k,khw->hw", np.array([0.7, -1.3, 2.2, 0.4]), modes())  # not a training frame
    rec = pl.reconstruct(new.reshape(-1)[pl.index])
    assert np.abs(rec - new).max() < 1e-10 * np.abs(new).max()
    # several fields at once, (K, p) -> (K, H, W)
    assert pl.reconstruct(frames.reshape(len(frames), -1)[:5][:, pl.index]).shape == (5, H, W)
    np.testing.assert_array_equal(qr_sensors(frames, 4, extent=EXTENT), pl.points)


def test_more_sensors_than_modes_keep_the_peaks_first_and_stay_exact():
    mean, frames = low_rank_frames()
    pl = qr_placement(frames, r=4, count=7, extent=EXTENT)
    assert len(set(pl.index.tolist())) == 7 and as_set(pl.points[:4]) == as_set(peak_points())
    new = mean + np.einsum("k,khw->hw", np.array([-0.2, 0.9, 1.1, -2.0]), modes())
    assert np.abs(pl.reconstruct(new.reshape(-1)[pl.index]) - new).max() < 1e-10 * np.abs(new).max()


def test_points_inside_the_cylinder_are_never_picked():
    xy = grid_points((H, W), EXTENT)
    rng = np.random.default_rng(1)
    r2 = (xy ** 2).sum(1).reshape(H, W)
    bump = np.exp(-r2 / 0.3)  # strongest at the centre, inside the cylinder
    frames = rng.standard_normal((40, 1, 1)) * bump + 0.1 * rng.standard_normal((40, H, W))
    pts = qr_sensors(frames, 3, count=5, extent=EXTENT)
    assert pts.shape == (5, 2) and (np.hypot(pts[:, 0], pts[:, 1]) > 0.5).all()


def test_from_an_episode_file_with_the_v_velocity_from_my_over_rho(tmp_path):
    mean, v = low_rank_frames(n=30)
    rho = 1.0 + 0.01 * np.random.default_rng(2).standard_normal(v.shape)
    snaps = np.stack([rho, rho, rho * v, rho], axis=1).astype(np.float32)  # rho, mx, my, energy
    w = EpisodeWriter(tmp_path / "e.h5", ("rho", "mx", "my", "energy"), (H, W), np.array([[2.0, 0.0]]),
                      {"config": json.dumps({}), "grid_extent": list(EXTENT)})
    for k, s in enumerate(snaps):
        w.append(s, 0.0, 0.5 * k, 1.0, 0.0, np.zeros((1, 2)), np.zeros(2))
    w.close(truncated=False)
    pts = qr_sensors([tmp_path / "e.h5"], 4, channel="v")  # v = my / rho: the low-rank field to float32 round-off
    assert as_set(pts) == as_set(peak_points())
    assert as_set(qr_sensors(tmp_path / "e.h5", 4, channel="my")) == as_set(peak_points())


def test_bad_requests_are_refused():
    _, frames = low_rank_frames(n=10)
    with pytest.raises(ValueError, match="extent"):
        qr_sensors(frames, 2)
    with pytest.raises(ValueError, match="r = 50"):
        qr_sensors(frames, 50, extent=EXTENT)
    with pytest.raises(ValueError, match="channel 'p'"):
        qr_sensors(frames[:, None].repeat(4, 1), 2, channel="p", extent=EXTENT)
