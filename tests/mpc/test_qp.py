"""The condensed MPC QP on known linear systems: closed form, bounds, plugins, warm start."""

import numpy as np
import pytest

from mpc.config import PLUGINS, MPCConfig
from mpc.qp import BoxQP, FixedBoxQP, condense, input_weight

K, T = 6, 16


def system(seed=0, radius=0.98):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(K, K))
    a *= radius / max(abs(np.linalg.eigvals(a)))
    return a, rng.normal(size=K), rng.normal(size=K), rng.normal(size=K) * 0.1


def brute_cost(a, b, c0, cg, u, r):
    """sum_{t=1..T} |c_t - c_goal|^2 + r sum u_t^2 by simulating c_{t+1} = A c_t + B u_t."""
    c, cost = c0, 0.0
    for t in range(len(u)):
        c = a @ c + b * u[t]
        cost += np.sum((c - cg) ** 2) + r * u[t] ** 2
    return cost


def test_condensed_cost_equals_the_simulated_cost():
    a, b, c0, cg = system()
    h, g = condense(a, b, c0, cg, T, 0.3)
    u = np.random.default_rng(1).normal(size=T)
    const = brute_cost(a, b, c0, cg, np.zeros(T), 0.3)
    assert 0.5 * u @ h @ u + g @ u + const == pytest.approx(brute_cost(a, b, c0, cg, u, 0.3), rel=1e-10)


def brute_rate_cost(a, b, c0, cg, u, r, q, rate, track, d=None):
    """track sum |c_t - c_goal|_Q^2 + rate sum |c_{t+1} - c_t|_Q^2 + r sum u^2, simulated
    (c_{t+1} = A c_t + B u_t + d)."""
    c, cost = c0, 0.0
    for t in range(len(u)):
        prev, c = c, a @ c + b * u[t] + (0.0 if d is None else d)
        cost += track * (c - cg) @ q @ (c - cg) + rate * (c - prev) @ q @ (c - prev) + r * u[t] ** 2
    return cost


def test_unsteadiness_cost_by_hand():
    # k = 1, T = 2, a = 0.5, b = 1, c_0 = 1, no goal, no input weight:
    # cost = (c_1 - c_0)^2 + (c_2 - c_1)^2 = (u_0 - 0.5)^2 + (u_1 - 0.25 - 0.5 u_0)^2,
    # so H = 2 [[1.25, -0.5], [-0.5, 1]], g = the gradient at U = 0 = [-0.75, -0.5], and the
    # minimiser U* = (0.5, 0.5) holds the fixed point c = 1 (cost 0).
    h, g = condense(np.array([[0.5]]), np.array([1.0]), np.array([1.0]), np.array([0.0]), 2, 0.0,
                    rate=1.0, track=0.0)
    assert h == pytest.approx(np.array([[2.5, -1.0], [-1.0, 2.0]]), abs=1e-14)
    assert g == pytest.approx(np.array([-0.75, -0.5]), abs=1e-14)
    assert -np.linalg.solve(h, g) == pytest.approx([0.5, 0.5], abs=1e-14)


def test_condensed_cost_with_unsteadiness_equals_the_simulated_cost():
    a, b, c0, cg = system(3)
    rng = np.random.default_rng(4)
    m = rng.normal(size=(K, K))
    q = m @ m.T + np.eye(K)
    for rate, track in ((0.7, 1.0), (2.0, 0.0), (0.0, 0.5)):
        h, g = condense(a, b, c0, cg, T, 0.3, q, rate=rate, track=track)
        u = rng.normal(size=T)
        const = brute_rate_cost(a, b, c0, cg, np.zeros(T), 0.3, q, rate, track)
        assert 0.5 * u @ h @ u + g @ u + const == pytest.approx(
            brute_rate_cost(a, b, c0, cg, u, 0.3, q, rate, track), rel=1e-10)
    d = rng.normal(size=K) * 0.2  # a constant disturbance in the model (offset-free MPC)
    for rate, track in ((0.0, 1.0), (0.7, 1.0), (2.0, 0.0)):
        h, g = condense(a, b, c0, cg, T, 0.3, q, rate=rate, track=track, d=d)
        u = rng.normal(size=T)
        const = brute_rate_cost(a, b, c0, cg, np.zeros(T), 0.3, q, rate, track, d)
        assert 0.5 * u @ h @ u + g @ u + const == pytest.approx(
            brute_rate_cost(a, b, c0, cg, u, 0.3, q, rate, track, d), rel=1e-10)
    h0, g0 = condense(a, b, c0, cg, T, 0.3, q)  # rate 0, track 1: the paper's cost, as before
    h1, g1 = condense(a, b, c0, cg, T, 0.3, q, rate=0.0, track=1.0)
    assert np.array_equal(h0, h1) and np.array_equal(g0, g1)


def test_mpc_config_refuses_a_cost_of_the_input_alone():
    from taichi_cfd.config import ConfigError

    with pytest.raises(ConfigError, match="nothing to minimise"):
        MPCConfig(rate=0.0, track=0.0)
    with pytest.raises(ConfigError, match="mpc.rate"):
        MPCConfig(rate=-1.0)


@pytest.mark.parametrize("plugin", PLUGINS)
def test_unconstrained_solution_matches_the_closed_form(plugin):
    a, b, c0, cg = system()
    h, g = condense(a, b, c0, cg, T, 0.05)
    closed = -np.linalg.solve(h, g)  # U* = -H^-1 g
    s = BoxQP(T, 10 * np.abs(closed).max() + 1, plugin).solve(h, g)
    assert s.ok, s.status
    assert np.max(np.abs(s.u - closed)) < 1e-6


@pytest.mark.parametrize("plugin", PLUGINS)
def test_bound_is_respected_and_plugins_agree(plugin):
    a, b, c0, cg = system(2)
    h, g = condense(a, b, 5 * c0, cg, T, 1e-3)
    u_max = 0.25 * np.abs(np.linalg.solve(h, g)).max()
    ref = BoxQP(T, u_max, "qpoases").solve(h, g)
    s = BoxQP(T, u_max, plugin).solve(h, g)
    assert s.ok and np.max(np.abs(s.u)) <= u_max * (1 + 1e-9)
    assert np.any(np.abs(ref.u) >= u_max * (1 - 1e-9))  # the bound is active
    assert np.max(np.abs(s.u - ref.u)) < 1e-6


def test_the_fixed_hessian_qp_takes_the_interior_minimiser_and_the_solver_at_the_bound():
    a, b, c0, cg = system(2)
    h, g_small = condense(a, b, c0, cg, T, 1e-3)
    u_max = 1.5 * np.abs(np.linalg.solve(h, g_small)).max()  # U* inside the box for c0, outside for 5 c0
    qp = FixedBoxQP(h, u_max)
    inside = qp.solve(g_small)
    assert inside.ok and inside.iterations == 0 and inside.status.startswith("interior") and qp.interior == 1
    assert np.max(np.abs(inside.u - BoxQP(T, u_max, "qpoases").solve(h, g_small).u)) < 1e-9
    g_big = condense(a, b, 5 * c0, cg, T, 1e-3)[1]
    at_bound, ref = qp.solve(g_big), BoxQP(T, u_max, "qpoases").solve(h, g_big)
    assert at_bound.ok and qp.interior == 1 and np.any(np.abs(at_bound.u) >= u_max * (1 - 1e-9))
    assert np.max(np.abs(at_bound.u - ref.u)) < 1e-9
    with pytest.raises(np.linalg.LinAlgError):
        FixedBoxQP(-h, u_max)  # not positive definite


def test_warm_start_gives_the_same_answer():
    a, b, c0, cg = system(3)
    h, g = condense(a, b, 4 * c0, cg, T, 1e-2)
    qp = BoxQP(T, 0.5, "qpoases")
    cold = qp.solve(h, g).u
    warm = qp.solve(h, g, u0=np.roll(cold, -1)).u
    assert np.max(np.abs(cold - warm)) < 1e-9


def test_failed_solve_gives_zero_input_and_a_status():
    a, b, c0, cg = system()
    h, g = condense(a, b, c0, cg, T, 0.1)
    s = BoxQP(T, 0.5, "qpoases").solve(h * np.nan, g)
    assert not s.ok and np.all(s.u == 0) and s.status


def test_hpipm_is_refused_with_the_reason():
    from taichi_cfd.config import ConfigError

    with pytest.raises(ConfigError, match="stage-wise"):
        MPCConfig(plugin="hpipm")


def test_qpoases_keeps_no_state_between_solves():
    """A resumed closed loop must repeat an uninterrupted one bit for bit: the same QP solved after
    another one equals it solved first, on a fresh solver."""
    a, b, c0, cg = system(4)
    h1, g1 = condense(a, b, 6 * c0, cg, T, 1e-3)
    h2, g2 = condense(a, b, -3 * c0, cg, T, 1e-3)
    used = BoxQP(T, 0.2, "qpoases")
    used.solve(h1, g1)
    after = used.solve(h2, g2, u0=np.full(T, 0.1)).u
    fresh = BoxQP(T, 0.2, "qpoases").solve(h2, g2, u0=np.full(T, 0.1)).u
    assert np.array_equal(after, fresh)


def test_input_weight_known_answers_and_latent_scale_invariance():
    a, b, c0, cg = system(3)
    assert input_weight(b, 2.0, "step") == pytest.approx(2.0 * b @ b)
    q = np.diag(np.arange(1.0, K + 1))
    assert input_weight(b, 2.0, "field", q) == pytest.approx(2.0 * np.sum(np.arange(1.0, K + 1) * b * b))
    # c -> s c (b, c0, c_goal with it; Q -> Q / s^2): the same inputs under either scale
    for scale in ("step", "field"):
        sols = []
        for s in (1.0, 7.0):
            qs = q / s ** 2 if scale == "field" else None
            r = input_weight(s * b, 0.5, scale, qs)
            h, g = condense(a, s * b, s * c0, s * cg, T, r, qs)
            sols.append(np.linalg.solve(h, -g))
        assert np.allclose(sols[0], sols[1], rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="step or field"):
        input_weight(b, 1.0, "unit")


def test_field_scale_is_invariant_under_a_change_of_latent_coordinates():
    """c -> M c (A -> M A M^-1, B -> M B, Q -> M^-T Q M^-1): the same QP, so the same inputs; with
    Q = I the weighted condensed QP is the plain one."""
    a, b, c0, cg = system(4)
    rng = np.random.default_rng(5)
    m = rng.normal(size=(K, K)) + 3 * np.eye(K)
    mi = np.linalg.inv(m)
    q = np.diag(rng.uniform(0.5, 2.0, K))
    h1, g1 = condense(a, b, c0, cg, T, input_weight(b, 0.7, "field", q), q)
    q2 = mi.T @ q @ mi
    h2, g2 = condense(m @ a @ mi, m @ b, m @ c0, m @ cg, T, input_weight(m @ b, 0.7, "field", q2), q2)
    assert np.allclose(h1, h2, rtol=1e-8) and np.allclose(g1, g2, rtol=1e-8, atol=1e-10)
    hp, gp = condense(a, b, c0, cg, T, 0.3)
    hq, gq = condense(a, b, c0, cg, T, 0.3, np.eye(K))
    assert np.allclose(hp, hq) and np.allclose(gp, gq)
    assert input_weight(b, 0.7, "field", np.eye(K)) == pytest.approx(input_weight(b, 0.7, "step"))
    with pytest.raises(ValueError, match="decoder's metric"):
        input_weight(b, 1.0, "field")


def test_a_cost_on_the_leading_coordinates_gives_the_full_condensing_s_matrices_from_their_rows_alone():
    """qp_parts(out=m): Q weighing the first m coordinates only, every product formed on those rows
    (``output_matrices``) - the full condensing's H, L, l, D to round-off, tracking, rate and disturbance; the
    simulated cost of a plan agrees; a Q that weighs other coordinates is refused."""
    from mpc.qp import qp_parts

    a, b, c0, cg = system(5)
    m, rng = 2, np.random.default_rng(6)
    w = rng.normal(size=(m, m))
    q = np.zeros((K, K))
    q[:m, :m] = w @ w.T + np.eye(m)
    full = qp_parts(a, b, cg, T, 0.3, q, rate=0.7, track=1.2)
    rows = qp_parts(a, b, cg, T, 0.3, q, rate=0.7, track=1.2, out=m)
    for x, y in zip(full, rows):
        np.testing.assert_allclose(y, x, rtol=1e-10, atol=1e-10 * np.abs(x).max())
    d, u = rng.normal(size=K) * 0.1, rng.normal(size=T)
    h, lin, off, dist = rows
    g = lin @ c0 + off + dist @ d
    const = brute_rate_cost(a, b, c0, cg, np.zeros(T), 0.3, q, 0.7, 1.2, d)
    assert 0.5 * u @ h @ u + g @ u + const == pytest.approx(brute_rate_cost(a, b, c0, cg, u, 0.3, q, 0.7, 1.2, d),
                                                           rel=1e-9)
    with pytest.raises(ValueError, match="past the first 2"):
        qp_parts(a, b, cg, T, 0.3, q + np.eye(K), out=m)


def test_the_terminal_cost_makes_the_unconstrained_mpc_the_lqr_whatever_the_horizon():
    """mpc.terminal: P from ``riccati_terminal`` solves the DARE (residual ~0) of an unstable oscillator; with
    x_T'(P - Q)x_T closing the horizon (whose last stage already weighs x_T by Q) the unconstrained MPC's first input is python-control's dlqr gain for T = 1, 3
    and 12, the closed loop's poles inside the unit circle; and the cost with a goal and a disturbance equals
    the one simulated."""
    import control

    from mpc.qp import qp_parts, riccati_terminal, terminal_parts

    th = 0.4
    a = 1.08 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])  # growing 8 % a step
    b, q, r = np.array([0.3, 0.1]), np.diag([1.0, 0.5]), 0.7
    p = riccati_terminal(a, b, q, r)
    resid = a.T @ p @ a - a.T @ p @ np.outer(b, b) @ p @ a / (r + b @ p @ b) + q - p
    assert np.abs(resid).max() < 1e-10 * np.abs(p).max()
    k_lqr = control.dlqr(a, b[:, None], q, np.array([[r]]))[0][0]
    assert np.abs(np.linalg.eigvals(a - np.outer(b, k_lqr))).max() < 1
    zero = np.zeros(2)
    for horizon in (1, 3, 12):
        h, lin, off, dist = (x + y for x, y in zip(qp_parts(a, b, zero, horizon, r, q),
                                                   terminal_parts(a, b, zero, horizon, p - q)))
        k_mpc = np.linalg.solve(h, lin)[0]  # u_0 = -e_1' H^-1 L x_0
        assert np.allclose(k_mpc, k_lqr, rtol=1e-8, atol=1e-10), (horizon, k_mpc, k_lqr)
    # the terminal term of the cost by hand: (x_T - g)'P(x_T - g), x_T = A^T x0 + sum A^{T-1-t} (b u_t + d)
    rng = np.random.default_rng(0)
    x0, g, d, u, horizon = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2), rng.normal(size=4), 4
    ht, lt, ot, dt = terminal_parts(a, b, g, horizon, p)
    x = x0.copy()
    for t in range(horizon):
        x = a @ x + b * u[t] + d
    want = (x - g) @ p @ (x - g)
    # the quadratic 0.5 u'Hu + (L x0 + l + D d)'u + const: its u-dependent part matched, const from u = 0
    x_free = np.linalg.matrix_power(a, horizon) @ x0 + sum(np.linalg.matrix_power(a, i) @ d for i in range(horizon))
    const = (x_free - g) @ p @ (x_free - g)
    assert np.isclose(0.5 * u @ ht @ u + (lt @ x0 + ot + dt @ d) @ u + const, want, rtol=1e-10)
    with pytest.raises(ValueError, match="Riccati"):  # an unstable mode the input cannot reach
        riccati_terminal(np.diag([1.2, 0.5]), np.array([0.0, 1.0]), np.eye(2), 1.0)
