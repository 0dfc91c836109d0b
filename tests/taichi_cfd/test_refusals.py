"""Refusal edges of the flow layer, each one clear line: an output folder no file can be created in,
a folder given where a file is expected, an episode with NaN snapshots shown, a bad worker count."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from taichi_cfd.config import ConfigError
from taichi_cfd.datafile import DataFileError, EpisodeWriter, open_episode
from taichi_cfd.pool import check_workers
from taichi_cfd.show import nonfinite_rows, show_file

runner = CliRunner()
TINY = str(Path(__file__).resolve().parents[2] / "configs" / "tiny.toml")


def _one_line(r, code: int, phrase: str) -> str:
    """The output of a refused command: its exit code, the phrase on one line, no traceback."""
    assert r.exit_code == code, r.output
    assert any(phrase in line for line in r.output.splitlines()), r.output
    assert "Traceback" not in r.output
    return r.output


def _episode(path: Path, nan_rows=()) -> Path:
    """A 5-row episode file (2 channels on an 8 x 16 grid) written without a solver; ``nan_rows`` hold NaN."""
    w = EpisodeWriter(path, ("ux", "uy"), (8, 16), np.array([[1.0, 0.0]]),
                      {"config": json.dumps({}), "kind": "episode", "re": 50.0, "grid_extent": [-2.0, 9.0, -2.0, 2.0],
                       "snapshot_interval": 0.5})
    y, x = np.mgrid[0:8, 0:16] / 8.0
    for k in range(5):
        snap = np.stack([np.sin(x + k), np.cos(y - k)]).astype(np.float32)
        if k in nan_rows:
            snap[0, 3, 4] = np.nan
        w.append(snap, 0.1 * k, 0.5 * k, 1.3, 0.1 * np.sin(k), np.zeros((1, 2)), np.array([1e-3, 1e-3]))
    w.close(truncated=False)
    return path


def test_out_where_no_file_can_be_created_says_so_in_one_line():
    out = _one_line(runner.invoke(app, ["sim", "--config", TINY, "--out", "/proc/koop.h5", "--quiet"]), 2,
                    "--out /proc/koop.h5: cannot write in /proc: no file can be created there")
    assert "No such file or directory" not in out  # the system's words for ENOENT: /proc exists


@pytest.mark.parametrize("args,phrase", [
    (["show", "{tmp}"], "{tmp} is a folder; an episode file (.h5, written by koop sim) is expected"),
    (["sim", "--config", TINY, "--set", "sim.initial='{tmp}'", "--out", "{tmp}/e.h5"],
     "sim.initial = '{tmp}' is a folder; an episode file is expected"),
    (["sim", "--config", TINY, "--set", "forcing.kind='file'", "--set", "forcing.path='{tmp}'", "--out", "{tmp}/e.h5"],
     "forcing.path = '{tmp}' is a folder; a CSV file is expected"),
    (["sim", "--config", "{tmp}", "--out", "{tmp}/e.h5"], "config file {tmp} is a folder; a TOML file is expected"),
], ids=["show", "sim.initial", "forcing.path", "--config"])
def test_a_folder_where_a_file_is_expected_is_named_a_folder_not_missing(args, phrase, tmp_path):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    out = _one_line(runner.invoke(app, argv), 1 if args[0] == "show" else 2, phrase.replace("{tmp}", str(tmp_path)))
    assert "not found" not in out and "no such" not in out
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DataFileError, match="is a folder; an episode file"):
        open_episode(tmp_path)


def test_show_refuses_nan_snapshots_naming_the_first(tmp_path):
    bad = _episode(tmp_path / "bad.h5", nan_rows=(2, 4))
    with open_episode(bad) as ep:
        assert nonfinite_rows(ep, block=3).tolist() == [2, 4]  # across a block edge
    _one_line(runner.invoke(app, ["show", str(bad), "--no-gif"]), 1,
              f"{bad}: snapshot row 2 holds NaN or inf (2 rows in all)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5"]  # nothing drawn
    good = _episode(tmp_path / "good.h5")
    r = show_file(good, tmp_path / "fig", index=1, gif=False)
    assert Path(r["figure"]).is_file()


def test_worker_count_is_checked_in_one_place_with_each_callers_words():
    check_workers(None)
    check_workers(3)
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ConfigError, match=r"^workers = .* must be an integer >= 1$"):
            check_workers(bad)
    with pytest.raises(ConfigError, match=r"^workers = 0 must be an integer >= 1 \(None: one per \{solver.threads\} "
                                          r"cores\)$"):
        check_workers(0, "one per {solver.threads} cores")
