"""The progress bar's rate: none at the first update (its interval paid the JIT compile), then the
rate since that update, whatever step count the solver started from."""

from taichi_cfd.episode import KICK, kick_input
from taichi_cfd.config import SimConfig
from taichi_cfd.progress import RunProgress


def test_rate_is_a_dash_at_the_first_update_then_counts_from_it():
    with RunProgress("x", 10.0, cells=1000, steps_per_tc=100, enabled=False) as p:
        assert p._rate(50.0, 5000).startswith("- steps/s")  # 5000 steps of a warm-up, 50 s with the compile
        assert p._rate(52.0, 5200) == "100 steps/s    0.1 MLUPS"  # 200 steps in 2 s, 1000 cells
        p.update(3.0, 5400)
        assert "MLUPS" in p._p.tasks[0].fields["rate"] and not p._p.tasks[0].fields["rate"].startswith("-")


def test_the_warm_up_kick_holds_over_its_window_only():
    sim = SimConfig(kick=0.7)
    assert KICK == (5.0, 7.0)
    assert [kick_input(sim, t) for t in (4.99, 5.0, 6.99, 7.0)] == [0.0, 0.7, 0.7, 0.0]
