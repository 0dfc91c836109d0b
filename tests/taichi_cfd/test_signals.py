import math

import numpy as np
import pytest

from taichi_cfd.signals import amplitude, blockage_epsilon, growth_rate, strouhal, williamson_st


def test_strouhal_of_a_sine():
    t = np.arange(0, 80, 0.05)
    assert strouhal(t, 0.3 * np.sin(2 * math.pi * 0.1234 * t + 0.4) + 1.0) == pytest.approx(0.1234, rel=1e-4)


def test_growth_rate_of_a_growing_oscillation():
    t = np.arange(0, 100, 0.1)
    y = 1e-4 * np.exp(0.031 * t) * np.sin(2 * math.pi * 0.12 * t)
    assert growth_rate(t, y) == pytest.approx(0.031, rel=0.01)
    assert growth_rate(t, 1e-4 * np.exp(-0.02 * t) * np.cos(2 * math.pi * 0.12 * t)) == pytest.approx(-0.02, rel=0.01)


def test_amplitude_and_references():
    t = np.linspace(0, 10, 1001)
    assert amplitude(0.2 * np.sin(2 * math.pi * t)) == pytest.approx(0.2, rel=1e-4)
    assert williamson_st(50) == pytest.approx(0.1231, abs=1e-4)  # Williamson 1996
    assert blockage_epsilon(0.0, 1.4) == 0.0
    assert blockage_epsilon(0.1, 1.4) == pytest.approx(math.pi**2 / 1200 + 0.035)
