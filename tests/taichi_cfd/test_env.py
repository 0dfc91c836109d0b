"""The Gymnasium environment: the API checker, a vector of two, and the same flow as koop pcontrol."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from typer.testing import CliRunner  # noqa: E402

from cli import app  # noqa: E402
from taichi_cfd.datafile import open_episode  # noqa: E402

TINY_SETS = ("sim.warmup_min=10", "sim.warmup_max=12")


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    d = tmp_path_factory.mktemp("env")
    r = CliRunner().invoke(app, ["sim", "--config", "configs/tiny.toml", "--out", str(d / "start.h5"), "--snapshots", "4",
                                 "--set", "sim.warmup_min=20", "--set", "sim.warmup_max=30", "--quiet"])
    assert r.exit_code == 0, r.output
    return d / "start.h5"


def make(start, **kw):
    import taichi_cfd.env  # noqa: F401  registers koop/Cylinder-v0

    return gym.make("koop/Cylinder-v0", config="configs/tiny.toml", start=str(start), max_episode_steps=6, **kw)


def test_env_passes_the_gymnasium_checker(start):
    from gymnasium.utils.env_checker import check_env

    env = make(start)
    check_env(env.unwrapped, skip_render_check=True)
    x, info = env.reset(seed=1)
    assert x.dtype == np.float32 and x.shape == env.observation_space.shape
    x, r, term, trunc, info = env.step(np.array([0.3], np.float32))
    assert r <= 0 and not term and {"t", "cd", "cl", "residual"} <= set(info)
    for _ in range(5):
        *_, term, trunc, _ = env.step(env.action_space.sample())
    assert trunc  # max_episode_steps


@pytest.mark.parametrize("obs,shape", [("forces", (2,)), ("snapshot", (4, 32, 64))])
def test_observation_kinds(start, obs, shape):
    env = make(start, obs=obs, reward="residual")
    x, _ = env.reset(seed=0)
    assert x.shape == shape
    x, r, *_ = env.step(np.zeros(1, np.float32))
    assert np.isfinite(r) and r < 0


def test_async_vector_env_with_two_environments(start):
    import taichi_cfd.env  # noqa: F401

    # spawn, not fork: a forked child would inherit the parent's Taichi runtime threads
    vec = gym.vector.AsyncVectorEnv([lambda: make(start) for _ in range(2)], context="spawn")
    try:
        x, _ = vec.reset(seed=[1, 2])
        assert x.shape == (2, 22)
        x, r, term, trunc, _ = vec.step(np.zeros((2, 1), np.float32))
        assert r.shape == (2,) and np.all(np.isfinite(r))
    finally:
        vec.close()


def test_p_law_through_the_env_gives_the_pcontrol_lift_history(start, tmp_path):
    r = CliRunner().invoke(app, ["pcontrol", "--probe", "d*", "--gain", "0.4", "--steps", "8", "--start", str(start),
                                 "--config", "configs/tiny.toml", "--out", str(tmp_path / "p"), "--quiet"])
    assert r.exit_code == 0, r.output
    with open_episode(tmp_path / "p" / "episode.h5") as ep:
        cl_ref, u_ref = ep.cl.copy(), ep.u.copy()
    env = make(start, probes=((1.32, 0.02), (2.14, 0.02), (3.78, 0.02)))
    x, info = env.reset(seed=0, options={"phase": 0})
    cl, us = [info["cl"]], []
    for _ in range(7):
        u = float(np.clip(0.4 * info["probes"][1, 1], -0.42, 0.42))  # u = K v(d*) / U
        us.append(u)
        x, _, _, _, info = env.step(np.array([u]))
        cl.append(info["cl"])
    assert np.array_equal(np.array(us), u_ref[:7])
    assert np.array_equal(np.array(cl), cl_ref[:8])


def test_xdmf_index_points_into_the_episode_file(tmp_path):
    """koop sim with full fields, then koop show --xdmf: the XML has one grid per snapshot with the
    right time, the channel names and shapes, and its HDF references exist with those shapes."""
    import xml.etree.ElementTree as ET

    import h5py

    out = tmp_path / "e.h5"
    r = CliRunner().invoke(app, ["sim", "--config", "configs/tiny.toml", "--out", str(out), "--snapshots", "3",
                                 "--set", "sim.warmup_min=5", "--set", "sim.warmup_max=5",
                                 "--set", "sim.full_fields=true", "--quiet"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["show", str(out), "--out", str(tmp_path), "--no-gif", "--xdmf"])
    assert r.exit_code == 0, r.output
    root = ET.parse(tmp_path / "e.xdmf").getroot()
    obs, lattice = root.find("Domain").findall("Grid")
    with open_episode(out) as ep:
        times, channels, shape = ep.t.copy(), ep.channels, ep.snapshots.shape
    frames = obs.findall("Grid")
    assert [float(g.find("Time").get("Value")) for g in frames] == pytest.approx(list(times))
    assert [a.get("Name") for a in frames[1].findall("Attribute")] == channels
    assert frames[0].find("Topology").get("Dimensions") == f"1 {shape[2]} {shape[3]}"  # z y x: the x-y plane
    assert [a.get("Name") for a in lattice.findall("Grid")[0].findall("Attribute")] == ["u", "v", "p", "vorticity"]
    with h5py.File(out) as f:
        for grid in (frames[2], lattice.findall("Grid")[2]):
            slab = grid.find("Attribute").find("DataItem")
            start = [int(v) for v in slab.findall("DataItem")[0].text.split()[:4 if grid in frames else 3]]
            ref = slab.findall("DataItem")[1]
            name = ref.text.split(":")[1]
            assert ref.text.split(":")[0] == "e.h5" and tuple(f[name].shape) == tuple(int(v) for v in ref.get("Dimensions").split())
            assert start[0] == 2  # the third snapshot
        assert f["fields/u"].shape[1:] == (80, 131)  # the whole tiny lattice, (ny, nx)


def test_vtk_xdmf_reader_opens_the_index_in_the_x_y_plane_with_the_hdf5_data(tmp_path):
    """The reader ParaView uses (vtkXdmfReader): the observation grid is W x H x 1 at (x_min, y_min, 0),
    and its arrays at a time step equal the episode file's snapshot."""
    vtk = pytest.importorskip("vtk", reason="the vtk wheel is not installed (pip install vtk)")
    from vtk.util.numpy_support import vtk_to_numpy

    out = tmp_path / "e.h5"
    r = CliRunner().invoke(app, ["sim", "--config", "configs/tiny.toml", "--out", str(out), "--snapshots", "3",
                                 "--set", "sim.warmup_min=5", "--set", "sim.warmup_max=5", "--quiet"])
    assert r.exit_code == 0, r.output
    assert CliRunner().invoke(app, ["show", str(out), "--out", str(tmp_path), "--no-gif", "--xdmf"]).exit_code == 0
    with open_episode(out) as ep:
        snaps, times, channels = ep.snapshots[...], ep.t.copy(), ep.channels
        x0, _, y0, _ = (float(v) for v in ep.attrs["grid_extent"])
    reader = vtk.vtkXdmfReader()
    reader.SetFileName(str(tmp_path / "e.xdmf"))
    reader.UpdateInformation()
    reader.UpdateTimeStep(float(times[2]))
    grid = reader.GetOutputDataObject(0)
    grid = grid.GetBlock(0) if grid.IsA("vtkMultiBlockDataSet") else grid
    n, c, h, w = snaps.shape
    assert grid.GetDimensions() == (w, h, 1)
    assert grid.GetOrigin()[:2] == pytest.approx((x0, y0)) and grid.GetOrigin()[2] == 0.0
    for ci, name in enumerate(channels):
        got = vtk_to_numpy(grid.GetPointData().GetArray(name)).reshape(h, w)  # x fastest
        np.testing.assert_array_equal(got, snaps[2, ci])


def test_bench_env_reports_rate_and_solver_share(start):
    r = CliRunner().invoke(app, ["bench", "env", "--config", "configs/tiny.toml", "--steps", "3", "--json"])
    assert r.exit_code == 0, r.output
    import json

    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["steps"] == 3 and d["steps_per_s"] > 0 and 0 < d["solver_fraction"] < 1


def test_actions_non_finite_refused_outside_the_box_clipped_with_one_warning(start):
    env = make(start).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], np.float32))
    with pytest.warns(UserWarning, match="outside the action space"):
        env.step(np.array([5.0], np.float32))
    assert env.runner.solver.u == pytest.approx(0.42)  # clipped to u_max
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second time: no warning
        env.step(np.array([-5.0], np.float32))


def test_unit_action_scale_is_the_symmetric_normalised_box(start):
    unit = make(start, action_scale="unit").unwrapped
    phys = make(start).unwrapped
    assert (unit.action_space.low[0], unit.action_space.high[0]) == (-1.0, 1.0)
    unit.reset(seed=0)
    phys.reset(seed=0)
    a = unit.step(np.array([0.5], np.float32))  # u = 0.5 u_max
    b = phys.step(np.array([0.21], np.float32))
    np.testing.assert_array_equal(a[0], b[0])
    with pytest.raises(ValueError, match="action_scale"):
        make(start, action_scale="percent")


def test_stable_baselines3_checks_the_env_and_ppo_learns_a_few_hundred_steps(start):
    """A real RL client: SB3's own env checker (no warning about the box with action_scale='unit')
    and PPO for 128 steps on the tiny flow."""
    import warnings

    pytest.importorskip("stable_baselines3", reason="stable-baselines3 is not installed (pip install -e '.[test]')")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    env = make(start, action_scale="unit")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, warn=True)
    assert not [w for w in caught if "symmetric" in str(w.message) or "normalized" in str(w.message)], \
        [str(w.message) for w in caught]
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=16, n_epochs=2, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    x, _ = env.reset(seed=3)
    a, _ = model.predict(x, deterministic=True)
    assert env.action_space.contains(np.asarray(a, np.float32))


def test_sensor_observation_is_the_configs_probes_and_pressure_with_the_episodes_noise(start):
    from taichi_cfd.observation import MeasurementNoise

    sets = ("observation.pressure=[0, 90, 180]", "observation.noise_snr=10", "observation.noise_seed=2")
    env = make(start, obs="sensors", probes="config", sets=sets).unwrapped
    o = env.cfg.observation
    assert env.observation_space.shape == (2 * len(o.probes) + 3,) and len(o.probes) == 3  # the config's, not the env's 11
    x, info = env.reset(seed=3)
    assert x.dtype == np.float32 and env.observation_space.contains(x)
    seen = np.concatenate([info["probes_noisy"].reshape(-1), info["pressure_noisy"]])
    np.testing.assert_allclose(x, seen.astype(np.float32))
    clean = np.concatenate([info["probes"].reshape(-1), info["pressure"]])
    assert 0 < np.abs(x - clean).max() < 6 / 10  # noise of sigma 1 / SNR = 0.1
    key = (env.runner.noise_key, env.runner.solver.it)  # the episode's noise model, keyed the same way
    np.testing.assert_array_equal(info["probes_noisy"], MeasurementNoise(10, 2)(info["probes"], 0, *key))
    x2, _ = env.reset(seed=3)
    assert np.array_equal(x, x2)  # same seed, same bits
    x3, _ = env.reset(seed=4)
    assert not np.array_equal(x, x3)
    y, r, term, trunc, info = env.step(np.zeros(1, np.float32))
    assert y.shape == x.shape and {"probes_noisy", "pressure_noisy"} <= set(info)
    with pytest.raises(ValueError, match="'config'"):
        make(start, probes="conf")
