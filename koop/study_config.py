"""The ``[study]`` section of a recipe file: every option of ``koop study``, frozen and checked on construction.

A recipe (e.g. configs/study.toml) is a TOML file holding one ``[study]`` table whose keys are this section's
fields (``aggregate_rounds``; the old spelling ``aggregate-rounds`` is read too). It is the place to read what a
study did: the command line keeps only ``--configs``, ``--set``, ``--out``, ``--starts``, ``--control-steps``
(``--steps``) and ``--seeds``, and one given there wins over the file's (``--set`` entries come after its ``set``).

    recipe = read_recipe("configs/study.toml")              # the [study] table, checked as a file
    c = StudyConfig.from_table(recipe, "configs/study.toml")  # every field checked, named on refusal
    run_study([(p, load(p, c.set)) for p in c.configs], c.out, **c.study_options())

Each field's line below is its help. The lever checks live in ``koop.study.StudyOptions`` and the demo's in
``koop.demo.DemoOptions``: this section hands them its values, so the Python API refuses what a recipe does.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taichi_cfd.errors import ConfigError

DEMO_FIELDS = ("goal", "starts", "control_steps", "validate_cells", "windows", "campaign_scale", "unforced_epochs",
               "baselines")  # each Re's demo.DemoOptions, in the order the study's summary.json records them
RUN_FIELDS = ("configs", "set", "out")  # what runs and where; the rest are koop.study.StudyOptions' fields
RANGES = ("sweep_x", "sweep_gain")  # number lists that may also be given as "start:stop:step"
EXAMPLES = {"configs": '["configs/re60.toml", "configs/re100.toml"]', "set": '["train.epochs=1"]',
            "aggregate_goals": '["base", "re45"]', "resolution": "[30]", "sweep_x": "[2.14, 3]",
            "sweep_gain": "[0.4, 0.8]", "aggregate_lr": "[0.001, 0.0005]", "probes": '["2.16,0.05", "3.29,0.05"]'}  # the rest: Reynolds numbers
AT_LEAST = {"starts": 1, "control_steps": 1, "windows": 1, "unforced_epochs": 1, "sweep_steps": 1, "seeds": 1,
            "expert_epochs": 0, "aggregate_rounds": 0, "near_base_snapshots": 2, "repeats": 1, "probe_rounds": 0}


@dataclass(frozen=True)
class StudyConfig:
    """One ``koop study``: the configs it runs, each Re's demo, the P-law map, the seeds, the levers and the checks."""

    configs: tuple[str, ...] = ("configs/re60.toml", "configs/re80.toml", "configs/re100.toml")
    """Config files, one per Reynolds number (--configs a.toml,b.toml)."""
    set: tuple[str, ...] = ()
    """section.field=value overrides applied to every config, before the command line's --set."""
    out: str = "runs/study"
    """The study folder, one demo folder per Re inside (--out)."""
    goal: str = "base"
    """The MPC's goal at each Re: "re45" (the Re 45 steady state, the paper's) or "base" (that Re's base flow)."""
    starts: int = 3
    """Start phases of every controller, spread over half a shedding period (--starts)."""
    control_steps: int = 400
    """Control intervals of each closed loop (--control-steps, --steps)."""
    validate_cells: int = 20
    """Cells per D of each demo's DFG 2D-1 check (a multiple of 10)."""
    windows: int = 10
    """Independent test windows of each demo's prediction check."""
    campaign_scale: float = 1.0
    """Fraction of each config's campaign the demo simulates and trains on, in (0, 10]."""
    unforced_epochs: int = 3
    """Epochs of each demo's unforced Deep Koopman model."""
    baselines: bool = False
    """Each demo also trains and evaluates the paper's baselines (Takeishi, Deep VBF) to Deep Koopman's update count."""
    baselines_re: tuple[float, ...] = ()
    """With baselines, the Reynolds numbers whose demo trains them ([]: every Re)."""
    sweep_x: tuple[float, ...] = (1.32, 2.14, 3.0, 3.78)
    """Sensor x / D of the P-law map: a list, or "start:stop:step" (stop included)."""
    sweep_gain: tuple[float, ...] = (0.2, 0.4, 0.8, 1.6)
    """Gains K of the P-law map: a list, or "start:stop:step"."""
    sweep_steps: int = 300
    """Control intervals of each map case."""
    seeds: int = 1
    """Training seeds of the forced Deep Koopman model at seed_re (1: the demo's own; more: train.seed + 1, ...)."""
    seed_re: tuple[float, ...] = (60.0, 100.0)
    """The Reynolds numbers that get the extra seeds."""
    lever_re: tuple[float, ...] = ()
    """The Reynolds numbers that get the levers' rows (expert_epochs, aggregate_rounds; []: every Re)."""
    expert_epochs: int = 0
    """Epochs of fine-tuning the forced Deep Koopman model with the best P-law's runs in its data (0: no such row)."""
    aggregate_rounds: int = 0
    """Rounds of data aggregation in closed loop: MPC, add its episode, fine-tune or refit (0: no such row)."""
    aggregate_lr: tuple[float, ...] = ()
    """Learning rates of the rounds' fine-tune, each a branch of rounds, the best picked per seed ([]: train.lr)."""
    aggregate_model: str = "koopman"
    """The model the rounds start from: "koopman" (each seed's, fine-tuned) or "hdmd" (DMD on time delays, refitted)."""
    aggregate_goals: tuple[str, ...] = ()
    """Goals of the rounds' MPC runs, each a branch ("re45", "base"; []: goal); the picked round runs with goal."""
    aggregate_mpc: str = "config"
    """The MPC the picked round runs with from every phase: "config" (the config's) or "rounds" (its rounds')."""
    aggregate_expert: bool = False
    """The rounds' data also hold the best P-law's runs (a row of its own)."""
    aggregate_weight: int = 1
    """Times each round's MPC episode stands in the rounds' data, 1..100."""
    aggregate_dither: float = 0.0
    """> 0: each round's MPC also runs with a seeded dither in [-e, e] (mpc.dither) and that run joins the data; the plain run scores the round."""
    bound: float | None = None
    """A second, labelled table with every controller within |u| <= bound (leave it out: none)."""
    centre: bool = False
    """The rounds' delay model is fitted about the Re's base flow (train.centre; needs goal "base", aggregate_model "hdmd")."""
    repeats: int = 1
    """Independent repeats of the aggregation, each from its own held-out start, picked and reported alone, 1..10."""
    held_out: bool = False
    """The rounds run from a start no reported phase uses (repeat j: lead (2 j + 1) T / (4 N) after the start file)."""
    same_data: bool = False
    """A row of the demo's Deep Koopman model fine-tuned (one epoch) on the aggregation's picked data, with its MPC."""
    lqg: bool = False
    """A row of the field's linear baseline at every Re: LQG identified on episodes near the base flow ([lqg])."""
    near_base_snapshots: int = 30
    """Snapshots of each of the LQG's identification episodes from the base flow (a chirp, random steps)."""
    probes: tuple[str, ...] = ()
    """A row of MPC from these probes alone ("X,Y" in D, moved to the nearest grid node; []: none), needs goal "base"."""
    probe_rounds: int = 16
    """Rounds of the probe MPC's own dithered runs, each refitting it, before its final model runs from the phases."""
    probe_dither: float = 0.02
    """The dither's amplitude on the probe rounds' runs (probe_mpc.dither), in [0, 0.42]."""
    resolution: tuple[int, ...] = (30,)
    """Cells per D of the resolution check at the highest Re ([]: none)."""
    resolution_t: float = 200.0
    """D/U of each resolution run (above 50)."""

    def __post_init__(self):
        for name in ("configs", "set", "sweep_x", "sweep_gain", "seed_re", "lever_re", "baselines_re", "aggregate_lr",
                     "aggregate_goals", "resolution", "probes"):  # a list from Python: the tuple the section holds
            value = getattr(self, name)
            if isinstance(value, (str, bytes)):  # not one entry per character
                raise ConfigError(f"study: {name} = {_toml(value)} must be a list, e.g. {name} = "
                                  f"{EXAMPLES.get(name, '[60, 100]')}")
            object.__setattr__(self, name, tuple(value))
        if not self.configs:
            raise ConfigError('study: configs is empty: give at least one config file, e.g. --configs '
                              'configs/re100.toml or configs = ["configs/re100.toml"]')
        for name, least in AT_LEAST.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ConfigError(f"study: {name} = {_toml(value)} must be a whole number >= {least}")
        from koop.demo import check_options

        check_options(**self.demo())
        self.study_options()  # the levers' checks (koop.study.StudyOptions)

    def demo(self) -> dict:
        """The demo options of every Re (``StudyOptions.demo``)."""
        return {name: getattr(self, name) for name in DEMO_FIELDS}

    def study_options(self) -> dict:
        """``koop.study.run_study``'s keyword arguments: StudyOptions' fields, ``demo`` among them (checked here)."""
        from koop.study import StudyOptions

        skip = {*DEMO_FIELDS, *RUN_FIELDS}
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}
        kw["demo"] = self.demo()
        StudyOptions(**kw)
        return kw

    @classmethod
    def from_table(cls, table: dict, recipe: str | Path | None = None, **given) -> "StudyConfig":
        """The section from a recipe's ``[study]`` table (``recipe``: the file, for the messages), then ``given``
        (the command line's values: None is not given; ``set`` is appended to the table's)."""
        where = f"recipe {recipe}: [study]" if recipe is not None else "[study]"
        kw = _fields(table, where)
        sets = given.pop("set", None) or ()
        kw.update({k: v for k, v in given.items() if v is not None})
        kw["set"] = (*kw.get("set", ()), *sets)
        try:
            return cls(**kw)
        except ConfigError as e:
            raise ConfigError(f"recipe {recipe}: {e}" if recipe is not None else str(e)) from None


def read_recipe(path: str | Path) -> dict:
    """The ``[study]`` table of a recipe file, or one line saying what the file is instead and what to give."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"recipe {p} is a folder: give a TOML file holding one [study] table, e.g. --recipe "
                          "configs/study.toml")
    try:
        data = p.read_bytes()
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"recipe {p} does not exist") from None
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ConfigError(f"recipe {p} is not UTF-8 text (byte 0x{data[e.start]:02x} on line {line}): save it as "
                          "UTF-8, as TOML requires") from None
    except OSError as e:
        raise ConfigError(f"recipe {p} cannot be read: {e.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"recipe {p} is not valid TOML: {e}") from None
    table = raw.get("study")
    if isinstance(table, list) and table and all(isinstance(t, dict) for t in table):
        raise ConfigError(f"recipe {p}: [[study]] is an array of tables ({len(table)} of them here): write one "
                          "[study] table, each key once")
    if table is not None and not isinstance(table, dict):
        raise ConfigError(f"recipe {p}: study = {_toml(table)} is a value, not a table: write one [study] table")
    if set(raw) != {"study"}:
        raise ConfigError(f"recipe {p} must hold one [study] table and nothing else (it has {sorted(raw) or 'none'}): "
                          "write the study's keys under one [study] line")
    return table


def _fields(table: dict, where: str) -> dict:
    """The table's values by field name, each checked against its field's type (the old hyphenated keys read too)."""
    types = {f.name: str(f.type) for f in dataclasses.fields(StudyConfig)}
    kw: dict[str, Any] = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name not in types:
            near = [f for f in types if name in f.split("_")] or difflib.get_close_matches(name, types, n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            raise ConfigError(f"{where} has no field {key!r}{hint}; known: {', '.join(types)}")
        if name in kw:
            raise ConfigError(f"{where} gives {name} twice (as {name} and {name.replace('_', '-')}): keep one")
        kw[name] = _value(f"{where} {key}", name, types[name], value)
    return kw


def _toml(value) -> str:
    """A value as the recipe file spells it (true, "text", [1, 2])."""
    return json.dumps(value, default=str)


def _value(label: str, name: str, annotation: str, value):
    """``value`` as field ``name`` holds it, or one line naming the field, the value and what to give."""
    bad = f"{label} = {_toml(value)}"
    if annotation == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{bad} must be true or false")
        return value
    if annotation == "str":
        if not isinstance(value, str):
            default = StudyConfig.__dataclass_fields__[name].default
            raise ConfigError(f'{bad} must be a string in quotes, e.g. {name} = "{default}"')
        return value
    if annotation in ("int", "float", "float | None"):
        return _number(bad, name, annotation == "int", value)
    if name in RANGES and isinstance(value, str):
        from mpc.sweep import parse_range

        try:
            return tuple(float(v) for v in parse_range(value, name))
        except ConfigError:
            raise ConfigError(f'{bad}: give a list, e.g. {name} = [0.4, 0.8], or "start:stop:step" (stop included, '
                              f'step > 0), e.g. {name} = "0.2:1.6:0.2"') from None
    kind = annotation.removeprefix("tuple[").removesuffix(", ...]")
    what = {"str": "strings", "int": "whole numbers", "float": "numbers"}[kind]
    example = EXAMPLES.get(name, "[60, 100]")
    if not isinstance(value, list):
        raise ConfigError(f"{bad} must be a list of {what}, e.g. {name} = {example}")
    if kind == "str":
        if not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{bad} must be a list of strings in quotes, e.g. {name} = {example}")
        return tuple(value)
    return tuple(_number(f"{bad}: each", name, kind == "int", v, example) for v in value)


def _number(bad: str, name: str, whole: bool, value, example: str | None = None):
    """An int (``whole``) or a finite float; true/false, text and non-finite numbers refused in one line."""
    eg = f"e.g. {name} = {example}" if example else f"e.g. {name} = {3 if whole else 0.5}"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (whole and not isinstance(value, int)):
        what = "a whole number" if whole else "a number"
        switches = [f.name for f in dataclasses.fields(StudyConfig) if str(f.type) == "bool"]
        also = (f" (true/false are for the switches {', '.join(switches[:-1])} and {switches[-1]})"
                if isinstance(value, bool) else "")
        raise ConfigError(f"{bad} must be {what}, {eg}{also}")
    if not math.isfinite(value):
        raise ConfigError(f"{bad} must be a finite number, {eg}")
    return value if whole else float(value)
