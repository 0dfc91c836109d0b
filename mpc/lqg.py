"""LQG: the field's linear baseline - LQR on a linear model identified near the base flow, with a Kalman filter.

The model (``identify``, from episodes that start at the base flow with small inputs, ``koop sim --near-base``):
the deviation of each snapshot from the base flow x_b, scaled per channel, z_t = (x_t - x_b) / s flattened (D,);
its first n POD coefficients a_t = Phi z_t (n,); and, fitted by least squares over consecutive frames,

    a_{t+1} = A a_t + B u_t + w_t,        y_t = C a_t + v_t,

with y_t the measurement: the POD coefficients themselves (``sensor = "field"``: C = I, the MPC's view) or the
velocities (u, v) / U at the loop's probes minus the base flow's (``sensor = "probes"``: C fitted by least squares,
the experiment's view). W = cov(w) and V = cov(v) are the fit residuals' covariances (V with a floor).

The controller (``design``): the LQR gain K of sum_t a_t' Q a_t + R u_t^2 (Q = I: the field's squared distance
from the base flow in POD coordinates; R = r), u_t = clip(-K a^_t, +-u_max), and the predictor-form Kalman filter
a^_{t+1} = A a^_t + B u_t + L (y_t - C a^_t) with L from the dual Riccati equation. Both gains come from
python-control's ``dlqr`` / ``dlqe`` (the discrete algebraic Riccati equations of scipy).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mpc.loop import ClosedLoopRun, checked_start, goal_snapshot, loop_config, run_loop
from mpc.config import LQGConfig
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import open_episode, write_json_atomic
from taichi_cfd.policy import Observation, Policy
from taichi_cfd.resources import check_output_folder

@dataclass(frozen=True)
class LQGDesign:
    """Gains of an LQG controller on (A, B, C): u = -K a^, a^+ = A a^ + B u + L (y - C a^); and the checks."""

    k: np.ndarray  # (1, n) LQR gain
    l: np.ndarray  # (n, p) Kalman (predictor) gain
    s: np.ndarray  # (n, n) the control Riccati solution
    p: np.ndarray  # (n, n) the filter Riccati solution
    poles_control: np.ndarray  # eig(A - B K)
    poles_filter: np.ndarray  # eig(A - L C)

    def residuals(self, a, b, c, q, r, w, v) -> tuple[float, float]:
        """Relative residuals of the two discrete algebraic Riccati equations (0 for the exact solutions):
        S = A'SA - A'SB (R + B'SB)^-1 B'SA + Q and P = APA' - APC' (V + CPC')^-1 CPA' + W."""
        s, p = self.s, self.p
        rs = a.T @ s @ a - a.T @ s @ b @ np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a) + q - s
        rp = a @ p @ a.T - a @ p @ c.T @ np.linalg.solve(v + c @ p @ c.T, c @ p @ a.T) + w - p
        return float(np.abs(rs).max() / np.abs(s).max()), float(np.abs(rp).max() / np.abs(p).max())


def design(a, b, c, q, r, w, v) -> LQGDesign:
    """The LQR gain of (A, B, Q, R) and the Kalman gain of (A, C, W, V): python-control's dlqr and dlqe."""
    import control

    a, b, c = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (a, b, c))
    k, s, _ = control.dlqr(a, b, q, r)
    l, p, _ = control.dlqe(a, np.eye(len(a)), c, w, v)
    k, l = np.asarray(k), np.asarray(l)
    # dlqe's L is the filter gain of x^+ = A x + B u + L (y - C x) (its docstring); its poles eig(A - L C)
    return LQGDesign(k, l, np.asarray(s), np.asarray(p), np.linalg.eigvals(a - b @ k), np.linalg.eigvals(a - l @ c))


@dataclass(frozen=True)
class LinearModel:
    """An identified model near the base flow (``identify``): a+ = A a + B u, y = C a, in POD coordinates."""

    a: np.ndarray  # (n, n)
    b: np.ndarray  # (n, 1)
    c: np.ndarray  # (p, n)
    w: np.ndarray  # (n, n) one-step residual covariance
    v: np.ndarray  # (p, p) measurement residual covariance
    modes: np.ndarray  # (n, D) POD modes Phi of the scaled deviation z
    scale: np.ndarray  # (C,) per-channel scale s
    base: np.ndarray  # (C, H, W) the base flow's snapshot
    probe_base: np.ndarray  # (P * 2,) the base flow's probe velocities
    energy: float  # the n modes' share of the deviations' energy

    def coefficients(self, snapshot: np.ndarray) -> np.ndarray:
        """a = Phi ((x - x_b) / s), (C, H, W) -> (n,)."""
        z = (snapshot - self.base) / self.scale[:, None, None]
        return self.modes @ z.reshape(-1)


def _frames(files: list[Path]) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Each episode's snapshots (N, C, H, W), inputs (N,) and probe velocities (N, P * 2)."""
    xs, us, ys = [], [], []
    for f in files:
        with open_episode(f) as ep:
            xs.append(np.asarray(ep.snapshots[:], dtype=np.float64))
            us.append(np.asarray(ep.u[:], dtype=np.float64))
            ys.append(np.asarray(ep.probes[:], dtype=np.float64).reshape(len(ep.u), -1))
    return xs, us, ys


def identify(cfg: Config, files: list[Path], base: Path, lc: LQGConfig) -> LinearModel:
    """The model of the module docstring from ``files`` (episodes near the base flow ``base``)."""
    if isinstance(files, (str, Path)) or not files:
        raise ConfigError(f"lqg: files must be a non-empty list of episode files (.h5), got {files!r}")
    xb = goal_snapshot(cfg, base)
    with open_episode(base) as ep:
        pb = np.asarray(ep.probes[-1], dtype=np.float64).reshape(-1)
    xs, us, ys = _frames([Path(f) for f in files])
    if sum(len(x) - 1 for x in xs) <= lc.modes:
        raise ConfigError(f"lqg: {sum(len(x) - 1 for x in xs)} transitions in {len(files)} file(s) cannot fit "
                          f"{lc.modes} modes; record more snapshots or lower lqg.modes")
    dev = [x - xb for x in xs]
    scale = np.sqrt(np.mean(np.concatenate(dev) ** 2, axis=(0, 2, 3))) + 1e-12  # (C,)
    z = np.concatenate([(d / scale[:, None, None]).reshape(len(d), -1) for d in dev])  # (N, D)
    _, sv, vt = np.linalg.svd(z, full_matrices=False)
    phi = vt[:lc.modes]  # (n, D)
    energy = float((sv[:lc.modes] ** 2).sum() / (sv ** 2).sum())
    coef, n0 = [], 0
    for d in dev:
        coef.append(z[n0:n0 + len(d)] @ phi.T)
        n0 += len(d)
    a0 = np.concatenate([c[:-1] for c in coef])
    a1 = np.concatenate([c[1:] for c in coef])
    u0 = np.concatenate([u[:-1] for u in us])[:, None]
    ab = np.linalg.lstsq(np.hstack([a0, u0]), a1, rcond=None)[0].T  # [A B] (n, n + 1)
    a, b = ab[:, :lc.modes], ab[:, lc.modes:]
    w = np.cov((a1 - a0 @ a.T - u0 @ b.T).T).reshape(lc.modes, lc.modes)
    if lc.sensor == "field":
        c, v = np.eye(lc.modes), lc.noise_floor * np.diag(np.var(a0, axis=0))
    else:
        y = np.concatenate(ys) - pb  # (N, P * 2)
        ac = np.concatenate(coef)
        c = np.linalg.lstsq(ac, y, rcond=None)[0].T  # (p, n)
        v = np.atleast_2d(np.cov((y - ac @ c.T).T)) + lc.noise_floor * np.diag(np.var(y, axis=0) + 1e-12)
    return LinearModel(a, b, c, w, v, phi, scale, xb, pb, energy)


class LQGPolicy(Policy):
    """u_k = clip(-K a^_k, +-u_max), a^ the Kalman filter's estimate from the measurement y_k (``LinearModel``)."""

    columns = ("controller_ms", "estimate_norm")

    def __init__(self, model: LinearModel, d: LQGDesign, lc: LQGConfig):
        self.m, self.d, self.lc = model, d, lc
        self.x = np.zeros(len(model.a))  # a^_k: the base flow before any measurement
        # the filtered estimate's gain M = P C' (C P C' + V)^-1, constant (P: the stationary filter Riccati solution)
        self.gain = d.p @ model.c.T @ np.linalg.inv(model.c @ d.p @ model.c.T + model.v)

    def measure(self, obs: Observation) -> np.ndarray:
        if self.lc.sensor == "field":
            return self.m.coefficients(np.asarray(obs.snapshot, dtype=np.float64))
        return np.asarray(obs.probes, dtype=np.float64).reshape(-1) - self.m.probe_base

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        y = self.measure(obs)
        # a^_k|k = a^_k + M (y_k - C a^_k): the filtered estimate the input acts on
        m = self.m
        xf = self.x + self.gain @ (y - m.c @ self.x)
        u = float(np.clip(-(self.d.k @ xf)[0], -self.lc.u_max, self.lc.u_max))
        self.x = m.a @ xf + m.b[:, 0] * u  # a^_{k+1|k}
        return u, {"controller_ms": 1e3 * (time.perf_counter() - t0), "estimate_norm": float(np.linalg.norm(xf))}

    def state(self) -> dict[str, np.ndarray]:
        return {"lqg_estimate": self.x.copy()}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        self.x = np.asarray(state["lqg_estimate"], dtype=np.float64).copy()

    def describe(self) -> dict:
        return {"kind": "lqg", **self.lc.__dict__, "energy": self.m.energy,
                "poles_open": [abs(z) for z in np.linalg.eigvals(self.m.a)][:4],
                "spectral_radius_open": float(max(abs(np.linalg.eigvals(self.m.a)))),
                "spectral_radius_closed": float(max(abs(self.d.poles_control))),
                "spectral_radius_filter": float(max(abs(self.d.poles_filter)))}


@dataclass(frozen=True)
class LQGPart:
    """What ``run_lqg`` adds to a closed loop: the identification files, the base flow, the design's radii."""

    files: list
    base: str
    start: str
    spectral_radius_open: float  # max |eig(A)| of the identified model (> 1: an unstable equilibrium)
    spectral_radius_closed: float  # max |eig(A - B K)|
    spectral_radius_filter: float  # max |eig(A - L C)|
    controller_ms_per_step: float


def run_lqg(cfg: Config, lc: LQGConfig, files: list[Path], base: Path, start: Path, out_dir: Path,
            progress: bool = True, cache: Path | None = None, resume: bool = False, figures: bool = True) -> ClosedLoopRun:
    """Identify (``identify``), design (``design``) and run the LQG in closed loop from ``start`` for
    ``lc.steps`` intervals; the run folder gets episode.h5, lqg.csv, summary.json (with the drag share
    against ``base``) and (``figures``) the run's figures."""
    check_output_folder(out_dir)
    model = identify(cfg, files, base, lc)
    d = design(model.a, model.b, model.c, np.eye(lc.modes), np.array([[lc.r]]), model.w, model.v)
    policy = LQGPolicy(model, d, lc)
    start = checked_start(cfg, start, progress)
    run = run_loop(loop_config(cfg, start, lc.steps), policy, out_dir, "lqg", resume=resume, progress=progress,
                   cache=cache, base=base)
    with open_episode(run.episode) as ep:
        ms = float(np.mean(ep.control["controller_ms"]))
    desc = policy.describe()
    run = replace(run, controller=LQGPart([str(f) for f in files], str(base), str(start), desc["spectral_radius_open"],
                                          desc["spectral_radius_closed"], desc["spectral_radius_filter"], ms))
    if figures:
        from mpc.figures import loop_figures

        run = replace(run, figures=loop_figures(Path(out_dir), "lqg", run))
    write_json_atomic(Path(out_dir) / "summary.json", run.to_dict())
    return run
