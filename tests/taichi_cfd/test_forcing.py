import math

import numpy as np
import pytest

from taichi_cfd.config import ConfigError, ForcingConfig
from taichi_cfd.forcing import chirp_frequency, inputs


def test_chirp_frequency_rises_linearly_and_rests():
    c = ForcingConfig(kind="chirp", amplitude=1.0, f_lo=0.05, f_hi=0.25, sweep=60.0, rest=20.0)
    t = np.arange(0, 160, 0.01)
    u = inputs(c, t)
    rest = (np.mod(t, 80) >= 60)
    assert np.all(u[rest] == 0) and np.abs(u[~rest]).max() > 0.99
    # instantaneous frequency from the phase derivative equals f_lo + (f_hi - f_lo) tau / T
    tau = np.mod(t, 80)
    phase = 2 * math.pi * (c.f_lo * tau + (c.f_hi - c.f_lo) * tau**2 / (2 * c.sweep))
    f_num = np.gradient(phase, t) / (2 * math.pi)
    inside = (tau > 1) & (tau < 59)
    np.testing.assert_allclose(f_num[inside], chirp_frequency(t, c)[inside], rtol=1e-3)
    # zero crossings of the first sweep: spacing shrinks as the frequency rises
    z = np.flatnonzero(np.diff(np.signbit(u[t < 60])))
    gaps = np.diff(t[z])
    assert gaps[0] > 2.5 * gaps[-1]  # half periods 1/(2 f): from ~10 down to ~2 D/U


def test_steps_are_piecewise_constant_with_holds_in_range():
    c = ForcingConfig(kind="steps", amplitude=0.8, u_max=1.0, hold_min=2.0, hold_max=5.0, seed=7)
    t = np.arange(0, 400, 0.5)
    u = inputs(c, t)
    change = np.flatnonzero(np.diff(u) != 0) + 1
    holds = np.diff(t[change])
    assert np.all(holds >= 2.0 - 0.5) and np.all(holds <= 5.0 + 0.5)
    assert np.array_equal(u, inputs(c, t))  # same seed, same signal
    assert np.array_equal(u[:100], inputs(c, t[:100]))  # a prefix does not change


def test_file_signal(tmp_path):
    p = tmp_path / "u.csv"
    p.write_text("u\n0.1\n-0.2\n0.3\n5.0\n")
    c = ForcingConfig(kind="file", path=str(p), u_max=1.0)
    np.testing.assert_allclose(inputs(c, np.arange(4) * 0.5), [0.1, -0.2, 0.3, 1.0])
    with pytest.raises(ConfigError, match="has 4 inputs"):
        inputs(c, np.arange(10.0))


def test_bad_forcing_is_refused():
    with pytest.raises(ConfigError, match="exceeds"):
        ForcingConfig(kind="chirp", amplitude=2.0, u_max=1.0)
    with pytest.raises(ConfigError, match="not one of"):
        ForcingConfig(kind="square")
    with pytest.raises(ConfigError, match="not found"):
        ForcingConfig(kind="file", path="/nonexistent.csv")
