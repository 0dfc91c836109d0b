"""A rich progress bar for solver runs: simulated time, steps/s, MLUPS and ETA."""

from __future__ import annotations

import sys
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class RunProgress:
    """Context manager: ``with RunProgress(total_t, cells, steps_per_tc) as p: p.update(t, steps)``.

    Draws to stderr (stdout stays clean for ``--json``); silent when ``enabled`` is False. The rate
    (steps/s, MLUPS) is that since the first update: the first interval pays Taichi's JIT compile
    (seconds) and ``steps`` counts from wherever the solver stood (a warm-up, a checkpoint), so
    until a second update there is no rate to show ("-").
    """

    def __init__(self, description: str, total_t: float, cells: int, steps_per_tc: float, enabled: bool = True):
        self.cells, self.steps_per_tc, self.total_t = cells, steps_per_tc, total_t
        self.enabled = enabled
        self._p = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
            TextColumn("t = {task.completed:7.1f} / {task.total:.0f} D/U"),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            console=Console(file=sys.stderr), disable=not enabled, transient=False)
        self._desc = description
        self._t0 = None
        self._first: tuple[float, int] | None = None  # (time, steps) of the first update: the rate's origin
        self.steps = 0
        self._next_line = 0.0  # where no live bar can be drawn (a log file), a line every 10 %

    def __enter__(self) -> "RunProgress":
        self._p.__enter__()
        self._task = self._p.add_task(self._desc, total=self.total_t, rate="")
        self._t0 = time.perf_counter()
        return self

    def update(self, t: float, steps: int, total_t: float | None = None, note: str = "") -> None:
        self.steps = steps
        rate = self._rate(time.perf_counter(), steps)
        total = total_t or self.total_t
        self._p.update(self._task, completed=t, total=total, rate=(rate + "  " + note).strip())
        if self.enabled and not self._p.console.is_terminal and t >= self._next_line:
            self._p.console.print(f"{self._desc}: t = {t:.1f} / {total:.0f} D/U  {rate}  {note}".rstrip())
            self._next_line = t + 0.1 * total

    def _rate(self, now: float, steps: int) -> str:
        """steps/s and MLUPS = steps x cells / s / 1e6 since the first update ("-" at the first)."""
        if self._first is None:
            self._first = (now, steps)
        dt, n = now - self._first[0], steps - self._first[1]
        if dt <= 0:
            return "- steps/s      - MLUPS"
        return f"{n / dt:,.0f} steps/s  {n * self.cells / dt / 1e6:5.1f} MLUPS"

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self._t0

    def __exit__(self, *exc) -> None:
        self._p.__exit__(*exc)
