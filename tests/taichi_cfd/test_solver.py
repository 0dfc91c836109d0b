"""The Taichi solver: oracle comparison, known answers, boundary behaviour, divergence."""

import numpy as np
import pytest

from koop.benchmarks.numpy_lbm import NumpyLBM
from taichi_cfd.lattice import W
from taichi_cfd.solver import SimulationDiverged, Solver
from tests.helpers import small_dfg, small_unconfined

CASES = {
    "unconfined-trt-pressure": ("small_unconfined", ()),
    "unconfined-bgk-convective-compressible": ("small_unconfined", ("solver.collision='bgk'", "flow.outlet='convective'",
                                                                     "solver.equilibrium='compressible'")),
    "dfg-trt-noslip": ("small_dfg", ()),
    "unconfined-trt-scalar": ("small_unconfined", ("solver.lanes=1",)),  # the default blocks of 16 vs none
    # 80 rows in blocks of 12: the last block holds 8 nodes and 4 padding lanes
    "unconfined-trt-padded": ("small_unconfined", ("solver.lanes=12",)),
    "unconfined-trt-reference-kernel": ("small_unconfined", ("solver.kernel='reference'", "solver.lanes=4")),
}


def _oracle(precision, name, steps=300):
    maker, extra = CASES[name]
    cfg = {"small_unconfined": small_unconfined, "small_dfg": small_dfg}[maker](f"solver.precision='{precision}'", *extra)
    s = Solver(cfg)
    ref = NumpyLBM(cfg, s.get_state()["f"])
    for k in range(steps):
        u = 0.8 * np.sin(0.05 * k)  # input changed between steps
        s.set_input(u)
        ref.set_input(u)
        s.step(1)
        ref.step()
    return s, ref


@pytest.mark.parametrize("name", list(CASES))
def test_taichi_matches_numpy_oracle_fp64(taichi64, name):
    s, ref = _oracle("fp64", name)
    np.testing.assert_allclose(s.get_state()["f"], ref.f, rtol=0, atol=1e-13)
    fx, fy, tz = ref.force
    u = s.units
    np.testing.assert_allclose(s.forces(), (u.force_coefficient(fx), u.force_coefficient(fy), u.torque_coefficient(tz)),
                               rtol=1e-10)


@pytest.mark.parametrize("name", list(CASES))
def test_taichi_matches_numpy_oracle_fp32_roundoff(taichi, name):
    s, ref = _oracle("fp32", name)
    # 300 steps of fp32 round-off (eps = 6e-8) on populations of order 0.1-0.4
    np.testing.assert_allclose(s.get_state()["f"], ref.f, rtol=0, atol=5e-6)


@pytest.mark.parametrize("precision,atol", [("fp64", 1e-13), ("fp32", 5e-6)])
def test_one_thread_steps_to_each_check_in_one_launch_and_matches_the_oracle(precision, atol, monkeypatch):
    """solver.threads = 1 on the CPU: the steps up to the next divergence check run as one serial launch
    (Kernels.step_pairs), to the numpy oracle's populations and forces (the input held 10 steps at a
    time); a run split at other points, and the same run with a launch per pair of steps (the path of
    more threads), give the same bits."""
    from taichi_cfd.runtime import ensure_taichi
    ensure_taichi("cpu", threads=2, precision=precision)
    cfg = small_unconfined(f"solver.precision='{precision}'", "solver.threads=1")
    s = Solver(cfg)
    launches = []
    kernel = s.kernels.step_pairs
    monkeypatch.setattr(s.kernels, "step_pairs", lambda *a: (launches.append(a[-1]), kernel(*a))[1])
    ref = NumpyLBM(cfg, s.get_state()["f"])
    for k in range(30):
        u = 0.8 * np.sin(0.5 * k)
        s.set_input(u)
        ref.set_input(u)
        s.step(10)
        for _ in range(10):
            ref.step()
    assert launches == [5] * 30  # 10 steps, no check between: five pairs in one launch each
    np.testing.assert_allclose(s.get_state()["f"], ref.f, rtol=0, atol=atol)
    fx, fy, tz = ref.force
    u = s.units
    np.testing.assert_allclose(s.forces(), (u.force_coefficient(fx), u.force_coefficient(fy), u.torque_coefficient(tz)),
                               rtol=1e-10 if precision == "fp64" else 1e-3)
    a, b, c = Solver(cfg), Solver(cfg), Solver(cfg)
    c.serial = False  # a launch per pair, as with solver.threads > 1
    for x in (a, b, c):
        x.set_input(0.3)
    a.step(2 * s._check_steps + 10)  # past two checks: launches end at them
    c.step(2 * s._check_steps + 10)
    for n in (4, 6, s._check_steps, s._check_steps):
        b.step(n)
    assert np.array_equal(a.get_state()["f"], b.get_state()["f"])
    assert np.array_equal(a.get_state()["f"], c.get_state()["f"])
    assert np.array_equal(a.get_state()["force"], c.get_state()["force"])


def test_paired_steps_equal_single_steps(taichi):
    cfg = small_unconfined()
    a, b = Solver(cfg), Solver(cfg)
    a.set_input(0.3)
    b.set_input(0.3)
    a.step(10)
    for _ in range(10):
        b.step(1)
    assert np.array_equal(a.get_state()["f"], b.get_state()["f"])


def test_poiseuille_profile_and_pressure_gradient(taichi):
    """The DFG channel without cylinder keeps u = 6 U y (H - y) / H^2 with dp/dx = -12 rho nu U / H^2."""
    s = Solver(small_dfg("flow.cylinder=false", "flow.re=2"))
    s.advance(40.0)  # the pressure gradient is set up by acoustic waves that must die out
    rho, ux, _ = s.fields()
    u = s.units
    H = s.ny  # lattice units: the walls lie half-way outside the outer rows
    y = np.arange(H) + 0.5
    exact = 6 * u.u_lu * y * (H - y) / H**2
    np.testing.assert_allclose(ux[150], exact, atol=0.01 * exact.max())
    x = np.arange(50, 171)
    dpdx = np.polyfit(x, rho[x].mean(axis=1) / 3, 1)[0]  # p = rho c_s^2
    assert dpdx == pytest.approx(-12 * u.nu_lu * u.u_lu / H**2, rel=0.02)


@pytest.mark.parametrize("u", [1.0, -1.0])
def test_steady_rotation_gives_magnus_lift(taichi, u):
    """Counter-clockwise rotation (u > 0) in a flow along +x: lift is negative (Morton et al. 2018; u = Omega D / U)."""
    s = Solver(small_unconfined("flow.re=20"))
    s.set_input(u)
    cl = []
    for _ in range(40):
        s.advance(0.5)
        cl.append(s.forces()[1])
    cl_mean = np.mean(cl[-20:])
    cm = s.forces()[2]
    assert np.sign(cl_mean) == -np.sign(u) and abs(cl_mean) > 0.3
    assert np.sign(cm) == -np.sign(u)  # the fluid resists the rotation


def test_input_takes_effect_on_the_next_step(taichi):
    s = Solver(small_unconfined())
    s.step(50)
    s.set_input(2.0)
    s.step(1)
    t1 = s.forces()[2]
    s.set_input(-2.0)
    s.step(1)
    assert t1 < 0 < s.forces()[2]


def test_divergence_stops_with_step_and_cause(taichi):
    s = Solver(small_unconfined())
    state = s.get_state()
    state["f"][:, 60, 40] = np.nan
    s.set_state(state)
    with pytest.raises(SimulationDiverged, match=r"step \d+ .*NaN"):
        s.advance(2.0)


def test_uniform_stream_without_cylinder_stays_uniform(taichi):
    s = Solver(small_unconfined("flow.cylinder=false"))
    s.advance(5.0)
    rho, ux, uy = s.fields()
    # exact up to fp32 round-off accumulated over 500 steps
    np.testing.assert_allclose(ux, s.units.u_lu, atol=1e-5)
    np.testing.assert_allclose(uy, 0, atol=1e-5)
    np.testing.assert_allclose(rho, 1, atol=1e-5)


def test_blocked_kernel_equals_reference_kernel_to_roundoff(taichi):
    """The blocked SIMD kernel against the earlier scalar-layout kernel: populations and forces
    after 50 steps with the cylinder rotating (and the rotation changing)."""
    new = Solver(small_unconfined("solver.lanes=12"))
    old = Solver(small_unconfined("solver.kernel='reference'", "solver.lanes=4"))
    old.set_state(new.get_state())
    for k in range(50):
        u = 0.6 + 0.3 * np.sin(0.1 * k)
        new.set_input(u)
        old.set_input(u)
        new.step(1)
        old.step(1)
    # fp32 round-off: the kernels sum the equilibrium's terms in different orders (seen: 1.3e-6
    # after 50 steps); the oracle tests hold each within 5e-6 of numpy over 300 steps
    np.testing.assert_allclose(new.get_state()["f"], old.get_state()["f"], rtol=0, atol=5e-6)
    np.testing.assert_allclose(new.forces(), old.forces(), rtol=1e-4, atol=1e-6)


def test_state_moves_between_kernels_and_padding_stays_at_rest(taichi):
    """get_state / set_state speak (Q, nx, ny) whatever the layout; the padding lanes of the
    blocked layout hold the rest state however long the run."""
    s = Solver(small_unconfined("solver.lanes=12"))
    s.set_input(0.8)
    s.step(40)
    st = s.get_state()
    assert st["f"].shape == (9, s.nx, s.ny)
    pad = s.f[s.cur].to_numpy()[:, :, -1, 80 - 72:]  # the last block holds rows 72..79, then 4 padding lanes
    np.testing.assert_allclose(pad, np.broadcast_to(np.array(W, np.float32)[:, None, None], pad.shape), atol=1e-7)
    r = Solver(small_unconfined("solver.kernel='reference'", "solver.lanes=4"))
    r.set_state(st)
    assert np.array_equal(r.get_state()["f"], st["f"])
    np.testing.assert_allclose(r.forces(), s.forces(), rtol=1e-12)


@pytest.mark.parametrize("sets", [(), ("solver.collision='bgk'", "solver.equilibrium='compressible'")])
def test_numba_reference_is_the_same_bulk_update(sets):
    """koop bench solver's compiled reference does the numpy oracle's update on every fluid node."""
    pytest.importorskip("numba")
    from koop.benchmarks.numba_lbm import NumbaBulk
    from taichi_cfd.geometry import CellKind

    cfg = small_unconfined(*sets)
    rng = np.random.default_rng(0)
    ref = NumpyLBM(cfg)
    f = (np.array(W)[:, None, None] * (1 + 0.05 * rng.standard_normal(ref.f.shape))).astype(np.float32)
    ref = NumpyLBM(cfg, f.copy())
    ref.step()
    nb = NumbaBulk(cfg, f.copy())  # its constructor runs one step to compile: start again
    nb.a[:], nb.b[:] = f, f
    nb.step()
    fluid = ref.geometry.kind == CellKind.FLUID
    np.testing.assert_allclose(nb.f[:, fluid], ref.f[:, fluid], rtol=0, atol=1e-6)
