"""One project config: every section of a koop TOML file, read once and validated on load.

    [flow] [solver] [observation] [sim] [forcing]   -> KoopConfig.sim      (taichi_cfd.config.Config)
    [model] [train] [eval]                          -> KoopConfig.learn    (learn.config.LearnConfig)
    [mpc] [pcontrol] [lqg] [probe_mpc]              -> KoopConfig.control  (mpc.config.ControlConfig)
    [campaign]                                      -> KoopConfig.campaign (checked by taichi_cfd.campaign.expand)

``--set section.field=value`` overrides apply before any section is built, so a bad value is
refused by the section it belongs to, with that section's message.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from learn.config import SECTIONS as LEARN_SECTIONS
from learn.config import LearnConfig
from mpc.config import SECTIONS as CONTROL_SECTIONS
from mpc.config import ControlConfig
from taichi_cfd.campaign import expand
from taichi_cfd.config import SECTIONS as SIM_SECTIONS
from taichi_cfd.config import Config, ConfigError, load_raw
from taichi_cfd.errors import path_arg, paths_arg

KNOWN = (*SIM_SECTIONS, *LEARN_SECTIONS, *CONTROL_SECTIONS, "campaign")


@dataclass(frozen=True)
class KoopConfig:
    sim: Config = field(default_factory=Config)
    learn: LearnConfig = field(default_factory=LearnConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    campaign: dict[str, Any] = field(default_factory=dict)
    """The [campaign] table as read (checked on load; ``taichi_cfd.campaign.expand`` turns it into episodes)."""


def load(path: str | Path | None = None, sets: list[str] | tuple[str, ...] | None = None,
         extra: tuple[str, ...] = ()) -> KoopConfig:
    """The file (defaults when ``path`` is None) with ``extra`` then ``sets`` applied, every section built."""
    if path is not None:
        path_arg(path, "load_config: path", "a TOML file")
    sets = paths_arg(sets or [], "load_config: sets", "--set entries like 'sim.snapshots=40'", empty_ok=True,
                     strings=True)
    raw = load_raw(path, [*extra, *sets])
    unknown = sorted(set(raw) - set(KNOWN))
    if unknown:
        raise ConfigError(f"unknown config section(s) {unknown}; known: {sorted(KNOWN)}")
    if "campaign" in raw:
        expand(raw["campaign"])
    return KoopConfig(Config.from_dict({k: v for k, v in raw.items() if k in SIM_SECTIONS}),
                      LearnConfig.from_dict({k: v for k, v in raw.items() if k in LEARN_SECTIONS}),
                      ControlConfig.from_dict({k: v for k, v in raw.items() if k in CONTROL_SECTIONS}),
                      raw.get("campaign", {}))
