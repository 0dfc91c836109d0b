"""Each campaign signal's statistics on known seeds: band, amplitude, holds, gains, clipping."""

import numpy as np
import pytest

from taichi_cfd.config import ForcingConfig
from taichi_cfd.forcing import inputs
from taichi_cfd.policy import FeedbackPolicy, Observation

DT = 0.5  # the snapshot interval, D/U
T = np.arange(0, 4000, DT)


@pytest.mark.parametrize("seed", [1, 4, 11])
def test_multisine_power_lies_in_its_band_and_its_peak_is_the_amplitude(seed):
    c = ForcingConfig(kind="multisine", amplitude=0.6, u_max=1.0, f_lo=0.06, f_hi=0.22, tones=12, seed=seed)
    u = inputs(c, T)
    assert np.max(np.abs(u)) == pytest.approx(0.6, rel=1e-12)  # the peak over the episode is the amplitude
    assert abs(u.mean()) < 0.01
    f = np.fft.rfftfreq(len(u), DT)
    power = np.abs(np.fft.rfft(u)) ** 2
    band = (f >= 0.06 - 2 / T[-1]) & (f <= 0.22 + 2 / T[-1])
    assert power[band].sum() / power.sum() > 0.99
    # the 12 tones, evenly spaced: the strongest 12 spectral lines are at them
    lines = np.sort(f[np.argsort(power)[-12:]])
    np.testing.assert_allclose(lines, np.linspace(0.06, 0.22, 12), atol=1.5 / T[-1])
    other = inputs(ForcingConfig(kind="multisine", amplitude=0.6, u_max=1.0, f_lo=0.06, f_hi=0.22, seed=seed + 1), T)
    assert np.corrcoef(u, other)[0, 1] < 0.5  # another seed, other phases


def test_steps_levels_are_uniform_in_the_amplitude_and_holds_uniform_in_range():
    c = ForcingConfig(kind="steps", amplitude=0.6, u_max=1.0, hold_min=2.0, hold_max=10.0, seed=11)
    u = inputs(c, T)
    change = np.flatnonzero(np.diff(u) != 0) + 1
    levels = u[np.r_[0, change]]
    holds = np.diff(T[change])
    assert len(levels) > 500
    assert levels.min() > -0.6 and levels.max() < 0.6 and levels.min() < -0.58 and levels.max() > 0.58
    # uniform on [-A, A]: mean 0, std A / sqrt 3 (within ~4 standard errors)
    assert abs(levels.mean()) < 4 * 0.6 / np.sqrt(3 * len(levels))
    assert levels.std() == pytest.approx(0.6 / np.sqrt(3), rel=0.08)
    assert holds.min() >= 2.0 - DT and holds.max() <= 10.0 + DT
    assert holds.mean() == pytest.approx(6.0, rel=0.08)


@pytest.mark.parametrize("kind", ["constant", "chirp", "steps", "multisine"])
def test_every_signal_reaches_its_amplitude_and_never_exceeds_it(kind):
    # amplitude <= u_max is enforced by the config, so the clip never acts on these: the test is that
    # the amplitude means what it says (a scaling bug shows up as a peak away from it)
    c = ForcingConfig(kind=kind, amplitude=0.8, u_max=1.2, seed=3)
    peak = np.abs(inputs(c, T)).max()
    assert 0.75 <= peak <= 0.8 + 1e-12


def _obs(k: int, v: float) -> Observation:
    return Observation(k=k, t=k * DT, snapshot=None, probes=np.array([[1.0, v], [1.0, 2 * v], [1.0, -v]]),
                       cd=1.5, cl=0.0, residual=None)


def test_feedback_draws_gains_in_range_switches_off_and_clips_at_u_max():
    c = ForcingConfig(kind="feedback", gain_lo=-1.3, gain_hi=1.3, hold_min=15.0, hold_max=50.0, dither=0.05,
                      u_max=0.8, seed=21)
    p = FeedbackPolicy(c, T, probes=3)
    seg = np.r_[0, np.flatnonzero(np.diff(p.gain) != 0) + 1]
    gains = p.gain[seg]
    on = gains != 0
    assert len(gains) > 100
    assert np.all(np.abs(gains) <= 1.3) and gains[on].min() < -1.1 and gains[on].max() > 1.1
    assert on.mean() == pytest.approx(0.7, abs=0.1)  # 70 % of the segments are on
    assert set(np.unique(p.index)) == {0, 1, 2}
    assert np.abs(p.dither).max() <= 0.05 and np.abs(p.dither).max() > 0.049
    k_on = int(np.flatnonzero(p.gain != 0)[0])
    g, i, d = p.gain[k_on], int(p.index[k_on]), p.dither[k_on]
    scale = [1.0, 2.0, -1.0][i]
    # small v: the law itself, u = K v_probe + dither, unclipped
    u, cols = p.act(_obs(k_on, 0.1))
    assert u == pytest.approx(g * scale * 0.1 + d, abs=1e-12) and cols["gain"] == g
    # large v: clipped exactly at +-u_max, with the law's sign
    u, _ = p.act(_obs(k_on, 50.0))
    assert u == pytest.approx(np.sign(g * scale) * 0.8, abs=1e-12)
    k_off = int(np.flatnonzero(p.gain == 0)[0])
    assert p.act(_obs(k_off, 50.0))[0] == pytest.approx(p.dither[k_off], abs=1e-12)  # off: the dither alone
    # the same seed draws the same law (a resumed episode sees it)
    q = FeedbackPolicy(c, T, probes=3)
    assert np.array_equal(p.gain, q.gain) and np.array_equal(p.dither, q.dither)
