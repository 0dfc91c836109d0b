"""MPC from probes alone: a linear model on time delays of the probe vector, and the input-constrained QP over it.

What an experiment measures: y_t (m,), the velocities at P probes (``channel`` "v": v / U at each, m = P; "uv":
u and v, m = 2P) - no snapshot anywhere in the loop. The state is the delay vector (n = d m + d - 1)

    s_t = [y_t, y_{t-1}, ..., y_{t-d+1}, u_{t-1}, ..., u_{t-d+1}],

and ridge least squares over every episode's consecutive intervals fits the affine model

    y_{t+1} = Theta [s_t; u_t; 1]          (Theta (m, n + 2)),

or (``probe_mpc.centre``) the linear one about the base flow's values y_b, y_{t+1} - y_b = Theta' [s_t - s_b; u_t]
(s_b = [y_b, .., y_b, 0, .., 0]), written in the same form with the offset y_b - Theta'_s s_b, so that y_b under
u = 0 is a fixed point of the model - the goal the MPC drives to, not a state it must hold with a steady input;

which in companion form is s_{t+1} = A s_t + B u_t + c (the delays shift; ``companion``). The MPC minimises

    sum_{k=1..T} ||y_{t+k} - y_goal||^2 + R sum_{k=0..T-1} u_{t+k}^2,   |u| <= u_max,

y_goal the base flow's probe values (``koop sim --base-flow``; without one, v = 0, the symmetric wake's). With the
stacked predictions Y = F s_t + G U + h (``prediction_matrices`` and the offset's response), the QP in U is
H = 2 (G'G + R I), g = 2 G'F s_t + 2 G'(h - Y_goal): H, H^{-1} and g's two terms are built once (an interval
whose unconstrained minimiser -H^{-1} g lies inside the box needs no QP solver: ``FixedBoxQP``); R = r trace(G'G) / T
(``probe_mpc.r`` relative to the inputs' own gain on the outputs). The first input is applied (receding horizon).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mpc.config import ProbeMPCConfig, dithered
from mpc.loop import ClosedLoopRun, checked_start, loop_config, qp_costs, run_loop
from mpc.qp import FixedBoxQP, prediction_matrices
from taichi_cfd.config import Config, ConfigError
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic
from taichi_cfd.observation import velocity
from taichi_cfd.policy import Observation, Policy
from taichi_cfd.resources import check_output_folder


def measure(probes: np.ndarray, channel: str) -> np.ndarray:
    """y from probe velocities (..., P, 2) (u, v) / U: v at each probe ("v", (..., P)) or u and v ("uv", (..., 2P))."""
    probes = np.asarray(probes, dtype=np.float64)
    return probes[..., 1] if channel == "v" else probes.reshape(*probes.shape[:-2], -1)


def delay_rows(y: np.ndarray, u: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Regressors [s_t; u_t; 1] (N - d, n + 2) and targets y_{t+1} (N - d, m) of one episode, y (N, m), u (N,)."""
    rows, targets = [], []
    for t in range(d - 1, len(y) - 1):
        s = np.concatenate([y[t - d + 1:t + 1][::-1].reshape(-1), u[t - d + 1:t][::-1]])  # y_t..y_{t-d+1}, u_{t-1}..
        rows.append(np.concatenate([s, [u[t], 1.0]]))
        targets.append(y[t + 1])
    return np.array(rows).reshape(-1, d * y.shape[1] + d + 1), np.array(targets).reshape(-1, y.shape[1])


def companion(theta: np.ndarray, m: int, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A (n, n), B (n,), c (n,)) of s_{t+1} = A s_t + B u_t + c from Theta (m, n + 2): the first m rows are the
    fit, the delays of y and of u shift down by one."""
    n = d * m + d - 1
    a, b, c = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    a[:m], b[:m], c[:m] = theta[:, :n], theta[:, n], theta[:, n + 1]
    a[m:d * m, :(d - 1) * m] = np.eye((d - 1) * m)  # y_{t-i} -> y_{t-i-1}
    if d > 1:
        b[d * m] = 1.0  # u_t becomes the newest delayed input
        a[d * m + 1:, d * m:n - 1] = np.eye(d - 2)  # u_{t-i} -> u_{t-i-1}
    return a, b, c


@dataclass(frozen=True)
class ProbeModel:
    """The fitted delay model (``fit``) of probes ``probe_xy`` in ``channel``."""

    theta: np.ndarray  # (m, n + 2)
    probe_xy: np.ndarray  # (P, 2) in D
    channel: str
    delays: int
    one_step_error: float  # rms of the one-step residual over the rms of y's fluctuation, training data
    residual_cov: np.ndarray  # (m, m) covariance of the one-step residual, training data (the filter's process noise)

    @property
    def m(self) -> int:
        return self.theta.shape[0]


def grid_node(ep, x: float, y: float) -> tuple[int, int] | None:
    """(i, j) of the episode's observation-grid node at (x, y) D (row i at y_i, column j at x_j), or None."""
    h, w = (int(v) for v in ep.attrs["grid_shape"])
    x0, x1, y0, y1 = (float(v) for v in ep.attrs["grid_extent"])
    j, i = (x - x0) / (x1 - x0) * (w - 1), (y - y0) / (y1 - y0) * (h - 1)
    if min(i, j) < -1e-6 or i > h - 1 + 1e-6 or j > w - 1 + 1e-6 or max(abs(i - round(i)), abs(j - round(j))) > 1e-6:
        return None
    return int(round(i)), int(round(j))


def nearest_nodes(obs, points) -> np.ndarray:
    """(P, 2) the nodes of the observation grid (``[observation]``: nx x ny points over [x_min, x_max] x [y_min,
    y_max]) nearest each point (P, 2) D: probes there are read from any episode's snapshots (``probe_series``)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if not np.isfinite(pts).all():
        raise ConfigError(f"probe points {pts.tolist()} must be finite (x, y) pairs in D")
    xs, ys = np.linspace(obs.x_min, obs.x_max, obs.nx), np.linspace(obs.y_min, obs.y_max, obs.ny)
    nodes = np.stack([xs[np.abs(xs[None] - pts[:, :1]).argmin(axis=1)],
                      ys[np.abs(ys[None] - pts[:, 1:]).argmin(axis=1)]], axis=1)
    inside = np.hypot(nodes[:, 0], nodes[:, 1]) <= 0.5
    if inside.any():
        raise ConfigError(f"probe points {pts[inside].tolist()} fall on grid nodes inside the cylinder (r <= D/2): "
                          "move them into the flow")
    return nodes


def probe_series(ep, want: np.ndarray, path) -> np.ndarray:
    """(N, P, 2) velocities (u, v) / U at the points ``want`` (P, 2) over an episode's N intervals: the recorded
    probe where the file has one, else - for a node of its observation grid - the snapshot there. A snapshot is
    the same bilinear read of the solver's fields at that point (in the conservative channels u = mx / rho,
    v = my / rho, which differ from the read of u by O(Ma^2) of the fluctuation), so probes picked on the grid
    (``learn.placement``) can be fitted on episodes recorded before they were chosen. Other points: a refusal."""
    ep_xy, out, grid = np.asarray(ep.probe_xy, float).reshape(-1, 2), [], None
    for x, y in np.asarray(want, float).reshape(-1, 2):
        hit = np.flatnonzero(np.all(np.abs(ep_xy - (x, y)) < 1e-9, axis=1))
        if len(hit):
            out.append(np.asarray(ep.probes[:, int(hit[0])], np.float64))
            continue
        node = grid_node(ep, x, y) if x * x + y * y > 0.25 else None  # inside the cylinder: the free stream
        if node is None:
            raise DataFileError(f"{path}: records no probe at ({x:g}, {y:g}) D and it is no node of the observation "
                                f"grid (its probes: {ep_xy.tolist()}); record episodes with that [observation] probe "
                                "or pick grid points (learn.placement)")
        if grid is None:  # the velocity channels once per file: (N, k, H, W)
            names = [c for c in ep.channels if c in ("rho", "ux", "uy", "mx", "my")]
            grid = names, ep.snapshots[:, [ep.channels.index(c) for c in names]]  # as stored (float32)
        point = np.asarray(grid[1][:, :, node[0], node[1]], np.float64)[:, :, None, None]  # (N, k, 1, 1)
        vel = [velocity(point, grid[0], a) for a in ("x", "y")]
        if vel[0] is None or vel[1] is None:
            raise DataFileError(f"{path}: its channels {ep.channels} give no velocity at ({x:g}, {y:g}) D; record "
                                "that probe")
        out.append(np.stack([v.reshape(-1) for v in vel], axis=-1))
    return np.stack(out, axis=1)


def fit(files: list[Path], probe_xy, pc: ProbeMPCConfig, y_base: np.ndarray | None = None) -> ProbeModel:
    """``fit_arrays`` on every file (episodes that recorded ``probe_xy`` or hold them as grid nodes:
    ``probe_series``)."""
    if isinstance(files, (str, Path)) or not files:
        raise ConfigError(f"probe MPC: files must be a non-empty list of episode files (.h5), got {files!r}")
    want = np.asarray(probe_xy, dtype=float).reshape(-1, 2)
    ys, us = [], []
    for f in files:
        with open_episode(f) as ep:
            ys.append(measure(probe_series(ep, want, f), pc.channel))
            us.append(np.asarray(ep.u, dtype=np.float64))
    return fit_arrays(ys, us, want, pc, y_base)


def fit_arrays(ys: list[np.ndarray], us: list[np.ndarray], probe_xy: np.ndarray, pc: ProbeMPCConfig,
               y_base: np.ndarray | None = None) -> ProbeModel:
    """Ridge least squares of y_{t+1} on [s_t; u_t; 1] over episodes ys (N_i, m), us (N_i,); the ridge on
    standardised columns, ``pc.ridge`` times the number of rows. ``y_base`` (m,): the centred fit of the module
    docstring (deviations from it, no constant regressor), returned in the affine form."""
    yb = None if y_base is None else np.asarray(y_base, dtype=np.float64).reshape(-1)
    rows = [delay_rows(y if yb is None else y - yb, u, pc.delays) for y, u in zip(ys, us)]
    x, t = np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])
    if yb is not None:
        x = x[:, :-1]  # no constant: y_b is a fixed point
    if len(x) <= x.shape[1]:
        raise ConfigError(f"probe MPC: {len(x)} transitions cannot fit {x.shape[1]} regressors; give more data or "
                          "lower probe_mpc.delays")
    scale = np.sqrt(np.mean(x ** 2, axis=0)) + 1e-12
    xn = x / scale
    theta = np.linalg.solve(xn.T @ xn + pc.ridge * len(x) * np.eye(x.shape[1]), xn.T @ t).T / scale  # (m, n + 1 [+ 1])
    resid = x @ theta.T - t  # (rows, m)
    err = float(np.sqrt(np.mean(resid ** 2)) / (np.std(t) + 1e-12))
    if yb is not None:  # y_{t+1} = y_b + Theta'_s (s_t - s_b) + Theta'_u u_t: the offset y_b - Theta'_s s_b
        d, m = pc.delays, len(yb)
        sb = np.concatenate([np.tile(yb, d), np.zeros(d - 1)])
        theta = np.hstack([theta, (yb - theta[:, : d * m + d - 1] @ sb)[:, None]])
    return ProbeModel(theta, np.asarray(probe_xy, dtype=float).reshape(-1, 2), pc.channel, pc.delays, err,
                      np.atleast_2d(np.cov(resid.T, bias=True)))


def kalman_gain(a: np.ndarray, m: int, q: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The steady Kalman gain L (n, m) and prior covariance P (n, n) of the companion model with process noise
    w_t ~ N(0, q) on the newest probes only (the delays shift exactly, the inputs are known) and measurements
    z_t = y_t + v_t, v_t ~ N(0, sigma^2 I): P solves the filter's Riccati equation
        P = A (P - P C'(C P C' + sigma^2 I)^{-1} C P) A' + E q E',   C = E' = [I_m 0]
    (python-control's ``dlqe``, as the LQG baseline's), and L = P C'(C P C' + sigma^2 I)^{-1} is the gain of the
    measurement update s_hat = prior + L (z_t - C prior) (dlqe's own gain is the predictor's, A L)."""
    import control

    if not sigma > 0:
        raise ValueError(f"kalman_gain: sigma = {sigma} must be > 0")
    e = np.zeros((len(a), m))
    e[:m] = np.eye(m)
    r = sigma ** 2 * np.eye(m)
    _, p, _ = control.dlqe(a, e, e.T, np.atleast_2d(q), r)
    return np.linalg.solve(p[:m, :m] + r, p[:m]).T, p


class ProbeMPCPolicy(Policy):
    """Receding-horizon MPC on ``ProbeModel`` from the loop's probes (which must be the model's, in order)."""

    columns = ("controller_ms", "qp_ms", "qp_ok", "predicted_cost")

    def __init__(self, model: ProbeModel, y_goal: np.ndarray, pc: ProbeMPCConfig):
        self.model, self.pc = model, pc
        m, d, t = model.m, model.delays, pc.horizon
        self.a, self.b, self.c = companion(model.theta, m, d)
        f, g = prediction_matrices(self.a, self.b, t)  # states s_{t+1..t+T}: F s_t + G U (+ the offset's response)
        offset, acc, power = np.zeros((t, len(self.a))), np.zeros(len(self.a)), np.eye(len(self.a))
        for k in range(t):  # h_k = sum_{i<=k} A^i c
            acc = acc + power @ self.c
            offset[k] = acc
            power = self.a @ power
        sel = np.zeros((m, len(self.a)))
        sel[:, :m] = np.eye(m)  # y is the first m entries of s
        self.f = np.einsum("ij,tjn->tin", sel, f.reshape(t, len(self.a), -1)).reshape(t * m, -1)
        self.g = np.einsum("ij,tjn->tin", sel, g.reshape(t, len(self.a), -1)).reshape(t * m, t)
        self.h = (offset @ sel.T).reshape(-1)
        self.weight = pc.r * float(np.trace(self.g.T @ self.g)) / t
        self.hess = 2 * (self.g.T @ self.g + self.weight * np.eye(t))
        self.goal = np.tile(np.asarray(y_goal, dtype=np.float64).reshape(m), t)
        self.lin_s, self.lin_0 = 2 * self.g.T @ self.f, 2 * self.g.T @ (self.h - self.goal)  # g = lin_s s_t + lin_0
        self.qp = FixedBoxQP(self.hess, pc.u_max, pc.plugin)  # U* = -H^{-1} g when inside the box, else the QP
        self.ys = np.zeros((d, m))  # newest first
        self.us = np.zeros(max(d - 1, 0))
        self.seen = 0
        self.u_prev = np.zeros(t)
        # probe_mpc.kalman_sigma > 0: s_hat = prior + L (y_t - prior[:m]), prior = A s_hat + B u_{t-1} + c
        self.gain = kalman_gain(self.a, m, model.residual_cov, pc.kalman_sigma)[0] if pc.kalman_sigma > 0 else None
        self.s_hat = np.zeros(0)  # the filtered delay vector (empty until the delays are full)
        self.u_last = 0.0  # u_{t-1}, the input applied last

    def state(self) -> dict[str, np.ndarray]:
        return {"probe_mpc_y": self.ys.copy(), "probe_mpc_u": self.us.copy(), "probe_mpc_seen": np.array([self.seen]),
                "probe_mpc_plan": self.u_prev.copy(), "probe_mpc_s_hat": self.s_hat.copy(),
                "probe_mpc_u_last": np.array([self.u_last])}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        self.ys, self.us = np.array(state["probe_mpc_y"]), np.array(state["probe_mpc_u"])
        self.seen, self.u_prev = int(state["probe_mpc_seen"][0]), np.array(state["probe_mpc_plan"])
        self.s_hat = np.array(state.get("probe_mpc_s_hat", np.zeros(0)))
        self.u_last = float(state.get("probe_mpc_u_last", [0.0])[0])

    def delay_state(self) -> np.ndarray:
        """s_t the QP starts from: the raw delay vector, or (Kalman) the filtered one, begun from the raw one."""
        raw = np.concatenate([self.ys.reshape(-1), self.us])
        if self.gain is None:
            return raw
        if len(self.s_hat) == 0:
            self.s_hat = raw
        else:
            prior = self.a @ self.s_hat + self.b * self.u_last + self.c
            self.s_hat = prior + self.gain @ (self.ys[0] - prior[:self.model.m])
        return self.s_hat

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        y = measure(obs.probes, self.model.channel)
        self.ys = np.vstack([y[None], self.ys[:-1]])
        self.seen += 1
        if self.seen < self.model.delays:  # the delay vector is not full yet: no input
            return self._done(0.0, t0, 0.0, True, float("nan"))
        s = self.delay_state()
        lin = self.lin_s @ s + self.lin_0
        sol = self.qp.solve(lin, np.roll(self.u_prev, -1))
        u = float(sol.u[0]) if sol.ok else 0.0
        self.u_prev = sol.u if sol.ok else np.zeros_like(self.u_prev)
        cost = float(0.5 * sol.u @ self.hess @ sol.u + lin @ sol.u) if sol.ok else float("nan")
        u = dithered(u, obs.k, self.pc.dither, self.pc.dither_seed, self.pc.u_max)  # exploration; the state sees it
        return self._done(u, t0, sol.ms, sol.ok, cost)

    def _done(self, u: float, t0: float, qp_ms: float, ok: bool, cost: float) -> tuple[float, dict[str, float]]:
        self.u_last = u
        if len(self.us):
            self.us = np.concatenate([[u], self.us[:-1]])
        return u, {"controller_ms": 1e3 * (time.perf_counter() - t0), "qp_ms": qp_ms, "qp_ok": float(ok),
                   "predicted_cost": cost}

    def describe(self) -> dict:
        return {"kind": "probe_mpc", **self.pc.__dict__, "probe_xy": self.model.probe_xy.tolist(),
                "one_step_error": self.model.one_step_error, "input_weight": self.weight,
                "spectral_radius": float(max(abs(np.linalg.eigvals(self.a))))}


@dataclass(frozen=True)
class ProbeMPCPart:
    """What ``run_probe_mpc`` adds to a closed loop."""

    files: list
    probe_xy: list
    base: str
    start: str
    one_step_error: float
    controller_ms_per_step: float
    qp_failures: int


def goal_values(cfg: Config, base: Path | None, probe_xy: np.ndarray, channel: str) -> np.ndarray:
    """y_goal: the base flow's recorded values at the probes (its file must have recorded them), or without a base
    flow v = 0 (the symmetric wake's centreline) and u = U."""
    m = len(probe_xy) * (1 if channel == "v" else 2)
    if base is None:
        return np.zeros(m) if channel == "v" else np.tile([1.0, 0.0], len(probe_xy))
    with open_episode(base) as ep:
        return measure(probe_series(ep, probe_xy, base)[-1], channel)


def run_probe_mpc(cfg: Config, pc: ProbeMPCConfig, files: list[Path], start: Path, out_dir: Path,
                  base: Path | None = None, probes=None, progress: bool = True, cache: Path | None = None,
                  resume: bool = False, figures: bool = True) -> ClosedLoopRun:
    """Fit the probe model on ``files`` (``probes``: the points, default the config's), then MPC in closed loop
    from ``start`` for ``pc.steps`` intervals, seeing only those probes; the run folder gets episode.h5,
    probe_mpc.csv, summary.json (the drag share against ``base``) and (``figures``) the run's figures."""
    check_output_folder(out_dir)
    xy = np.asarray(probes if probes is not None else cfg.observation.probes, dtype=float).reshape(-1, 2)
    if pc.centre and base is None:
        raise ConfigError("probe_mpc.centre = true fits about the base flow's probe values: give --base BASE_FLOW.h5")
    goal = goal_values(cfg, base, xy, pc.channel)
    model = fit(files, xy, pc, goal if pc.centre else None)
    policy = ProbeMPCPolicy(model, goal, pc)
    start = checked_start(cfg, start, progress)
    run = run_loop(loop_config(cfg, start, pc.steps, tuple(map(tuple, xy))), policy, out_dir, "probe_mpc",
                   resume=resume, progress=progress, cache=cache, base=base)
    costs = qp_costs(Path(run.episode))  # over the intervals a QP ran (the first d - 1 have none)
    run = replace(run, controller=ProbeMPCPart([str(f) for f in files], xy.tolist(), str(base), str(start),
                                               model.one_step_error, costs["controller_ms_per_step"],
                                               costs["qp_failures"]))
    if figures:
        from mpc.figures import loop_figures

        run = replace(run, figures=loop_figures(Path(out_dir), "probe_mpc", run))
    write_json_atomic(Path(out_dir) / "summary.json", run.to_dict())
    return run
