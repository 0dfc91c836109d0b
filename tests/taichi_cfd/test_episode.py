"""koop sim: episode files, interruption, bit-exact resume, goal states."""

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest

from taichi_cfd.config import ConfigError, load_config
from taichi_cfd.datafile import DataFileError, open_episode
from taichi_cfd.episode import checkpoint_path, run_episode, run_steady


def _cfg(*extra):
    return load_config("configs/tiny.toml", ["sim.snapshots=30", "sim.checkpoint_every=10", "sim.warmup_max=40",
                                             "forcing.kind='chirp'", *extra])


def test_episode_file_round_trip(taichi, tmp_path):
    cfg = _cfg()
    info = run_episode(cfg, tmp_path / "a.h5", progress=False)
    with open_episode(tmp_path / "a.h5") as ep:
        n = cfg.sim.snapshots
        assert ep.snapshots.shape == (n, 4, 32, 64) and ep.snapshots.dtype == np.float32
        assert ep.u.shape == ep.t.shape == ep.cd.shape == ep.cl.shape == (n,)
        assert ep.probes.shape == (n, 3, 2) and ep.residual.shape == (n, 2)
        assert np.isfinite(ep.residual).all() and np.isfinite(ep.snapshots[...]).all()
        np.testing.assert_allclose(np.diff(ep.t), cfg.sim.snapshot_interval)
        assert ep.channels == ["rho", "mx", "my", "energy"] and not ep.truncated
        assert ep.config["flow"]["re"] == 50 and ep.attrs["content_hash"]
        assert np.abs(ep.u).max() <= cfg.forcing.u_max
        assert ep.final_state().shape == (9, 131, 80)
        recorded = json.loads(ep.attrs["summary"])
    assert info.snapshots == 30 and not checkpoint_path(tmp_path / "a.h5").exists()
    # the typed summary is what the file records (all but the file's own size, known after it is closed)
    assert recorded == {k: v for k, v in json.loads(json.dumps(info.to_dict())).items() if k != "file_mb"}
    assert info.file_mb > 0 and info.intervals_run == 30 and info.initial is None and "initial" not in recorded


def test_interrupt_keeps_a_truncated_file_and_resume_equals_uninterrupted(taichi, tmp_path):
    cfg = _cfg()
    run_episode(cfg, tmp_path / "full.h5", progress=False)

    def stop(k):
        if k == 14:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_episode(cfg, tmp_path / "cut.h5", progress=False, on_snapshot=stop)
    with open_episode(tmp_path / "cut.h5") as ep:  # complete file of the snapshots so far
        assert ep.truncated and ep.snapshots.shape[0] == 15
    assert checkpoint_path(tmp_path / "cut.h5").exists()
    run_episode(cfg, tmp_path / "cut.h5", resume=True, progress=False)  # continues from snapshot 10
    with open_episode(tmp_path / "full.h5") as a, open_episode(tmp_path / "cut.h5") as b:
        assert not b.truncated
        assert np.array_equal(a.snapshots[...], b.snapshots[...])
        for name in ("u", "t", "cd", "cl", "probes", "residual"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert np.array_equal(a.final_state(), b.final_state())
        assert a.attrs["content_hash"] == b.attrs["content_hash"]


def test_resume_without_checkpoint_and_bad_files_are_clear_errors(taichi, tmp_path):
    with pytest.raises(DataFileError, match="no checkpoint"):
        run_episode(_cfg(), tmp_path / "x.h5", resume=True, progress=False)
    with pytest.raises(DataFileError, match="no such episode file"):
        open_episode(tmp_path / "missing.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(DataFileError, match="not an HDF5 file"):
        open_episode(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(DataFileError, match="other.h5.*'format'"):
        open_episode(tmp_path / "other.h5")
    run_episode(_cfg("sim.snapshots=3"), tmp_path / "ok.h5", progress=False)
    with h5py.File(tmp_path / "ok.h5", "r+") as f:
        del f["cl"]
    with pytest.raises(DataFileError, match="ok.h5: field 'cl' is missing"):
        open_episode(tmp_path / "ok.h5")


def test_crash_leaves_no_file_at_the_final_path(taichi, tmp_path):
    def crash(k):
        if k == 3:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError):
        run_episode(_cfg(), tmp_path / "c.h5", progress=False, on_snapshot=crash)
    assert not (tmp_path / "c.h5").exists()


def test_initial_state_from_another_episode(taichi, tmp_path):
    run_episode(_cfg("sim.snapshots=4"), tmp_path / "a.h5", progress=False)
    info = run_episode(_cfg("sim.snapshots=4", f"sim.initial='{tmp_path / 'a.h5'}'"), tmp_path / "b.h5", progress=False)
    assert info.warmup_t == 0.0
    with pytest.raises(DataFileError, match="final_state"):
        run_episode(load_config(None, ["sim.snapshots=2", f"sim.initial='{tmp_path / 'a.h5'}'"]), tmp_path / "c.h5",
                    progress=False)


def test_lead_starts_recording_at_a_later_phase_of_the_same_start(taichi, tmp_path):
    # lead = 4 intervals: B's rows are A's from row 5 on (A primes one interval; B primes, leads 4, primes again)
    run_episode(_cfg("sim.snapshots=4"), tmp_path / "a.h5", progress=False)
    start = [f"sim.initial='{tmp_path / 'a.h5'}'", "forcing.kind='none'"]
    run_episode(_cfg("sim.snapshots=12", *start), tmp_path / "full.h5", progress=False)
    info = run_episode(_cfg("sim.snapshots=6", "sim.lead=2.0", *start), tmp_path / "lead.h5", progress=False)
    assert info.lead == 2.0
    with open_episode(tmp_path / "full.h5") as a, open_episode(tmp_path / "lead.h5") as b:
        np.testing.assert_allclose(b.snapshots[...], a.snapshots[5:11], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b.cl, a.cl[5:11], rtol=1e-4, atol=1e-7)
        assert not np.allclose(a.snapshots[0], a.snapshots[5], atol=1e-4)  # the phase did move
    with pytest.raises(ConfigError, match="sim.lead applies"):
        _cfg("sim.lead=2.0")


@pytest.mark.slow  # physics validation (the onset of shedding; the base flow by SFD): -m slow
def test_kicked_wake_below_onset_returns_to_a_steady_state_without_lift(taichi, tmp_path):
    # a symmetric, unkicked start has no lift at any Re (mirror symmetry), so the start is kicked: below
    # the onset the kick's lift (Magnus, C_L ~ 1 while it spins) must decay away; the same kick at Re 50
    # grows into shedding (the SFD test below). Re 35: on the tiny grid (10 cells per D, blockage 1/8) the
    # kicked wake already sheds at Re 45 (lift amplitude 0.06 at t = 600 - measured), the onset is lower.
    cfg = load_config("configs/tiny.toml", ["flow.re=35", "sim.steady_tol=2e-3", "sim.steady_max=400"])
    info = run_steady(cfg, tmp_path / "steady.h5", kick=True, progress=False)
    assert info.converged
    assert abs(info.cl) < 1e-3 and info.lift_amplitude_last < 1e-4 and info.asymmetry < 1e-3
    with open_episode(tmp_path / "steady.h5") as ep:
        assert ep.attrs["kind"] == "steady" and ep.snapshots.shape[0] == 1
    # a steady state starts an episode (a campaign's near-steady start): no lift at first
    run_episode(_cfg("sim.snapshots=4", "forcing.kind='none'", f"sim.initial='{tmp_path / 'steady.h5'}'"),
                tmp_path / "from_steady.h5", progress=False)
    with open_episode(tmp_path / "from_steady.h5") as ep:
        assert np.abs(ep.cl).max() < 1e-3 and ep.snapshots.shape[0] == 4


@pytest.mark.slow  # physics validation (the onset of shedding; the base flow by SFD): -m slow
def test_sfd_base_flow_at_re50_is_steady_while_plain_run_sheds(taichi, tmp_path):
    cfg = load_config("configs/tiny.toml", ["flow.re=50", "sim.steady_tol=2e-3", "sim.steady_max=400"])
    base = run_steady(cfg, tmp_path / "base.h5", sfd=True, progress=False)
    assert base.converged and base.asymmetry < 1e-3 and abs(base.cl) < 1e-3
    shorter = replace(cfg, sim=replace(cfg.sim, steady_max=150.0))  # long enough for the shedding to develop
    plain = run_steady(shorter, tmp_path / "plain.h5", sfd=False, kick=True, progress=False)  # same kick, no SFD
    assert not plain.converged and plain.lift_amplitude_last > 0.02


def test_ctrl_c_inside_a_row_write_is_held_until_the_row_is_complete():
    import os
    import signal

    from taichi_cfd.episode import deferred_interrupt

    before = signal.getsignal(signal.SIGINT)  # SIG_IGN under nohup / CI, Python's handler in a terminal
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        steps = []
        with pytest.raises(KeyboardInterrupt):
            with deferred_interrupt():
                os.kill(os.getpid(), signal.SIGINT)  # delivered at once, held by the block
                steps.append("rest of the row")
        assert steps == ["rest of the row"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a process that ignores Ctrl-C keeps ignoring it
        with deferred_interrupt():
            os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


class _BlowUp:
    """A policy that applies a non-finite input once: the flow turns NaN between two periodic checks."""

    columns, substeps = (), 1

    def __init__(self, at: int):
        self.at = at

    def act(self, obs):
        return (float("nan") if obs.k == self.at else 0.0), {}

    def state(self):
        return {}

    def set_state(self, state):
        pass

    def describe(self):
        return {"kind": "blow-up", "at": self.at}


@pytest.mark.parametrize("at", [3, 29])  # mid-episode, and after the last row (only the final state sees it)
def test_divergence_between_periodic_checks_leaves_no_nan_file(taichi, tmp_path, at):
    from taichi_cfd.solver import SimulationDiverged

    cfg = _cfg("solver.check_every=1000")  # the periodic check would never run
    out = tmp_path / "d.h5"
    with pytest.raises(SimulationDiverged, match=r"diverged at step \d+"):
        run_episode(cfg, out, progress=False, policy=_BlowUp(at))
    assert list(tmp_path.iterdir()) == []  # no file, no partial file, no checkpoint


def test_atomic_path_keeps_the_old_file_when_a_write_fails(tmp_path):
    from taichi_cfd.datafile import atomic_path, write_text_atomic

    p = write_text_atomic(tmp_path / "a.csv", "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            assert tmp.suffix == ".csv" and tmp.parent == p.parent  # same folder: the rename is atomic
            tmp.write_text("half a new fi")
            raise RuntimeError("disk full")
    assert p.read_text() == "old\n" and sorted(x.name for x in tmp_path.iterdir()) == ["a.csv"]
    with atomic_path(p) as tmp:
        tmp.write_text("new\n")
    assert p.read_text() == "new\n" and sorted(x.name for x in tmp_path.iterdir()) == ["a.csv"]


def test_solvers_one_after_another_share_their_flow_s_kernels_and_run_as_new_ones(taichi, tmp_path):
    """Solvers of one flow made one after another in a process share its ``Kernels`` and take a buffer
    set a finished solver gave back (taichi_cfd/kernels.py); whatever ran on it before (SFD, another
    state), a run gives the file a fresh Taichi runtime gives, bit for bit."""
    from taichi_cfd.kernels import kernels_for
    from taichi_cfd.runtime import init_taichi
    from taichi_cfd.solver import Solver

    cfg = _cfg("sim.snapshots=12")
    run_episode(cfg, tmp_path / "first.h5", progress=False)
    k = kernels_for(cfg)
    pool = {id(b) for b in k._free}
    assert pool  # the run's solver gave its buffers back
    short = replace(cfg, sim=replace(cfg.sim, steady_max=10.0))  # SFD for 10 D/U: enough to leave another state
    run_steady(short, tmp_path / "sfd.h5", sfd=True, progress=False)  # leaves SFD on, another state
    run_episode(cfg, tmp_path / "again.h5", progress=False)
    # the first run's buffers are back in the pool; a solver still alive when the next one starts (released
    # only when collected, weakref.finalize) makes the pool a second set - seen in two fresh-clone CI runs
    assert kernels_for(cfg) is k and pool <= {id(b) for b in k._free}
    with open_episode(tmp_path / "first.h5") as a, open_episode(tmp_path / "again.h5") as b:
        assert np.array_equal(a.snapshots[...], b.snapshots[...]) and np.array_equal(a.final_state(), b.final_state())
        assert a.attrs["content_hash"] == b.attrs["content_hash"]
    one, two = Solver(cfg), Solver(cfg)  # two at once: two buffer sets
    assert one.buffers is not two.buffers and one.kernels is two.kernels is k
    del one, two
    init_taichi("cpu", threads=2, precision="fp32")  # frees every field: no stale buffer is handed out
    run_episode(cfg, tmp_path / "fresh.h5", progress=False)
    assert kernels_for(cfg) is not k
    with open_episode(tmp_path / "first.h5") as a, open_episode(tmp_path / "fresh.h5") as b:
        assert a.attrs["content_hash"] == b.attrs["content_hash"]


def test_pressure_probes_and_noise_are_recorded_beside_the_clean_probes_and_resume_bit_for_bit(taichi, tmp_path):
    from taichi_cfd.observation import snr

    cfg = _cfg("sim.snapshots=20", "observation.pressure=[0, 90, 180]", "observation.noise_snr=20",
               "observation.noise_seed=4")
    run_episode(cfg, tmp_path / "full.h5", progress=False)

    def stop(k):
        if k == 12:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_episode(cfg, tmp_path / "cut.h5", progress=False, on_snapshot=stop)
    run_episode(cfg, tmp_path / "cut.h5", resume=True, progress=False)
    with open_episode(tmp_path / "full.h5") as a, open_episode(tmp_path / "cut.h5") as b:
        assert a.pressure.shape == (20, 3) and a.pressure_noisy.shape == (20, 3) and a.probes_noisy.shape == (20, 3, 2)
        np.testing.assert_array_equal(a.pressure_angle, [0, 90, 180])
        assert a.pressure_xy.shape == (3, 2)
        cp_rear, _, cp_front = a.pressure.mean(0)
        # the front stagnation point (~1.1-1.3 at Re 50; p_inf is the outlet's, 12.5 % blockage) and the base suction
        assert 0.8 < cp_front < 1.6 and cp_rear < 0
        noise = np.concatenate([(a.probes_noisy - a.probes).reshape(-1), (a.pressure_noisy - a.pressure).reshape(-1)])
        assert 0.7 < 1 / (20 * noise.std()) < 1.3  # sigma = 1 / SNR (120 samples)
        assert np.isfinite(snr(a.probes, a.probes_noisy)).all()
        for name in ("probes", "pressure", "probes_noisy", "pressure_noisy", "cl"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name  # the noise is keyed, not a stream
        assert a.attrs["content_hash"] == b.attrs["content_hash"]
    other = replace(cfg, observation=replace(cfg.observation, noise_seed=5))
    run_episode(other, tmp_path / "other.h5", progress=False)
    with open_episode(tmp_path / "full.h5") as a, open_episode(tmp_path / "other.h5") as c:
        assert np.array_equal(a.probes, c.probes) and np.array_equal(a.pressure, c.pressure)  # the same flow
        assert not np.array_equal(a.probes_noisy, c.probes_noisy)


def test_a_default_episode_has_no_sensor_datasets(taichi, tmp_path):
    run_episode(_cfg("sim.snapshots=2"), tmp_path / "a.h5", progress=False)
    with open_episode(tmp_path / "a.h5") as ep:
        assert ep.pressure is None and ep.probes_noisy is None and ep.pressure_noisy is None
        assert not {"pressure", "pressure_angle", "pressure_xy", "probes_noisy", "pressure_noisy"} & set(ep.file)
        assert "pressure" not in json.loads(ep.attrs["config"])["observation"]
