"""``koop sim``: episodes of snapshots, and the goal states (steady flow, SFD base flow).

An episode: warm up from a uniform stream (with a brief antisymmetric kick) until the
shedding is developed, or start from another episode's final state; then record a
snapshot every ``snapshot_interval`` with the input held over each interval. The solver
state is checkpointed every ``checkpoint_every`` snapshots; ``resume=True`` continues
bit for bit. Ctrl-C closes the file with the snapshots so far, marked truncated.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
from collections import deque
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
from filelock import FileLock, Timeout

from taichi_cfd.config import Config
from taichi_cfd.datafile import DataFileError, EpisodeWriter, atomic_path, open_episode, partial_path
from taichi_cfd.errors import config_arg, path_arg
from taichi_cfd.policy import Observation, Policy, policy_for
from taichi_cfd.observation import Observer
from taichi_cfd.progress import RunProgress
from taichi_cfd.records import set_fields
from taichi_cfd.resources import check_disk, check_memory, check_output_file
from taichi_cfd.signals import amplitude, peaks, strouhal
from taichi_cfd.solver import SimulationDiverged, Solver


def load_checkpoint(path: Path):
    """A run checkpoint (.ckpt.npz); a damaged, empty or foreign file says so and what to do."""
    try:
        c = np.load(path, allow_pickle=False)
        _ = c.files
        for key in ("config", "policy", "rows", "warm", "f", "it", "u"):
            c[key]
        return c
    except Exception as e:  # zero bytes, garbage, a truncated zip, missing keys
        raise DataFileError(f"{path}: damaged or not a koop checkpoint ({type(e).__name__}); delete it and "
                            "run again without --resume (the episode starts afresh)") from None


def checkpoint_path(path: Path) -> Path:
    return path.with_name(path.name + ".ckpt.npz")


def _save_npz_atomic(path: Path, **arrays) -> None:
    with atomic_path(path) as tmp:  # path ends in .npz, so does tmp: np.savez adds nothing
        np.savez(tmp, **arrays)


@contextmanager
def deferred_interrupt():
    """Hold Ctrl-C until the block ends (then raise it), so that a snapshot row or a
    checkpoint is written whole. Only where Ctrl-C raises KeyboardInterrupt (Python's default
    handler, in the main thread); a process that ignores SIGINT keeps ignoring it."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *_: caught.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


@dataclass(frozen=True)
class EpisodeSummary:
    """What ``run_episode`` recorded (``to_dict()``: the JSON of the file's ``summary`` attribute and
    of the CLI's ``--json``). The timings are None in the summary of an interrupted file."""

    path: str
    snapshots: int
    st: float  # Strouhal number of the recorded C_L (NaN: fewer than 3 rows)
    cd_mean: float
    cl_amplitude: float
    residual_last: list[float]  # (x, y) momentum residual of the last row
    t_recorded: float  # D/U recorded: snapshots x sim.snapshot_interval
    u_min: float
    u_max: float
    warmup_t: float  # D/U of warm-up (0: started from a file)
    developed: bool
    warmup_cl_amplitude: float
    initial: str | None = None  # the start file (None: warmed up from a uniform stream)
    lead: float | None = None  # D/U of unforced flow after the start file's final state
    wall_s: float | None = None
    solver_s: float | None = None  # advancing the flow only (this process's intervals)
    intervals_run: int | None = None  # recorded by this process (fewer than snapshots after a resume)
    mlups: float | None = None
    file_mb: float | None = None

    def to_dict(self) -> dict:
        return set_fields(self)


@dataclass(frozen=True)
class SteadySummary:
    """What ``run_steady`` found (``to_dict()``: the JSON of the file's ``summary`` attribute)."""

    path: str
    kind: str  # "steady" or "base_flow" (SFD)
    converged: bool  # both residuals below sim.steady_tol before sim.steady_max
    t: float
    residual_last: list[float]
    residual_min: float
    cd: float
    cl: float
    asymmetry: float  # max |u(y) - u(-y)|, |v(y) + v(-y)| / U of the final field
    lift_amplitude_last: float
    snapshots: int = 1
    wall_s: float | None = None
    file_mb: float | None = None

    def to_dict(self) -> dict:
        return set_fields(self)


KICK = (5.0, 7.0)  # D/U: the window [5, 7) in which a warm-up holds u = sim.kick (breaks the mirror symmetry)


def kick_input(sim, t: float) -> float:
    """The warm-up's input at time ``t`` (D/U): ``sim.kick`` inside ``KICK``, else 0."""
    return sim.kick if KICK[0] <= t < KICK[1] else 0.0


def warm_up(s: Solver, cfg: Config, progress: bool = True) -> dict:
    """Run until the lift peaks settle (developed shedding) or ``warmup_max``; says which."""
    sim = cfg.sim
    t_hist, cl_hist = [], []
    n = s.units.steps(0.1)
    developed = False
    with RunProgress("warm-up", sim.warmup_max, s.geometry.cells, s.units.steps_per_tc, progress) as p:
        while s.t < sim.warmup_max - 1e-9:
            s.set_input(kick_input(sim, s.t))
            s.step(n)
            t_hist.append(s.t)
            cl_hist.append(s.forces()[1])
            p.update(s.t, s.it, note=f"C_L = {cl_hist[-1]:+.3f}")
            if s.t >= sim.warmup_min and len(cl_hist) % 20 == 0:
                tp, yp = peaks(np.array(t_hist[-600:]), np.array(cl_hist[-600:]))
                yp = yp[tp > 8.0]
                if len(yp) >= 4 and np.ptp(yp[-4:]) <= sim.developed_tol * np.mean(yp[-4:]) and yp[-1] > 1e-3:
                    developed = True
                    break
    s.set_input(0.0)
    amp = amplitude(np.array(cl_hist[-100:])) if cl_hist else math.nan
    return {"warmup_t": s.t, "developed": developed, "warmup_cl_amplitude": amp}


class FlowRunner:
    """The solver seen from a controller: ``observe()`` and ``step(u)`` per snapshot interval.

    Times are D/U from the start of recording (``t0``). Used by ``run_episode`` (files) and
    by the Gymnasium environment (no files), so both step the flow the same way.
    """

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.solver = Solver(cfg)  # its kernels built once per flow and process (taichi_cfd/kernels.py)
        self.observer = Observer(self.solver.geometry, cfg.observation, self.solver.units)
        self.interval_steps = self.solver.units.steps(cfg.sim.snapshot_interval)
        self.t0 = 0.0
        self.step_s = 0.0  # wall time spent advancing the flow in ``step``
        self.noise_key = 0  # measurement noise of an observation: f(noise_seed, stream, noise_key, solver step)

    @property
    def t(self) -> float:
        return self.solver.t - self.t0

    def start(self, state: np.ndarray | None) -> None:
        """Populations ``state`` (or the current flow), then one interval that primes the residual."""
        s = self.solver
        if state is not None:
            if state.shape != (9, s.nx, s.ny):
                raise DataFileError(f"a start state for a {state.shape[1]} x {state.shape[2]} grid; this config "
                                    f"has {s.nx} x {s.ny}")
            s.set_state({"f": state, "it": 0, "u": 0.0})
        self.observer.residual(-self.interval_steps / s.units.steps_per_tc, *s.fields())
        s.step(self.interval_steps)
        self.t0 = s.t

    def observe(self, k: int, full: bool = True) -> Observation:
        """Observation at the current time; ``full`` False: probes and forces only (no residual)."""
        rho, ux, uy = self.solver.fields()
        cd, cl, _ = self.solver.forces()
        if not (np.isfinite(ux).all() and np.isfinite(uy).all() and math.isfinite(cd) and math.isfinite(cl)):
            self.solver.check()  # names the step and the cause; never a NaN row in a file
            raise SimulationDiverged(f"simulation diverged at step {self.solver.it}: non-finite forces")
        obs = self.observer
        probes = obs.probes(ux, uy)
        pressure = obs.pressure(rho) if obs.has_pressure else None
        sensors = {"pressure": pressure}
        if obs.noise.active:  # the controller sees clean + noise; the clean values go beside them
            key = (self.noise_key, self.solver.it)
            sensors = {"pressure": None if pressure is None else obs.noise(pressure, 1, *key),
                       "probes_clean": probes, "pressure_clean": pressure}
            probes = obs.noise(probes, 0, *key)
        if not full:
            return Observation(k, self.t, None, probes, cd, cl, None, **sensors)
        return Observation(k, self.t, obs.snapshot(rho, ux, uy), probes, cd, cl,
                           obs.residual(self.t, rho, ux, uy), **sensors)

    def step(self, u: float, policy: Policy | None = None, k: int = 0) -> None:
        """Hold u over one interval; a policy with ``substeps`` > 1 re-acts inside it."""
        s = self.solver
        t0 = time.perf_counter()
        s.set_input(u)
        n = policy.substeps if policy is not None else 1
        if n <= 1:
            s.step(self.interval_steps)
        else:
            edges = np.linspace(0, self.interval_steps, n + 1).round().astype(int)
            for a, b in zip(edges[:-1], edges[1:]):
                if a > 0:
                    s.set_input(policy.act(self.observe(k, full=False))[0])
                s.step(int(b - a))
        self.step_s += time.perf_counter() - t0

    def state(self) -> dict:
        pt, pmx, pmy = self.observer.residual_state()
        return {**self.solver.get_state(), "t_rec0": self.t0, "prev_t": pt, "prev_mx": pmx, "prev_my": pmy}

    def set_state(self, c) -> None:
        self.solver.set_state({"f": c["f"], "it": int(c["it"]), "u": float(c["u"]), "force": c["force"]})
        self.t0 = float(c["t_rec0"])
        self.observer.set_residual_state(c["prev_t"], c["prev_mx"], c["prev_my"])


def run_episode(cfg: Config, out: str | Path, resume: bool = False, progress: bool = True,
                on_snapshot: Callable[[int], None] | None = None, policy: Policy | None = None,
                label: str = "recording") -> EpisodeSummary:
    """Record one episode to ``out`` (HDF5); returns the run summary.

    ``policy`` chooses the input after each snapshot (default: the config's forcing signal,
    open loop); its ``columns`` are stored per row under ``control/``. ``on_snapshot(k)`` is
    called after row k is written and checkpointed (a ``SnapshotHook``, the last ``RowCallback``;
    tests interrupt through it).
    """
    config_arg(cfg, Config, "simulate: cfg")
    out = check_output_file(path_arg(out, "simulate: out", "an episode file path (.h5)"))
    sim, o = cfg.sim, cfg.observation
    check_memory(cfg)
    check_disk(cfg, sim.snapshots, out)
    times = np.arange(sim.snapshots) * sim.snapshot_interval
    policy = policy or policy_for(cfg.forcing, times, len(o.probes))  # a bad forcing file is refused here
    ckpt = checkpoint_path(out)
    if resume and not ckpt.is_file():
        raise DataFileError(f"{ckpt}: no checkpoint to resume from; start the run without --resume")
    resumed = load_checkpoint(ckpt) if resume else None
    if sim.initial:
        with open_episode(sim.initial):  # refused now, not after the solver is built
            pass
    t_start = time.perf_counter()
    return _record(cfg, out, FlowRunner(cfg), policy, resumed, t_start, progress, on_snapshot, label)


@dataclass(frozen=True)
class Row:
    """What the recording loop hands its callbacks after row ``k`` is written and the flow is stepped
    over its interval: the observation, the input u and the controller's columns (``info``), and
    the writer, runner and policy of the episode."""

    k: int
    ob: Observation
    u: float
    info: dict
    writer: EpisodeWriter
    run: FlowRunner
    policy: Policy


class RowCallback(Protocol):
    """A callback of the recording loop (as lettuce's reporters, HydroGym's callbacks): ``after_row``
    is called after every recorded row, in the order the callbacks are listed."""

    def after_row(self, row: Row) -> None: ...


class Checkpointer:
    """The episode's checkpoint (``out.h5.ckpt.npz``), a callback of the recording loop: after
    every ``sim.checkpoint_every`` rows (but the last) the writer is flushed, then the runner's
    and the policy's state, the row count and the warm-up record are saved atomically, with the
    config and controller they belong to - a resume with other ones is refused."""

    def __init__(self, out: Path, cfg: Config, policy_json: str, warm: dict | None = None):
        self.path, self.cfg, self.policy_json, self.warm = checkpoint_path(out), cfg, policy_json, warm
        self.every, self.total = cfg.sim.checkpoint_every, cfg.sim.snapshots

    def check(self, checkpoint) -> None:
        """Refuse a checkpoint (the loaded npz) written with another config or controller."""
        if str(checkpoint["config"]) != self.cfg.to_json() or str(checkpoint["policy"]) != self.policy_json:
            raise DataFileError(f"{self.path}: the checkpoint was written with another config or controller; "
                                "resume with the same one")

    def after_row(self, row: Row) -> None:
        k = row.k
        if (k + 1) % self.every == 0 and k + 1 < self.total:
            with deferred_interrupt():
                row.writer.flush()
                extra = {f"policy_{n}": v for n, v in row.policy.state().items()}
                _save_npz_atomic(self.path, **row.run.state(), rows=k + 1, warm=json.dumps(self.warm),
                                 config=self.cfg.to_json(), policy=self.policy_json, **extra)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


class ProgressNote:
    """The recording loop's progress line, a callback: the bar at the end of the row's interval with
    u, the residual, the lift amplitude over the last 16 rows (about one shedding period) and, for
    MPC, the QP time."""

    def __init__(self, rows: int, bar: RunProgress, interval: float):
        self.rows, self.recent_cl = rows, deque(maxlen=16)
        self.bar, self.interval = bar, interval

    def line(self, k: int, ob: Observation, u: float, info: dict) -> str:
        self.recent_cl.append(ob.cl)
        note = f"u = {u:+.2f}  residual {np.hypot(*ob.residual):.3g}  C_L amp {amplitude(list(self.recent_cl)):.3g}"
        if "qp_ms" in info:
            note += f"  QP {info['qp_ms']:.2f} ms"
        return f"{k + 1}/{self.rows}  {note}"

    def after_row(self, row: Row) -> None:
        self.bar.update(row.ob.t + self.interval, row.run.solver.it, note=self.line(row.k, row.ob, row.u, row.info))


class SnapshotHook:
    """``run_episode(on_snapshot=fn)`` as a callback: ``fn(k)`` after row k (tests interrupt through it)."""

    def __init__(self, fn: Callable[[int], None]):
        self.fn = fn

    def after_row(self, row: Row) -> None:
        self.fn(row.k)


def _begin(cfg: Config, run: "FlowRunner", progress: bool) -> dict:
    """A fresh episode's start: the start file's final state (run on for ``sim.lead`` D/U), or the
    warm-up; returns the warm-up record every summary carries."""
    sim, s = cfg.sim, run.solver
    if not sim.initial:
        warm = warm_up(s, cfg, progress)
        run.start(None)  # one more interval primes the residual, so that row 0 has a finite one
        return warm
    with open_episode(sim.initial) as src:
        state = src.final_state()
    try:
        run.start(state)
    except DataFileError as e:
        raise DataFileError(f"{sim.initial}: field 'final_state': {e}") from None
    if sim.lead > 0:  # unforced flow for `lead` D/U: another phase from the same start file
        s.step(s.units.steps(sim.lead))
        run.start(None)  # re-primes the residual at the current flow
    return {"warmup_t": 0.0, "developed": True, "warmup_cl_amplitude": math.nan, "initial": sim.initial,
            "lead": sim.lead}


def _summary(writer: EpisodeWriter, out: Path, cfg: Config, warm: dict, rows: int) -> EpisodeSummary:
    """The run summary of the first ``rows`` rows written (st, mean C_D, C_L amplitude, ...)."""
    f = writer.f
    t, cd, cl, u = f["t"][:rows], f["cd"][:rows], f["cl"][:rows], f["u"][:rows]
    res = f["residual"][rows - 1] if rows else [math.nan, math.nan]
    return EpisodeSummary(path=str(out), snapshots=rows, st=strouhal(t, cl) if rows > 2 else math.nan,
                          cd_mean=float(np.mean(cd)) if rows else math.nan,
                          cl_amplitude=amplitude(cl) if rows else math.nan,
                          residual_last=[float(x) for x in res], t_recorded=float(rows * cfg.sim.snapshot_interval),
                          u_min=float(np.min(u)) if rows else math.nan,
                          u_max=float(np.max(u)) if rows else math.nan, **warm)


def _episode_attrs(cfg: Config, s: Solver, policy: Policy) -> tuple[dict, tuple[int, int] | None]:
    """The episode file's attributes and, with ``sim.full_fields``, the lattice's (ny, nx) (else None)."""
    sim, o = cfg.sim, cfg.observation
    attrs = {"config": cfg.to_json(), "kind": "episode", "re": cfg.flow.re,
             "grid_extent": [o.x_min, o.x_max, o.y_min, o.y_max], "snapshot_interval": sim.snapshot_interval,
             "policy": json.dumps(policy.describe(), sort_keys=True, default=float)}
    full = (s.ny, s.nx) if sim.full_fields else None
    if full:
        g = s.geometry
        attrs["lattice_origin"], attrs["lattice_spacing"] = [g.x0, g.y0 + 0.5 * g.h], g.h  # node (0, 0), in D
    return attrs, full


def _first_row(cfg: Config, out: Path, run: FlowRunner, policy: Policy, resumed, ckpt: Checkpointer,
               progress: bool) -> int:
    """The row recording starts at: the checkpoint's (``resumed``: runner, policy and warm-up record
    restored), or 0 after ``_begin`` (stale checkpoint and partial file removed)."""
    if resumed is not None:
        ckpt.check(resumed)
        run.set_state(resumed)
        policy.set_state({k[7:]: resumed[k] for k in resumed.files if k.startswith("policy_")})
        ckpt.warm = json.loads(str(resumed["warm"]))
        return int(resumed["rows"])
    for stale in (ckpt.path, partial_path(out)):
        stale.unlink(missing_ok=True)
    ckpt.warm = _begin(cfg, run, progress)
    return 0


def sensor_layout(obs: Observer, noisy: bool = True) -> dict:
    """EpisodeWriter's optional sensor datasets for ``obs``'s config: the surface pressure points (when
    ``[observation] pressure`` is set) and the noisy copies (when ``noise_snr`` > 0 and ``noisy``)."""
    out: dict = {"noisy": noisy and obs.noise.active}
    if obs.has_pressure:
        out.update(pressure_angle=obs.pressure_angle, pressure_xy=obs.pressure_xy)
    return out


def _record_row(k: int, run: FlowRunner, policy: Policy, writer: EpisodeWriter, full: bool) -> Row:
    """One row: observe, act, write (whole or not at all), step the interval with the input held."""
    s = run.solver
    ob = run.observe(k)
    u, info = policy.act(ob)
    with deferred_interrupt():  # a row is written whole or not at all
        noisy = ob.probes_clean is not None
        writer.append(ob.snapshot, u, ob.t, ob.cd, ob.cl, ob.true_probes, ob.residual, info,
                      full=run.observer.full_fields(*s.fields()) if full else None, pressure=ob.true_pressure,
                      probes_noisy=ob.probes if noisy else None, pressure_noisy=ob.pressure if noisy else None)
    run.step(u, policy, k)
    return Row(k, ob, u, info, writer, run, policy)


def _record(cfg: Config, out: Path, run: FlowRunner, policy: Policy, resumed, t_start: float, progress: bool,
            on_snapshot: Callable[[int], None] | None, label: str) -> EpisodeSummary:
    """run_episode's recording, on a runner made for the call (``resumed``: the
    checkpoint resumed from, or None). Each row: observe, act, write, step; then the callbacks
    (checkpoint, progress line, ``on_snapshot``)."""
    sim, o, s = cfg.sim, cfg.observation, run.solver
    attrs, full = _episode_attrs(cfg, s, policy)
    ckpt = Checkpointer(out, cfg, attrs["policy"])
    k0 = _first_row(cfg, out, run, policy, resumed, ckpt, progress)
    writer = EpisodeWriter(out, o.channels, (o.ny, o.nx), run.observer.probe_xy, attrs, columns=policy.columns,
                           resume_rows=k0 if resumed is not None else None, full_shape=full,
                           **sensor_layout(run.observer))
    it0, t_rec_wall = s.it, time.perf_counter()
    try:
        with RunProgress(label, sim.snapshots * sim.snapshot_interval, s.geometry.cells,
                         s.units.steps_per_tc, progress) as p:
            callbacks: list[RowCallback] = [ckpt, ProgressNote(sim.snapshots, p, sim.snapshot_interval)]
            if on_snapshot is not None:
                callbacks.append(SnapshotHook(on_snapshot))
            for k in range(k0, sim.snapshots):
                row = _record_row(k, run, policy, writer, full is not None)
                for callback in callbacks:
                    callback.after_row(row)
            s.check()  # the final state too: the periodic check may not have seen the last steps
    except KeyboardInterrupt:
        writer.close(truncated=True, attrs={"summary": json.dumps(
            _summary(writer, out, cfg, ckpt.warm, writer.n).to_dict(), default=float)})
        raise
    except SimulationDiverged:  # nothing to resume from: no partial file, no checkpoint left behind
        writer.discard()
        ckpt.remove()
        raise
    info = replace(_summary(writer, out, cfg, ckpt.warm, writer.n), wall_s=time.perf_counter() - t_start,
                   solver_s=run.step_s, intervals_run=sim.snapshots - k0,
                   mlups=(s.it - it0) * s.geometry.cells / (time.perf_counter() - t_rec_wall) / 1e6)
    writer.close(truncated=False, attrs={"summary": json.dumps(info.to_dict(), default=float)},
                 final_state=s.get_state()["f"])
    ckpt.remove()
    return replace(info, file_mb=out.stat().st_size / 1e6)


def resume_or_restart(cfg: Config, out: Path, **kwargs) -> EpisodeSummary:
    """``run_episode`` that continues from ``out``'s checkpoint when there is one and starts afresh
    when that checkpoint is stale (written with another config or controller, or unreadable):
    the one policy of every run that must finish (references, campaign episodes, the demo's).
    A diverged run is not retried: it raises ``SimulationDiverged``."""
    if checkpoint_path(Path(out)).exists():
        try:
            return run_episode(cfg, out, resume=True, **kwargs)
        except DataFileError:
            pass
    return run_episode(cfg, out, **kwargs)


def simulate_once(cfg: Config, path: str | Path, label: str, progress: bool = True) -> Path:
    """``path`` - one entry of a cache, named by the caller's key - simulated with ``cfg`` unless it
    exists: the one simulate-and-cache of the developed state (``env``), the default start and the
    uncontrolled references (``mpc.loop``). A lock on the entry (``filelock``) lets one process
    simulate it while others wait and then reuse the finished file; an interrupted entry resumes."""
    path = Path(path)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(path) + ".lock")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        if progress:
            print(f"waiting for another run to finish the {label} {path}", file=sys.stderr, flush=True)
        lock.acquire()
    try:
        if not path.exists():  # else: finished while this process waited
            resume_or_restart(cfg, path, progress=progress, label=label)
    finally:
        lock.release()
    return path


def run_steady(cfg: Config, out: str | Path, sfd: bool = False, kick: bool | None = None,
               progress: bool = True) -> SteadySummary:
    """Run to a steady state (``sfd``: the unstable base flow by selective frequency damping).

    Stops when both momentum residuals fall below ``sim.steady_tol`` (checked every
    snapshot interval) or at ``sim.steady_max``. Saves one snapshot in the episode format,
    plus the residual history. ``kick`` (default: only with SFD) applies the warm-up kick,
    so that a steady result cannot be an artefact of the mirror symmetry.
    """
    config_arg(cfg, Config, "steady: cfg")
    out = check_output_file(path_arg(out, "steady: out", "an episode file path (.h5)"))
    check_memory(cfg)
    check_disk(cfg, 1, out)
    t_start = time.perf_counter()
    return _steady(cfg, out, Solver(cfg), sfd, kick, t_start, progress)


def _steady(cfg: Config, out: Path, s: Solver, sfd: bool, kick: bool | None, t_start: float, progress: bool) -> SteadySummary:
    """run_steady on a new solver ``s``."""
    sim, o = cfg.sim, cfg.observation
    obs = Observer(s.geometry, o, s.units)
    if sfd:
        s.enable_sfd(sim.sfd_chi, sim.sfd_delta)
    kick = sfd if kick is None else kick
    n = s.units.steps(sim.snapshot_interval)
    hist = []
    obs.residual(0.0, *s.fields())
    converged = False
    label = "SFD base flow" if sfd else "steady state"
    with RunProgress(label, sim.steady_max, s.geometry.cells, s.units.steps_per_tc, progress) as p:
        while s.t < sim.steady_max - 1e-9:
            s.set_input(kick_input(sim, s.t) if kick else 0.0)
            s.step(n)
            r = obs.residual(s.t, *s.fields())
            hist.append((s.t, r[0], r[1], s.forces()[1]))
            p.update(s.t, s.it, note=f"residual {max(r):.2e}")
            if s.t > 10.0 and max(r) < sim.steady_tol:
                converged = True
                break
    s.set_input(0.0)
    s.check()  # the state written must be finite
    hist = np.array(hist)
    rho, ux, uy = s.fields()
    cd, cl, _ = s.forces()
    kind = "base_flow" if sfd else "steady"
    attrs = {"config": cfg.to_json(), "kind": kind, "re": cfg.flow.re,
             "grid_extent": [o.x_min, o.x_max, o.y_min, o.y_max], "snapshot_interval": sim.snapshot_interval}
    # symmetry of the final field about y = 0 (uy odd, ux even), relative to U
    u = s.units.u_lu
    asym = float(max(np.abs(ux - ux[:, ::-1]).max(), np.abs(uy + uy[:, ::-1]).max()) / u)
    writer = EpisodeWriter(out, o.channels, (o.ny, o.nx), obs.probe_xy, attrs,
                           **sensor_layout(obs, noisy=False))  # a goal state: clean values only
    writer.append(obs.snapshot(rho, ux, uy), 0.0, 0.0, cd, cl, obs.probes(ux, uy), hist[-1, 1:3],
                  pressure=obs.pressure(rho) if obs.has_pressure else None)
    writer.f.create_dataset("residual_history", data=hist)  # (M, 4): t, residual x, residual y, C_L
    info = SteadySummary(path=str(out), kind=kind, converged=converged, t=s.t,
                         residual_last=[float(hist[-1, 1]), float(hist[-1, 2])],
                         residual_min=float(hist[:, 1:3].max(1).min()), cd=cd, cl=cl, asymmetry=asym,
                         lift_amplitude_last=amplitude(hist[-20:, 3]), wall_s=time.perf_counter() - t_start)
    writer.close(truncated=False, attrs={"summary": json.dumps(info.to_dict(), default=float)},
                 final_state=s.get_state()["f"])
    return replace(info, file_mb=out.stat().st_size / 1e6)


NEAR_BASE_AMPLITUDE = 0.02  # |u| of an identification episode near the base flow: small, so that it stays linear


def near_base(cfg: Config, base: str | Path, amplitude: float | None = None) -> Config:
    """``cfg`` turned into an identification episode near the equilibrium: it starts at the base flow ``base``
    (``run_steady(sfd=True)`` at the same Re) and records the flow under the config's forcing - a chirp unless
    another open-loop signal is set - at a small amplitude (default NEAR_BASE_AMPLITUDE, in u = Omega D / U), so that a
    model sees the dynamics it must control near the goal while the flow is still near it, before the
    instability grows to the limit cycle (record fewer snapshots than its growth takes)."""
    with open_episode(base) as ep:
        kind, re = str(ep.attrs.get("kind", "")), float(ep.attrs.get("re", float("nan")))
    if kind != "base_flow":
        raise DataFileError(f"{base}: holds a {kind or 'recorded episode'}, not a base flow; write one with "
                            f"koop sim --base-flow --re {cfg.flow.re:g}")
    if abs(re - cfg.flow.re) > 1e-9:
        raise DataFileError(f"{base}: the base flow at Re {re:g}, the config's Re is {cfg.flow.re:g}")
    amp = NEAR_BASE_AMPLITUDE if amplitude is None else amplitude
    kind = cfg.forcing.kind if cfg.forcing.kind in ("chirp", "steps", "multisine", "constant") else "chirp"
    forcing = replace(cfg.forcing, kind=kind, amplitude=amp)
    return replace(cfg, sim=replace(cfg.sim, initial=str(base), lead=0.0), forcing=forcing)


def summary_rows(r: EpisodeSummary | SteadySummary, cfg: Config) -> list[tuple]:
    """(quantity, value, reference or None, note) rows of a ``run_episode`` or ``run_steady`` result."""
    if isinstance(r, SteadySummary):
        rows = [("file", r.path, None, f"{r.file_mb:.2f} MB"), ("kind", r.kind, None, ""),
                ("converged", str(r.converged), None, f"tol {cfg.sim.steady_tol:g} at t = {r.t:.0f} D/U"),
                ("residual x", r.residual_last[0], None, ""), ("residual y", r.residual_last[1], None, ""),
                ("C_D", r.cd, None, ""), ("C_L", r.cl, None, ""),
                ("asymmetry", r.asymmetry, None, "max |u(y) - u(-y)|, |v(y) + v(-y)| / U")]
    else:
        rows = [("file", r.path, None, f"{r.file_mb:.1f} MB"), ("snapshots", r.snapshots, None, ""),
                ("warm-up", r.warmup_t, None, "developed" if r.developed else "NOT developed (warmup_max)"),
                ("St (recorded)", r.st, None, f"forcing {cfg.forcing.kind}"),
                ("C_D mean", r.cd_mean, None, ""), ("C_L amplitude", r.cl_amplitude, None, ""),
                ("input range", f"{r.u_min:+.2f} .. {r.u_max:+.2f}", None, f"|u| <= {cfg.forcing.u_max}"),
                ("residual (last)", max(r.residual_last), None, "")]
    return rows + [("wall time [s]", r.wall_s, None, "")]
