"""Configs are validated on load; bad ones are refused with a message that says what to change."""

import dataclasses

import pytest

from taichi_cfd.config import Config, ConfigError, apply_overrides, load_config, parse_override


def test_defaults_are_the_documented_case():
    cfg = load_config("configs/quick.toml")
    u = cfg.flow.units
    assert cfg.flow.re == 50 and cfg.flow.cells_per_d == 20
    assert u.tau == pytest.approx(0.62) and u.steps_per_tc == pytest.approx(200)
    assert cfg.flow.blockage == pytest.approx(1 / 14)
    assert cfg.observation.nx == 128 and cfg.observation.ny == 64  # half the paper's grid, same extent
    paper = load_config("configs/paper.toml")
    assert paper.observation.nx == 256 and paper.observation.ny == 128  # the paper's 128 x 256


def test_config_is_frozen():
    cfg = load_config(None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.flow.re = 10


@pytest.mark.parametrize("override,message", [
    (["flow.re=2000"], r"tau = 0\.50.* is unstable.*lower flow\.re"),
    (["flow.u_lattice=0.2", "solver.collision='bgk'", "flow.re=1000"], r"unstable.*trt"),
    (["flow.u_lattice=0.6"], r"Mach number .* > 0\.3"),
    (["flow.cells_per_d=6"], r"at least 8"),
    (["flow.x_min=-0.2"], r"cylinder .* must lie inside"),
    (["flow.case='dfg'", "flow.cells_per_d=25"], r"multiple of 10"),
    (["observation.x_max=30"], r"observation grid .* leaves the domain"),
    (["observation.probes=[[0.1, 0.1]]"], r"inside the cylinder"),
    (["observation.probes=[[40.0, 0.0]]"], r"outside the domain"),
    (["observation.channels=['rho', 'temperature']"], r"not one of"),
    (["flow.reynolds=50"], r"unknown field.*\[flow\]"),
    (["solver.collision='mrt'"], r"not one of bgk, trt"),
])
def test_bad_configs_are_refused_with_a_fix(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config("configs/quick.toml", override)


def test_override_parsing():
    assert parse_override("flow.re=45") == ("flow", "re", 45)
    assert parse_override("solver.collision=bgk") == ("solver", "collision", "bgk")
    assert parse_override("observation.probes=[[1, 0.5]]") == ("observation", "probes", [[1, 0.5]])
    with pytest.raises(ConfigError, match="section.field=value"):
        parse_override("re=45")
    assert apply_overrides({"flow": {"re": 50}}, ["flow.re=45"])["flow"]["re"] == 45


def test_set_overrides_go_through_validation_and_round_trip():
    cfg = load_config("configs/quick.toml", ["flow.re=45", "solver.precision=fp64"])
    assert cfg.flow.re == 45 and cfg.solver.precision == "fp64"
    again = Config.from_dict(cfg.to_dict())
    assert again == cfg


def test_unknown_section_and_missing_file():
    with pytest.raises(ConfigError, match="unknown config section"):
        load_config(None, ["trian.epochs=3"])
    with pytest.raises(ConfigError, match="not found"):
        load_config("configs/nope.toml")


def test_replace_fields_equals_the_file_route_and_refuses_like_it(tmp_path):
    """A campaign episode built by dataclasses.replace is the config the same changes give when
    written into the file (every episode of configs/quick.toml), and a bad change is refused
    naming its field, as --set would."""
    import json

    from taichi_cfd.campaign import expand
    from taichi_cfd.config import SECTIONS, load_raw, replace_fields

    raw = load_raw("configs/quick.toml")
    base = Config.from_dict({k: v for k, v in raw.items() if k in SECTIONS})
    specs = expand(raw["campaign"])
    assert len(specs) == 7
    start = tmp_path / "start.h5"  # sim.initial must name a file; its content is not read here
    start.write_bytes(b"")
    for s in specs:
        changes = {**s.changes, "sim.initial": str(start)}
        sets = [f"{k}={json.dumps(v)}" for k, v in changes.items()]
        via_file = Config.from_dict({k: v for k, v in apply_overrides(raw, sets).items() if k in SECTIONS})
        assert replace_fields(base, changes) == via_file, s.name
    assert replace_fields(base, {}) == base
    for changes, phrase in (({"flow.nosuch": 1}, "unknown field\\(s\\) \\['nosuch'\\] in \\[flow\\]"),
                            ({"nosuch.x": 1}, "expected section.field"),
                            ({"sim.snapshots": 5.5}, "sim.snapshots = 5.5 must be a whole number"),
                            ({"flow.re": float("nan")}, "finite"),
                            ({"forcing.kind": "wobble"}, "forcing.kind"),
                            ({"flow.re": 5000.0}, "unstable")):  # the cross-section check runs too
        with pytest.raises(ConfigError, match=phrase):
            replace_fields(base, changes)


@pytest.mark.parametrize("override,message", [
    (["observation.noise_snr=-1"], r"observation\.noise_snr = -1.* >= 0"),
    (["observation.noise_snr=inf"], r"observation\.noise_snr = inf must be a finite number"),
    (["observation.noise_seed=-2"], r"observation\.noise_seed = -2 must be a whole number >= 0"),
    (["observation.pressure=[0, nan]"], r"observation\.pressure entry nan must be a finite angle"),
    (["observation.pressure=[0, 'top']"], r"observation\.pressure entry 'top' must be a finite angle"),
    (["observation.pressure=90"], r"observation\.pressure = 90: give a list of angles"),
    (["observation.pressure=[0]", "flow.cylinder=false"], r"needs flow\.cylinder = true"),
])
def test_bad_sensor_settings_are_refused_in_one_line(override, message):
    with pytest.raises(ConfigError, match=message) as e:
        load_config("configs/tiny.toml", override)
    assert "\n" not in str(e.value)


def test_sensor_fields_default_to_nothing_and_leave_the_config_json_as_before():
    cfg = load_config("configs/tiny.toml")
    o = cfg.observation
    assert o.pressure == () and o.noise_snr == 0 and o.noise_seed == 0
    assert not {"pressure", "noise_snr", "noise_seed"} & set(cfg.to_dict()["observation"])  # the JSON of old files
    assert Config.from_dict(cfg.to_dict()) == cfg
    on = load_config("configs/tiny.toml", ["observation.pressure=[0, 90.5, 180]", "observation.noise_snr=10",
                                            "observation.noise_seed=3"])
    assert on.observation.pressure == (0.0, 90.5, 180.0) and on.observation.noise_snr == 10.0
    assert Config.from_dict(on.to_dict()) == on  # round trip through the episode file's JSON
