"""koop_config: every section of a TOML file loaded once, each refused by its own section."""

from dataclasses import replace
from pathlib import Path

import pytest

from koop.config import KNOWN, load
from learn.config import LearnConfig
from mpc.config import ControlConfig
from taichi_cfd.config import Config, ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_one_load_builds_every_section_with_overrides_applied():
    k = load(ROOT / "configs" / "quick.toml", ["mpc.r=900", "train.epochs=3"], extra=("flow.re=45",))
    assert k.sim.flow.re == 45 and k.learn.train.epochs == 3 and k.control.mpc.r == 900
    assert len(k.campaign["episodes"]) == 7 and k.campaign["snapshots"] == 300
    d = load()  # no file: the built-in defaults
    assert d.sim == Config() and d.learn == LearnConfig() and d.control == ControlConfig() and d.campaign == {}


def test_unknown_section_names_every_known_one_and_bad_values_their_section(tmp_path):
    with pytest.raises(ConfigError, match="unknown config section") as e:
        load(None, ["nosuch.x=1"])
    for name in ("flow", "train", "mpc", "pcontrol", "campaign"):
        assert name in str(e.value) and name in KNOWN
    with pytest.raises(ConfigError, match="mpc"):
        load(None, ["mpc.horizon=0"])
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign]\nsnapshots = 10\n")
    with pytest.raises(ConfigError, match="no episodes"):  # the campaign table is checked on load too
        load(bad)


@pytest.mark.parametrize("re", [60, 80, 100])
def test_every_shipped_config_loads_and_each_re_config_is_the_quick_config_at_its_re(re):
    for path in sorted((ROOT / "configs").glob("*.toml")):
        if not path.name.startswith("study"):  # koop study recipes (tests/test_study.py), not project configs
            load(path)  # every section checked
    quick, other = load(ROOT / "configs" / "quick.toml"), load(ROOT / "configs" / f"re{re}.toml")
    assert other.sim.flow.re == re and quick.sim.flow.re == 50
    assert 0.55 < other.sim.flow.units.tau < 0.61  # stable: tau = 0.5 + 3 U cells / Re
    assert (other.learn, other.control) == (quick.learn, quick.control)
    assert replace(other.sim, flow=quick.sim.flow) == quick.sim
    assert other.campaign["episodes"] == quick.campaign["episodes"]
    assert other.campaign["initial"] == f"runs/start/shedding_re{re}.h5"