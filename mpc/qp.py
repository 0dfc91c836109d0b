"""The input-constrained MPC problem over c_{t+1} = A c_t + B u_t, condensed to a QP in u alone.

    minimise   sum_{t=1..T} (c_t - c_goal)' Q (c_t - c_goal) + R sum_{t=0..T-1} u_t^2
               [+ rate sum_{t=0..T-1} (c_{t+1} - c_t)' Q (c_{t+1} - c_t)]     (mpc.rate: unsteadiness)
    subject to c_0 given, c_{t+1} = A c_t + B u_t, |u_t| <= u_max

(Q = I, the paper's; or, ``mpc.scale = "field"``, the decoder's metric Q = J'J at the goal, so
that the state is priced by the normalised field it decodes to.)

With c_t = A^t c_0 + sum_{j<t} A^{t-1-j} B u_j, the stacked states are C = F c_0 + G U
(F (T k, k), G (T k, T) block lower-triangular), and the problem is the dense QP

    minimise 1/2 U' H U + g' U,   H = 2 (G' Q G + R I),   g = 2 G' Q (F c_0 - 1 (x) c_goal),
    (Q here block-diagonal, I_T (x) Q)
    subject to -u_max <= U <= u_max.

H changes every interval (A is refitted); its sparsity (dense T x T) does not, so the CasADi
``conic`` is built once and called with new numbers, warm-started from the previous
solution shifted by one.
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass

import casadi as ca
import numpy as np

from mpc.config import PLUGINS


def prediction_matrices(a: np.ndarray, b: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(F (T k, k), G (T k, T)) with the stacked states C = F c_0 + G U; a (k, k), b (k,) or (k, 1)."""
    k = a.shape[0]
    b = np.asarray(b, float).reshape(k)
    f = np.empty((horizon, k, k))  # F_t = A^{t+1}, t = 0..T-1 (state c_{t+1})
    ab = np.empty((horizon, k))  # A^t B
    p, q = np.eye(k), b.copy()
    for t in range(horizon):
        p = a @ p
        f[t], ab[t] = p, q
        q = a @ q
    return f.reshape(horizon * k, k), input_matrix(ab, horizon)  # c_{t+1} = F_t c0 + sum_{j<=t} A^{t-j} B u_j


def input_matrix(ab: np.ndarray, horizon: int) -> np.ndarray:
    """G (T m, T), block lower-triangular Toeplitz: G[t, :, j] = ab[t - j] for j <= t, from ab (T, m) = C A^t B."""
    m = ab.shape[1]
    g_mat = np.zeros((horizon, m, horizon))
    for t in range(horizon):
        for j in range(t + 1):
            g_mat[t, :, j] = ab[t - j]
    return g_mat.reshape(horizon * m, horizon)


def input_weight(b: np.ndarray, r: float, scale: str = "step", q: np.ndarray | None = None) -> float:
    """The absolute input weight R from the relative one r (``mpc.r``, ``mpc.scale``):

        step:     R = r ||B||^2     one unit of input priced like the latent step it causes (Q = I)
        field:    R = r B'QB        ... like the change of the decoded field it causes in one step,
                                    with Q (k, k) the decoder's metric (``q``, the state weight too)

    Both leave U* unchanged when the latent is rescaled (c -> s c); ``field`` under any invertible
    change of latent coordinates (Q and B transform together)."""
    b = np.asarray(b, float).reshape(-1)
    if scale == "step":
        return r * float(b @ b)
    if scale == "field":
        if q is None:
            raise ValueError("scale 'field' needs the decoder's metric q (k, k)")
        return r * float(b @ q @ b)
    raise ValueError(f"unknown input-weight scale {scale!r}; choose step or field")


def output_matrices(a: np.ndarray, b: np.ndarray, horizon: int, m: int) -> tuple[np.ndarray, ...]:
    """(F (T m, n), G (T m, T), P (T m, n), dP (T m, n)): ``prediction_matrices``' F, G and ``disturbance_matrix``'
    P, dP restricted to the first m coordinates of every state (rows C = [I_m 0]: C A^{t+1}, C A^{t-j} B,
    C sum_{i<=t} A^i, C A^t) - all that a cost on those coordinates needs, at m n^2 a step instead of n^3
    (a delay state, n = r (d + 1) + d, priced on its newest r coefficients)."""
    n = a.shape[0]
    b = np.asarray(b, float).reshape(n)
    f, p, dp = np.empty((horizon, m, n)), np.empty((horizon, m, n)), np.empty((horizon, m, n))
    cab = np.empty((horizon, m))  # C A^t B
    power, acc = np.eye(m, n), np.zeros((m, n))  # C A^t, C sum_{i<=t} A^i
    for t in range(horizon):
        cab[t] = power @ b
        acc = acc + power
        p[t], dp[t] = acc, power
        power = power @ a
        f[t] = power
    return f.reshape(horizon * m, n), input_matrix(cab, horizon), p.reshape(horizon * m, n), dp.reshape(horizon * m, n)


def rate_matrices(f: np.ndarray, g_mat: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(dF (T m, n), dG (T m, T)): the steps d_t = y_{t+1} - y_t = (dF c_0 + dG U)_t, t = 0..T-1, of the stacked
    y_t = C c_t from F (T m, n) and G (T m, T) (``prediction_matrices``: m = n, C = I; ``output_matrices``:
    C = [I_m 0]); d_0 = y_1 - y_0: dF_0 = F_0 - C."""
    m, n = f.shape[0] // horizon, f.shape[1]
    df = np.diff(f.reshape(horizon, m, n), axis=0, prepend=np.eye(m, n)[None])
    dg = np.diff(g_mat.reshape(horizon, m, horizon), axis=0, prepend=np.zeros((1, m, horizon)))
    return df.reshape(horizon * m, n), dg.reshape(horizon * m, horizon)


def qp_matrices(a: np.ndarray, b: np.ndarray, c_goal: np.ndarray, horizon: int, r: float,
                q: np.ndarray | None = None, rate: float = 0.0, track: float = 1.0, d: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H (T, T), L (T, k), l (T,)) of the condensed QP, its linear term affine in the latent,
    g = L c_0 + l, for the cost

        track sum_t |c_t - c_goal|_Q^2 + rate sum_{t=0..T-1} |c_{t+1} - c_t|_Q^2 + R sum_t u_t^2

    (``rate``: the unsteadiness of the predicted latent, zero at any fixed point of the flow, so it
    needs no goal; ``track`` = 0 drops the goal).  H = 2 (track G'QG + rate dG'Q dG + R I),
    L = 2 (track G'QF + rate dG'Q dF), l = -2 track G'Q (1 (x) c_goal); a (k, k), b (k,), q (k, k) or None: I.
    ``d`` (k,): a constant disturbance in the model, c_{t+1} = A c_t + B u_t + d (offset-free MPC,
    ``mpc.disturbance``), adds D d to l (``qp_parts``' D)."""
    h, lin, off, dist = qp_parts(a, b, c_goal, horizon, r, q, rate, track)
    return h, lin, off if d is None else off + dist @ np.asarray(d, float)


def qp_parts(a: np.ndarray, b: np.ndarray, c_goal: np.ndarray, horizon: int, r: float,
             q: np.ndarray | None = None, rate: float = 0.0, track: float = 1.0, out: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``qp_matrices``' (H, L, l) and D (T, k), the linear term's response to a constant disturbance d, so that
    g = L c_0 + l + D d: the states move by S = P d (``disturbance_matrix``; dS = dP d its steps), and
    D = 2 track G'Q P + 2 rate dG'Q dP. Everything depends on A (and the fixed B, Q, R, goal) alone: an MPC
    with a global A builds them once and forms g each interval from c_0 and its estimate of d. ``out`` = m: Q
    (n, n) weighs the first m coordinates alone (a delay state's newest latent; refused otherwise; None: I_m on
    them), and every product is formed on those rows (``output_matrices``): the same matrices to round-off,
    for an A that changes every interval (a nonlinear model's linearisation)."""
    if out is not None:
        if q is not None and (np.any(q[out:]) or np.any(q[:, out:])):
            raise ValueError(f"qp_parts(out={out}): Q weighs coordinates past the first {out}")
        f, g_mat, p, dp = output_matrices(a, b, horizon, out)
        q, c_goal = (None if q is None else q[:out, :out]), np.asarray(c_goal)[:out]
    else:
        f, g_mat = prediction_matrices(a, b, horizon)
        p, dp = disturbance_matrix(a, horizon)
    qg = g_mat if q is None else weigh(q, g_mat, horizon)  # (I_T (x) Q) G
    h, lin, dist = track * (g_mat.T @ qg), track * (qg.T @ f), track * (qg.T @ p)
    off = -2.0 * track * (qg.T @ np.tile(c_goal, horizon))
    if rate:
        df, dg = rate_matrices(f, g_mat, horizon)
        qdg = dg if q is None else weigh(q, dg, horizon)
        h, lin, dist = h + rate * (dg.T @ qdg), lin + rate * (qdg.T @ df), dist + rate * (qdg.T @ dp)
    return 2.0 * (h + r * np.eye(horizon)), 2.0 * lin, off, 2.0 * dist


def riccati_terminal(a: np.ndarray, b: np.ndarray, q: np.ndarray | None, r: float) -> np.ndarray:
    """P (n, n), the stabilising solution of the discrete algebraic Riccati equation
    P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q of the cost sum_t x'Qx + R u^2 on x_{t+1} = A x + B u: the infinite
    horizon's cost-to-go x'Px. The condensed cost already weighs x_T with Q, so (P - Q) is the terminal weight
    (``terminal_parts``) that makes the unconstrained MPC the LQR on the model whatever T (``mpc.terminal``).
    ValueError where (A, B) cannot be stabilised or (A, Q) hides a growing mode."""
    import scipy.linalg

    n = a.shape[0]
    q = np.eye(n) if q is None else np.asarray(q, float)
    try:
        p = scipy.linalg.solve_discrete_are(a, b.reshape(n, 1), q, np.array([[float(r)]]))
    except (np.linalg.LinAlgError, ValueError) as e:
        raise ValueError(f"the Riccati equation of the model's (A, B, Q, R) has no stabilising solution ({e})") from e
    if not np.all(np.isfinite(p)):
        raise ValueError("the Riccati equation of the model's (A, B, Q, R) gave a non-finite cost-to-go")
    return 0.5 * (p + p.T)


def terminal_parts(a: np.ndarray, b: np.ndarray, x_goal: np.ndarray, horizon: int, p_term: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the terminal cost (x_T - x_goal)' P (x_T - x_goal) adds to ``qp_parts``' (H, L, l, D), x_T = A^T x_0 +
    G_T u + P_T d: G_T (n, T) = [A^{T-1} b .. A b, b], P_T = sum_{i<T} A^i (a constant disturbance d); the same
    factor 2 as there."""
    n = a.shape[0]
    g_t, power = np.empty((n, horizon)), np.eye(n)
    for t in range(horizon - 1, -1, -1):
        g_t[:, t] = power @ b
        power = a @ power
    p_t = disturbance_matrix(a, horizon)[0][-n:]  # sum_{i<T} A^i
    pg = p_term @ g_t  # (n, T)
    return 2.0 * (g_t.T @ pg), 2.0 * (pg.T @ power), -2.0 * (pg.T @ x_goal), 2.0 * (pg.T @ p_t)


def disturbance_matrix(a: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(P (T k, k), dP (T k, k)): the states' response S = P d to a constant disturbance d in
    c_{t+1} = A c_t + B u_t + d, P_t = sum_{i=0..t} A^i (state c_{t+1}), and its steps dP_t = A^t
    (dS_t = S_t - S_{t-1}, S_{-1} = 0), the rate cost's."""
    k = a.shape[0]
    p, dp, power, acc = np.empty((horizon, k, k)), np.empty((horizon, k, k)), np.eye(k), np.zeros((k, k))
    for t in range(horizon):
        acc = acc + power
        p[t], dp[t] = acc, power
        power = a @ power
    return p.reshape(horizon * k, k), dp.reshape(horizon * k, k)


def condense(a: np.ndarray, b: np.ndarray, c0: np.ndarray, c_goal: np.ndarray, horizon: int,
             r: float, q: np.ndarray | None = None, rate: float = 0.0, track: float = 1.0,
             d: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H (T, T), g (T,)) of the condensed QP at the latent c0 (k,) (``qp_matrices``' cost and disturbance)."""
    h, lin, off = qp_matrices(a, b, c_goal, horizon, r, q, rate, track, d)
    return h, lin @ c0 + off


def weigh(q: np.ndarray, m: np.ndarray, horizon: int) -> np.ndarray:
    """(I_T (x) Q) M for M (T k, n): Q applied to each of the T stacked states."""
    k = q.shape[0]
    return np.einsum("ij,tjn->tin", q, m.reshape(horizon, k, -1)).reshape(m.shape)


def plugin_options(plugin: str, tol: float) -> dict:
    """Quiet, tight options per plugin (the paper's published code, sisl/deep_flow_control)."""
    if plugin == "qpoases":
        return {"printLevel": "none", "error_on_fail": False}
    if plugin == "osqp":
        return {"osqp": {"verbose": False, "eps_abs": tol, "eps_rel": tol, "max_iter": 100000, "polish": False},
                "error_on_fail": False}
    if plugin == "proxqp":
        return {"proxqp": {"eps_abs": tol, "eps_rel": 0.0}, "error_on_fail": False}
    if plugin == "highs":
        return {"highs": {"output_flag": False}, "error_on_fail": False}
    if plugin == "daqp":
        return {"error_on_fail": False}
    raise ValueError(f"unknown QP plugin {plugin!r}; choose from {', '.join(PLUGINS)}")


@contextmanager
def quiet_stdout():
    """Silence C-level writes to stdout (qpOASES prints a licence banner when built), so that
    ``--json`` output stays the last line."""
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


@dataclass
class Solution:
    u: np.ndarray  # (T,)
    ok: bool
    status: str
    ms: float
    iterations: int


class BoxQP:
    """min 1/2 U'HU + g'U s.t. |U| <= u_max, built once for T variables, solved many times."""

    def __init__(self, horizon: int, u_max: float, plugin: str = "qpoases", tol: float = 1e-9):
        if plugin not in PLUGINS:
            raise ValueError(f"unknown QP plugin {plugin!r}; choose from {', '.join(PLUGINS)}")
        self.horizon, self.u_max, self.plugin = horizon, u_max, plugin
        # qpOASES takes the box as simple bounds only: with no general constraints it starts every
        # solve afresh (no hidden hot-start state), so a resumed closed loop repeats the bits of an
        # uninterrupted one. The other plugins get the box also as one constraint row per input.
        self.rows = 0 if plugin == "qpoases" else horizon
        a = ca.Sparsity(0, horizon) if self.rows == 0 else ca.Sparsity.diag(horizon)
        with quiet_stdout():
            self.solver = ca.conic("mpc", plugin, {"h": ca.Sparsity.dense(horizon, horizon), "a": a},
                                   plugin_options(plugin, tol))
        self.bound = np.full(horizon, u_max)
        self._quiet_next = True

    def solve(self, h: np.ndarray, g: np.ndarray, u0: np.ndarray | None = None) -> Solution:
        """The minimiser, checked: finite data, |u| <= u_max, and a projected-gradient residual
        ||u - clip(u - (H u + g) / L)|| <= 1e-6 (1 + ||u||), L = ||H||_F; else u = 0 and the status."""
        t0 = time.perf_counter()
        if not (np.isfinite(h).all() and np.isfinite(g).all()):
            return Solution(np.zeros(self.horizon), False, "non-finite QP data (H or g)", 0.0, 0)
        args = dict(h=h, g=g, lbx=-self.bound, ubx=self.bound)
        if self.rows:
            args.update(a=ca.DM.eye(self.horizon), lba=-self.bound, uba=self.bound)
        if u0 is not None:
            args["x0"] = np.clip(u0, -self.u_max, self.u_max)
        try:
            if self._quiet_next:  # qpOASES prints its banner at the first solve
                with quiet_stdout():
                    out = self.solver(**args)
                self._quiet_next = False
            else:
                out = self.solver(**args)
            stats = self.solver.stats()
            u = np.asarray(out["x"], float).reshape(-1)
            ok = bool(stats.get("success", False)) and bool(np.isfinite(u).all())
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", stats.get("n_iter", -1)) or -1)
        except RuntimeError as e:  # a plugin that raises instead of reporting
            u, ok, status, iters = np.zeros(self.horizon), False, f"exception: {e}".splitlines()[0], -1
        # accept only feasible answers (a loose solver may overshoot the bound a little)
        if ok and np.max(np.abs(u)) > self.u_max * (1 + 1e-6):
            ok, status = False, f"{status}; bound violated by {np.max(np.abs(u)) - self.u_max:.2e}"
        if ok:
            lip = float(np.linalg.norm(h)) or 1.0
            kkt = float(np.linalg.norm(u - np.clip(u - (h @ u + g) / lip, -self.u_max, self.u_max)))
            if kkt > 1e-6 * (1 + float(np.linalg.norm(u))):
                ok, status = False, f"{status}; inaccurate (projected-gradient residual {kkt:.1e})"
        return Solution(u if ok else np.zeros(self.horizon), ok, status, 1e3 * (time.perf_counter() - t0), iters)


class FixedBoxQP:
    """``BoxQP`` for a Hessian H (T, T) that never changes (the probe MPC's): H^{-1} once, and each solve first
    tries the unconstrained minimiser U* = -H^{-1} g. H is positive definite, so when |U*| <= u_max no bound is
    active and U* satisfies the KKT conditions with zero multipliers: it is the box QP's minimiser, the same one
    the QP solver returns (to its tolerance), at the cost of one (T, T) product. Otherwise ``BoxQP`` solves it."""

    def __init__(self, h: np.ndarray, u_max: float, plugin: str = "qpoases", tol: float = 1e-9):
        self.h = np.asarray(h, dtype=np.float64)
        if self.h.ndim != 2 or self.h.shape[0] != self.h.shape[1] or not np.isfinite(self.h).all():
            raise ValueError(f"FixedBoxQP: H must be a finite square matrix, got shape {self.h.shape}")
        np.linalg.cholesky(self.h)  # LinAlgError unless positive definite
        self.inv, self.u_max = np.linalg.inv(self.h), float(u_max)
        self.lip = float(np.linalg.norm(self.h)) or 1.0
        self.box = BoxQP(len(self.h), u_max, plugin, tol)
        self.interior = 0  # solves answered by U*

    def solve(self, g: np.ndarray, u0: np.ndarray | None = None) -> Solution:
        """The minimiser of 1/2 U'HU + g'U over |U| <= u_max (``BoxQP.solve``'s checks and Solution)."""
        t0 = time.perf_counter()
        u = -self.inv @ g
        if np.isfinite(u).all() and np.max(np.abs(u)) <= self.u_max:
            kkt = float(np.linalg.norm(self.h @ u + g)) / self.lip  # the projected-gradient residual inside the box
            if kkt <= 1e-6 * (1 + float(np.linalg.norm(u))):
                self.interior += 1
                return Solution(u, True, "interior: the unconstrained minimiser", 1e3 * (time.perf_counter() - t0), 0)
        return self.box.solve(self.h, g, u0)
