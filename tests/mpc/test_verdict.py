"""The verdict on a closed loop reads both ratios; the sweep's best case is the one nearest to suppressing."""

import math

import numpy as np

from mpc.config import CALMED, SUPPRESSED, suppresses, verdict
from mpc.sweep import best_case


def test_suppresses_only_when_the_lift_and_the_wake_are_both_calm():
    assert verdict(0.06, 0.17) == "suppresses" and suppresses(0.06, 0.17)  # the P-law K = 0.8 at Re 60
    assert verdict(0.047, 0.789) == "lift cancelled, wake still sheds"  # the Re 60 MPC: lift only
    assert not suppresses(0.047, 0.789)
    assert verdict(0.29, 0.66) == "does not suppress" == verdict(0.29, 0.1)
    assert verdict(SUPPRESSED, CALMED) == "suppresses"  # the bounds belong to "suppresses"
    assert verdict(math.nan, 0.1) == "does not suppress" and verdict(0.1, math.nan) == "lift cancelled, wake still sheds"


def test_best_case_is_the_smallest_margin_to_suppressing():
    # rows: sensors, columns: gains. Lowest residual alone would pick (0, 2), which triples the lift;
    # the margin max(lift / 0.2, residual / 0.3) picks (1, 1): 0.286 / 0.2 = 1.43 < 0.963 / 0.3 = 3.21
    lift = np.array([[0.92, 1.0, 1.59], [2.7, 0.286, 0.61]])
    res = np.array([[0.93, 0.88, 0.848], [1.09, 0.963, 1.07]])
    assert best_case(res, lift) == (1, 1)
    assert best_case(np.array([[np.nan, 0.2]]), np.array([[0.1, 0.1]])) == (0, 1)  # a case not done never wins
    assert best_case(np.array([[0.25, 0.1]]), np.array([[0.1, 0.1]])) == (0, 1)  # both suppress: the one with more margin


def test_drag_share_against_a_hand_computation():
    from mpc.config import drag_share

    # Re 100 in koop's 7 % blockage: shedding C_D 1.453, base flow 1.219; a controlled mean of 1.2365
    # recovers (1.453 - 1.2365) / (1.453 - 1.219) = 0.2165 / 0.234 = 0.92521... of the attainable reduction
    assert math.isclose(drag_share(1.2365, 1.453, 1.219), 0.2165 / 0.234, rel_tol=1e-12)
    assert drag_share(1.219, 1.453, 1.219) == 1.0 and drag_share(1.453, 1.453, 1.219) == 0.0
    assert drag_share(1.5, 1.453, 1.219) < 0  # more drag than uncontrolled: a negative share
    assert math.isnan(drag_share(1.3, 1.453, None)) and math.isnan(drag_share(1.3, 1.453, math.nan))
    assert math.isnan(drag_share(1.3, 1.3, 1.3))  # nothing attainable


def test_stabilised_needs_a_calm_wake_at_the_base_flow_s_drag():
    from mpc.config import DRAG_SHARE, STABLE

    assert verdict(0.01, 0.02, 0.99) == "stabilised" and suppresses(0.01, 0.02, 0.99)
    assert verdict(0.01, STABLE, DRAG_SHARE) == "stabilised"  # the bounds belong to "stabilised"
    assert verdict(0.01, 0.06, 0.99) == "suppresses"  # calmed at the edge, not stabilised
    assert verdict(0.01, 0.02, 0.90) == "suppresses"  # calm, but the drag not at the base flow's
    assert verdict(0.01, 0.02, None) == "suppresses" == verdict(0.01, 0.02, math.nan)  # no base flow known
    assert verdict(0.3, 0.02, 1.0) == "does not suppress"  # the lift still oscillates
