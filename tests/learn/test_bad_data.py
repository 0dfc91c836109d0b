"""``koop train -d BAD``: each bad data file is refused with one line that says what is wrong with it.

Only a channel or grid mismatch with the config (the file is a good episode, recorded with other
observation settings) ends with the hint about the config's [observation] section; a file that is
not an episode, cut short, missing, a folder, or holding NaN gets its own line and no such hint.
Table-driven: (case, a phrase the message must contain, whether the hint belongs to it).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from learn.config import LearnConfig, ModelConfig, TrainConfig
from learn.data import ObservationMismatch, load_episodes
from learn.pipeline import train_files
from taichi_cfd.config import load_config
from taichi_cfd.datafile import DataFileError, EpisodeWriter

HINT = "(the config's [observation] section; simulate with it or change it)"
OBS = ["observation.nx=16", "observation.ny=8", "observation.channels=['rho', 'mx']"]


def _episode(path, channels=("rho", "mx"), shape=(8, 16), n=12, nan_row=None):
    rng = np.random.default_rng(0)
    w = EpisodeWriter(path, channels, shape, np.zeros((1, 2)), {"config": "{}", "kind": "episode", "re": 50.0,
                                                                 "grid_extent": [-2.0, 10.0, -3.0, 3.0]})
    for k in range(n):
        f = rng.standard_normal((len(channels), *shape))
        if k == nan_row:
            f[0, 0, 0] = np.nan
        w.append(f, 0.0, 0.5 * k, 1.0, 0.0, np.zeros((1, 2)), np.zeros(2))
    return w.close(truncated=False)


def _cut_short(p):
    good = _episode(p.with_name("whole.h5"))
    p.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # a copy interrupted half way


def _foreign_hdf5(p):
    with h5py.File(p, "w") as f:  # HDF5, but not written by koop sim
        f["x"] = np.zeros(3)


def _campaign_folder(p):
    p.mkdir()
    (p / "manifest.json").write_text(json.dumps({"episodes": {}}))


MAKERS = {
    "missing": lambda p: None,
    "text": lambda p: p.write_text("not an episode\n" * 20),
    "empty": lambda p: p.write_bytes(b""),
    "cut_short": _cut_short,
    "foreign_hdf5": _foreign_hdf5,
    "folder": lambda p: (p.mkdir(), _episode(p / "inside.h5")),
    "campaign_folder": _campaign_folder,
    "nan": lambda p: _episode(p, nan_row=3),
    "other_grid": lambda p: _episode(p, shape=(8, 32)),
    "other_channels": lambda p: _episode(p, channels=("rho", "my")),
}

CASES = [
    ("missing", "no such episode file", False),
    ("text", "not an HDF5 file", False),
    ("empty", "not an HDF5 file", False),
    ("cut_short", "truncated file", False),
    ("foreign_hdf5", "attribute 'format' is None, expected 'koop-episode'", False),
    ("folder", "is a folder, not an episode file; give the episode files (.h5) in it", False),
    ("campaign_folder", "is a campaign folder, not an episode file; give", False),
    ("nan", "snapshot row 3 holds NaN or inf", False),
    ("other_grid", "grid 8 x 32 differs from the expected 8 x 16", True),
    ("other_channels", "channels ['rho', 'my'] differ from the expected ['rho', 'mx']", True),
]


def _bad(tmp_path, name):
    p = tmp_path / (name if "folder" in name else f"{name}.h5")
    MAKERS[name](p)
    return p


def _learn_config():
    return LearnConfig(model=ModelConfig(widths=(4,), latent=4), train=TrainConfig(window=5, epochs=1))


@pytest.mark.parametrize("name,phrase,hint", CASES, ids=[c[0] for c in CASES])
def test_each_bad_data_file_gets_one_precise_line(name, phrase, hint, tmp_path):
    bad = _bad(tmp_path, name)
    with pytest.raises(DataFileError) as e:
        train_files(load_config(None, OBS), _learn_config(), [_episode(tmp_path / "good.h5"), bad], tmp_path / "m",
                    progress=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{bad}: ") and phrase in msg, msg
    assert msg.endswith(HINT) if hint else "[observation]" not in msg, msg
    assert isinstance(e.value, ObservationMismatch) == hint
    assert not (tmp_path / "m").exists()  # refused before any work


def test_evaluation_data_are_refused_the_same_way_without_the_config_hint(tmp_path):
    """``koop evaluate`` reads its data with ``load_episodes`` too: the same lines, no [observation] hint
    (a mismatch there is with the first file, not with a config)."""
    good = _episode(tmp_path / "good.h5")
    for name, phrase, _ in CASES:
        (tmp_path / name).mkdir()
        with pytest.raises(DataFileError) as e:
            load_episodes([good, _bad(tmp_path / name, name)])
        assert phrase in str(e.value) and "[observation]" not in str(e.value), str(e.value)


@pytest.mark.parametrize("name,hint", [("folder", False), ("other_grid", True)])
def test_the_cli_prints_the_same_line(name, hint, tmp_path, monkeypatch):
    from cli import app

    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "obs.toml"
    cfg.write_text("[observation]\nnx = 16\nny = 8\nchannels = ['rho', 'mx']\n")
    bad = _bad(tmp_path, name)
    r = CliRunner().invoke(app, ["train", "--config", str(cfg), "--data", str(bad), "--out", str(tmp_path / "m"),
                                 "--quiet"])
    assert r.exit_code == 1, r.output
    line = next(line for line in r.output.splitlines() if str(bad) in line)
    assert line.strip().endswith(HINT) == hint and ("[observation]" in r.output) == hint, r.output
