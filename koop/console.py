"""The terminal side of the ``koop`` CLI: where errors reach the user, the shared option types, and
the printers that draw a library function's rows as a table and its result as one JSON line.

Nothing here computes: each package builds the rows of its own results (``summary_rows`` and
friends); ``cli.py``, ``koop/control_cli.py`` and ``koop/benchmarks/cli.py`` only choose the command and hand the rows here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from taichi_cfd.errors import ConfigError, KoopError

# imported where used: koop.config (numpy), taichi_cfd.runtime (Taichi), learn.runtime (torch); `koop --help` skips them

err = Console(stderr=True)  # messages: err.print(..., soft_wrap=True) keeps paths on one line
out = Console()


class KoopGroup(typer.core.TyperGroup):
    """The one place errors reach the user: a ``KoopError`` (config, data file, model, control,
    divergence) prints its message as one line and exits with its code (2: config, 1: others);
    Ctrl-C says what was kept. Anything else is a bug and keeps its traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KoopError as e:
            prefix = "config error: " if isinstance(e, ConfigError) else ""
            err.print(f"[red]{prefix}{escape(str(e))}[/red]", soft_wrap=True)
            raise typer.Exit(e.exit_code)
        except KeyboardInterrupt:
            err.print("[yellow]interrupted:[/yellow] what was done is kept (episode files marked truncated, "
                      "the last checkpoint); continue with --resume", soft_wrap=True)
            raise typer.Exit(130)


QUICK = Path("configs/quick.toml")
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML config (default: built-in defaults).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a field: section.field=value (repeatable).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object as the last stdout line.")]
QuietOpt = Annotated[bool, typer.Option(help="No progress bar.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="torch device: cpu, cuda, ...")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")]
StartOpt = Annotated[Path, typer.Option("--start", help="Episode file whose final state starts the loop "
                                         "(default: a developed Re 50 shedding state, simulated once).")]
StartsOpt = Annotated[int, typer.Option(min=1, help="Run from N phases of the shedding cycle (sim.lead spread over "
                                        "half a period), each against its own reference; report median / min / max.")]
WorkersOpt = Annotated[Optional[int], typer.Option(min=1, help="Dask workers (default: cores / solver.threads).")]
SchedulerOpt = Annotated[Optional[str], typer.Option(help="Address of a running Dask scheduler (default: a LocalCluster).")]


def load(path: Optional[Path], sets: Optional[list[str]], **fields):
    """The project config (koop.config.KoopConfig): the file, ``--set`` and the options given as
    ``section_field=value`` (None: not given)."""
    from koop.config import load as load_config

    extra = tuple(f"{k.replace('_', '.', 1)}={json.dumps(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else v}"
                  for k, v in fields.items() if v is not None)
    return load_config(path, sets, extra)


def init(k, device: str | None = None) -> None:
    """Taichi for the solver sections; torch (``device``) with the config's thread count."""
    from koop.config import KoopConfig
    from taichi_cfd.errors import config_arg
    from taichi_cfd.runtime import ensure_taichi

    config_arg(k, KoopConfig, "init: k")  # the whole project config (koop.load_config's), not one of its sections
    s = k.sim.solver
    ensure_taichi(s.arch, s.threads, s.precision)  # a command run in a process that has this runtime keeps it
    if device is not None:
        init_torch(device, k.learn.train.threads)


def init_torch(device: str, threads: int) -> None:
    from learn.runtime import configure_torch

    configure_torch(device, threads)


def finite(x):
    """JSON has no NaN or Infinity: those become null, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    return x


def done(r, json_: bool) -> None:
    """With ``--json``: the result (a dict, or a typed result's ``to_dict()``; keys without a leading
    ``_``) as the last stdout line."""
    if json_:
        r = r.to_dict() if hasattr(r, "to_dict") else r
        clean = {k: v for k, v in r.items() if not k.startswith("_")}
        print(json.dumps(finite(json.loads(json.dumps(clean, default=float))), allow_nan=False))


def _band(value, ref: tuple[float, float] | None) -> str:
    if ref is None or value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return ""
    return "[green]pass[/green]" if ref[0] <= value <= ref[1] else "[red]outside[/red]"


def rows(title: str, rows_: list[tuple]) -> None:
    """Draw (quantity, value, reference band or None, source) rows."""
    t = Table(title=title)
    for c in ("quantity", "koop", "reference", "source", ""):
        t.add_column(c)
    for name, value, ref, source in rows_:
        t.add_row(name, f"{value:.5g}" if isinstance(value, float) else escape(str(value)),
                  f"[{ref[0]:.5g}, {ref[1]:.5g}]" if ref else "", escape(str(source)), _band(value, ref))
    err.print(t)


def grid(title: str, columns: tuple[str, ...], rows_: list[tuple[str, ...]], console: Console | None = None) -> None:
    """Draw a table of strings under ``columns``."""
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for row in rows_:
        t.add_row(*(escape(str(v)) for v in row))
    (console or err).print(t)


def log(message: str) -> None:
    err.print(escape(message), soft_wrap=True)


def warn(messages: list[str]) -> None:
    for w in messages:
        err.print(f"[yellow]warning:[/yellow] {escape(w)}", soft_wrap=True)
