"""Bad input gets one clear line, before any work starts, and leaves nothing behind.

Table-driven: (command line, expected exit code, a phrase the message must contain). Every case
runs in an empty working folder holding only the files it names, and asserts: the exit code, the
phrase on one line, no traceback, never torch's advice to load with ``weights_only=False``, and
no file or folder created. ``{tmp}`` is that folder, ``{ep}`` a real tiny episode, ``{model}`` /
``{dmd}`` real tiny models; ``{f:NAME}`` is a damaged or foreign file made by ``MAKERS[NAME]``
(a folder for the model and checkpoint names). ``--f {f:NAME}`` makes a file no option names.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "tiny.toml")
Q = ["--config", TINY]
TINY_LEARN = ["--set", "model.widths=[4, 8]", "--set", "model.latent=6", "--set", "train.window=9",
              "--set", "train.epochs=1", "--set", "train.batch=4", "--set", "train.group=2"]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """Two tiny episodes, a tiny forced Deep Koopman model and a DMD model, made through the CLI."""
    d = tmp_path_factory.mktemp("assets")
    ep = d / "ep.h5"
    for path, kind in ((ep, "chirp"), (d / "test.h5", "steps")):
        r = runner.invoke(app, ["sim", *Q, "--out", str(path), "--snapshots", "14", "--set", "sim.warmup_min=5",
                                "--set", "sim.warmup_max=5", "--set", f"forcing.kind='{kind}'", "--quiet"])
        assert r.exit_code == 0, r.output
    for name, kind in (("model", "koopman"), ("dmd", "dmd")):
        r = runner.invoke(app, ["train", *Q, "--data", str(ep), "--out", str(d / name), "--model", kind,
                                *TINY_LEARN, "--quiet"])
        assert r.exit_code == 0, r.output
    return {"ep": ep, "test": d / "test.h5", "model": d / "model", "dmd": d / "dmd"}


def _copy_ep(assets, p: Path, edit) -> None:
    shutil.copy(assets["ep"], p)
    with h5py.File(p, "r+") as f:
        edit(f)


def _model(assets, p: Path, edit=None, raw: bytes | None = None) -> None:
    p.mkdir()
    shutil.copy(assets["model"] / "model.json", p / "model.json")
    if raw is not None:
        (p / "model.pt").write_bytes(raw)
        return
    blob = torch.load(assets["model"] / "model.pt", weights_only=True)
    edit(blob)
    torch.save(blob, p / "model.pt")


def _nan_weight(blob):
    k = next(k for k, t in blob["state"].items() if t.is_floating_point())
    blob["state"][k][...] = float("nan")


def _wrong_shape(blob):
    k = next(k for k, t in blob["state"].items() if t.is_floating_point() and t.ndim >= 2)
    blob["state"][k] = torch.zeros(3, 3)


class _Evil:  # unpickling this would run a shell command
    def __reduce__(self):
        return (os.system, ("echo owned",))


def _torch_bytes(obj) -> bytes:
    import io

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _ckpt_folder(p: Path, data: bytes) -> None:
    p.mkdir()
    (p / "checkpoint.pt").write_bytes(data)


MAKERS = {
    "notable.toml": lambda a, p: p.write_text("flow = 5\n"),
    "sweep.toml": lambda a, p: p.write_text('[study]\nsweep_x = "5:1:1"\n'),  # recipes of koop study
    "res.toml": lambda a, p: p.write_text("[study]\nresolution = [5]\n"),
    "latin1.toml": lambda a, p: p.write_bytes("[flow]\nre = 50.0  # caf\xe9\n".encode("latin-1")),
    "empty.csv": lambda a, p: p.write_text(""),
    "short.csv": lambda a, p: p.write_text("u\n0.1\n0.2\n"),
    "text.csv": lambda a, p: p.write_text("u\n0.1\nabc\n"),
    "nan.csv": lambda a, p: p.write_text("u\n0.1\nnan\n" + "0.0\n" * 400),
    "file": lambda a, p: p.write_text("a regular file\n"),
    "garbage.h5": lambda a, p: p.write_bytes(b"this is not HDF5" * 64),
    "zero.h5": lambda a, p: p.write_bytes(b""),
    "badattrs.h5": lambda a, p: _copy_ep(a, p, lambda f: f.attrs.__setitem__("channels", "{not json")),
    "badgrid.h5": lambda a, p: _copy_ep(a, p, lambda f: f.attrs.__setitem__("grid_shape", [3, 3])),
    "nan.h5": lambda a, p: _copy_ep(a, p, lambda f: f["snapshots"].__setitem__(2, np.nan)),
    "r.h5.ckpt.npz": lambda a, p: p.write_bytes(b"PK\x03\x04 garbage, not a zip archive"),
    "z.h5.ckpt.npz": lambda a, p: p.write_bytes(b""),
    "m_garbage": lambda a, p: _model(a, p, raw=b"\x00garbage" * 100),
    "m_empty": lambda a, p: _model(a, p, raw=b""),
    "m_trunc": lambda a, p: _model(a, p, raw=(a["model"] / "model.pt").read_bytes()[:2000]),
    "m_nan": lambda a, p: _model(a, p, _nan_weight),
    "m_shape": lambda a, p: _model(a, p, _wrong_shape),
    "m_evil": lambda a, p: _model(a, p, raw=_torch_bytes({"meta": _Evil()})),
    "m_pickle": lambda a, p: _model(a, p, raw=pickle.dumps({"meta": _Evil()}, protocol=4)),
    "m_foreign": lambda a, p: _model(a, p, raw=_torch_bytes({"weights": torch.zeros(2)})),
    "t_garbage": lambda a, p: _ckpt_folder(p, b"garbage" * 50),
    "run_badjson": lambda a, p: (p.mkdir(), (p / "summary.json").write_text('{"policy": {"kind": "mpc"')),
    "run_nokeys": lambda a, p: (p.mkdir(), (p / "analysis.json").write_text('{"x_over_d": 2.0}')),
    "t_trunc": lambda a, p: _ckpt_folder(p, _torch_bytes({"model": torch.zeros(1000)})[:300]),
}

E, M, G = "{ep}", "{model}", "{f:garbage.h5}"
W = ["--set", "train.window=9"]  # windows that fit the tiny episode, so that a case reaches its check
T = ["train", *Q, *W]
MPC = ["--goal", E, *Q]
FILE_FORCING = ["sim", *Q, "--set", "forcing.kind='file'", "--set"]
CASES = [
    # -- configs: types, finiteness, shapes, encodings (sim) --------------------------------
    (["sim", *Q, "--set", "observation.nx=3.5"], 2, "observation.nx = 3.5 must be a whole number"),
    (["sim", *Q, "--set", "sim.snapshots=5.5"], 2, "sim.snapshots = 5.5 must be a whole number"),
    (["sim", *Q, "--set", "sim.snapshots=nan"], 2, "sim.snapshots = nan"),
    (["sim", *Q, "--set", "sim.snapshot_interval=inf"], 2, "must be a finite number"),
    (["sim", *Q, "--set", "observation.probes=abc"], 2, "give a list of [x, y] points"),
    (["sim", *Q, "--set", "observation.probes=[]"], 2, "observation.probes is empty"),
    (["sim", *Q, "--set", "observation.probes=[[0.1, 0.0]]"], 2, "inside the cylinder"),
    (["sim", *Q, "--set", "flow.re='fast'"], 2, "flow.re = 'fast' must be a number"),
    (["sim", *Q, "--set", "flow.re=5000"], 2, "unstable"),
    (["sim", *Q, "--set", "flow.u_lattice=0.5"], 2, "Mach number 0.866 > 0.3"),
    (["sim", *Q, "--set", "flow.u_lattice=-0.1"], 2, "flow.u_lattice = -0.1: the lattice inflow speed must be > 0"),
    (["sim", *Q, "--set", "flow.cells_per_d=3"], 2, "too coarse"),
    (["sim", *Q, "--set", "solver.threads=0"], 2, "solver.threads = 0"),
    (["sim", *Q, "--set", "forcing.kind='wobble'"], 2, "forcing.kind"),
    (["sim", *Q, "--set", "forcing.tones=0"], 2, "forcing.tones"),
    (["sim", *Q, "--set", "nosuch.field=1"], 2, "unknown config section"),
    (["sim", *Q, "--set", "flow.nosuch=1"], 2, "unknown field"),
    (["sim", *Q, "--set", "flow.re"], 2, "expected section.field=value"),
    (["sim", "--config", "{f:notable.toml}"], 2, "[flow] must be a table"),
    (["sim", "--config", "{f:latin1.toml}"], 2, "UTF-8"),
    (["sim", "--config", "{tmp}/missing.toml"], 2, "missing.toml not found"),
    # -- resources: estimated before anything is allocated ---------------------------------
    (["sim", *Q, "--snapshots", "1000000000000", "--out", "{tmp}/e.h5"], 2, "record fewer"),
    (["sim", *Q, "--set", "flow.cells_per_d=2000", "--out", "{tmp}/e.h5"], 2, "GiB of memory"),
    (["sim", *Q, "--set", "observation.nx=10000000", "--out", "{tmp}/e.h5"], 2, "GiB of memory"),
    (["sim", *Q, "--steady", "--set", "flow.cells_per_d=2000", "--out", "{tmp}/e.h5"], 2, "GiB of memory"),
    # -- forcing files ---------------------------------------------------------------------
    ([*FILE_FORCING, "forcing.path='{f:empty.csv}'"], 2, "holds no inputs"),
    ([*FILE_FORCING, "forcing.path='{f:short.csv}'"], 2, "the episode needs"),
    ([*FILE_FORCING, "forcing.path='{f:text.csv}'"], 2, "'abc' is not a finite number"),
    ([*FILE_FORCING, "forcing.path='{f:nan.csv}'"], 2, "'nan' is not a finite number"),
    ([*FILE_FORCING, "forcing.path='{tmp}/no.csv'"], 2, "CSV file not found"),
    # -- output paths: checked before the run ------------------------------------------------
    (["sim", *Q, "--out", "{tmp}"], 2, "is an existing folder"),
    (["sim", *Q, "--out", "{f:file}/e.h5"], 2, "is a file, not a folder"),
    (["sim", *Q, "--out", ""], 2, "--out is empty"),
    (["sim", *Q, "--steady", "--out", "{tmp}"], 2, "is an existing folder"),
    # -- damaged inputs of a simulation -------------------------------------------------------
    (["sim", *Q, "--resume", "--out", "{tmp}/r.h5", "--f", "{f:r.h5.ckpt.npz}"], 1, "damaged or not a koop checkpoint"),
    (["sim", *Q, "--resume", "--out", "{tmp}/z.h5", "--f", "{f:z.h5.ckpt.npz}"], 1, "damaged or not a koop checkpoint"),
    (["sim", *Q, "--resume", "--out", "{tmp}/none.h5"], 1, "no checkpoint to resume from"),
    (["sim", *Q, "--set", "sim.initial='{f:garbage.h5}'"], 1, "not an HDF5 file"),
    (["sim", *Q, "--set", "sim.initial='{f:zero.h5}'"], 1, "not an HDF5 file"),
    (["sim", *Q, "--set", "sim.initial='{f:badattrs.h5}'"], 1, "malformed attributes"),
    (["sim", *Q, "--set", "sim.initial='{tmp}/nothing.h5'"], 2, "episode file not found"),
    # -- validate ----------------------------------------------------------------------------
    (["validate", "dfg1", "--cells-per-d", "3"], 2, "--cells-per-d 3 is too coarse"),
    (["validate", "dfg1", "--u-lattice", "0.5"], 2, "--u-lattice 0.5"),
    (["validate", "dfg1", "--u-lattice", "-0.05"], 2, "must lie in (0, 0.2]"),
    (["validate", "dfg1", "--out", "{f:file}"], 2, "is an existing file"),
    # -- bench -------------------------------------------------------------------------------
    (["bench", "solver", *Q, "--numpy-steps", "0"], 2, "Invalid value for '--numpy-steps'"),
    (["bench", "solver", *Q, "--steps", "-5"], 2, "Invalid value for '--steps'"),
    (["bench", "train", "--batches", "0"], 2, "Invalid value for '--batches'"),
    (["bench", "env", "--steps", "0"], 2, "Invalid value for '--steps'"),
    (["bench", "mpc", "--solves", "0"], 2, "Invalid value for '--solves'"),
    (["bench", "train", "--device", "foo"], 2, "is not a torch device"),
    # -- train -------------------------------------------------------------------------------
    ([*T, "--data", "{tmp}/missing.h5", "--out", "{tmp}/m"], 1, "no such episode file"),
    ([*T, "--data", E, "--set", "train.lr=inf", "--out", "{tmp}/m"], 2, "train.lr = inf"),
    ([*T, "--data", E, "--set", "train.lr=-1", "--out", "{tmp}/m"], 2, "train.lr and train.clip must be > 0"),
    ([*T, "--data", E, "--set", "train.window=2", "--out", "{tmp}/m"], 2, "train.window = 2"),
    ([*T, "--data", E, "--set", "model.rollout=-3", "--out", "{tmp}/m"], 2, "model.rollout = -3 must be >= 0"),
    ([*T, "--data", E, "--set", "train.fractions=[0.5, 0.6, 0.1]", "--out", "{tmp}/m"], 2, "summing to 1"),
    ([*T, "--data", E, "--set", "train.window=99", "--out", "{tmp}/m"], 1, "no training window of 99 frames"),
    ([*T, "--data", "{f:nan.h5}", "--out", "{tmp}/m"], 1, "snapshot row 2 holds NaN or inf"),
    ([*T, "--data", "{f:badgrid.h5}", "--out", "{tmp}/m"], 1, "field 'snapshots' has shape"),
    ([*T, "--data", "{f:badattrs.h5}", "--out", "{tmp}/m"], 1, "malformed attributes"),
    ([*T, "--data", G, "--out", "{tmp}/m"], 1, "not an HDF5 file"),
    ([*T, "--data", E, "--device", "foo", "--out", "{tmp}/m"], 2, "--device 'foo' is not a torch device"),
    ([*T, "--data", E, "--device", "mps" if torch.cuda.is_available() else "cuda:0", "--out", "{tmp}/m"], 2, "--device"),
    ([*T, "--data", E, "--resume", "--out", "{f:t_garbage}"], 1, "damaged or not written by koop"),
    ([*T, "--data", E, "--resume", "--out", "{f:t_trunc}"], 1, "damaged or not written by koop"),
    ([*T, "--data", E, "--resume", "--out", "{tmp}/m"], 1, "nothing to resume"),
    ([*T, "--data", E, "--out", "{f:file}"], 2, "is an existing file"),
    ([*T, "--data", E, "--out", "{tmp}/m", "--init", "{f:m_evil}"], 1, "refuses to load it"),
    ([*T, "--data", E, "--out", "{tmp}/m", "--init", "{tmp}/nomodel"], 1, "train a model first"),
    # -- evaluate ----------------------------------------------------------------------------
    (["evaluate", "--model", M, "--data", E, "--max-radius", "-1"], 2, "max_radius = -1.0 must be a finite number"),
    (["evaluate", "--model", M, "--data", E, "--max-radius", "nan"], 2, "max_radius = nan must be a finite number"),
    (["evaluate", "--data", E], 2, "no model"),
    (["evaluate", "--model", "{f:m_garbage}", "--data", E], 1, "damaged or not written by koop"),
    (["evaluate", "--model", "{f:m_empty}", "--data", E], 1, "the file is empty (0 bytes)"),
    (["evaluate", "--model", "{f:m_trunc}", "--data", E], 1, "damaged or not written by koop"),
    (["evaluate", "--model", "{f:m_nan}", "--data", E], 1, "holds NaN or inf"),
    (["evaluate", "--model", "{f:m_shape}", "--data", E], 1, "do not fit the architecture"),
    (["evaluate", "--model", "{f:m_evil}", "--data", E], 1, "loading it could run code"),
    (["evaluate", "--model", "{f:m_pickle}", "--data", E], 1, "damaged or not written by koop"),
    (["evaluate", "--model", "{f:m_foreign}", "--data", E], 1, "metadata ('meta') is missing"),
    (["evaluate", "--model", M, "--data", "{f:nan.h5}"], 1, "holds NaN or inf"),
    (["evaluate", "--model", M, "--data", E, "--device", "foo"], 2, "is not a torch device"),
    (["evaluate", "--model", M, "--data", E, "--out", "{f:file}"], 2, "is an existing file"),
    (["evaluate", "--model", M, "--data", E, "--set", "eval.horizons=[1]"], 2, "must all exceed eval.history"),
    # -- show --------------------------------------------------------------------------------
    (["show", E, "--index", "99", "--out", "{tmp}/figs"], 2, "--index 99 is outside 0..13"),
    (["show", G], 1, "not an HDF5 file"),
    (["show", "{f:badattrs.h5}"], 1, "malformed attributes"),
    (["show", "{tmp}/nowhere.h5"], 1, "no such episode file"),
    (["show", E, "--out", "{f:file}"], 2, "is an existing file"),
    # -- campaign ----------------------------------------------------------------------------
    (["campaign", "--config", str(ROOT / "configs" / "paper.toml"), "--out", "{tmp}/c"], 2, "no episodes"),
    (["campaign", *Q, "--out", "{f:file}"], 2, "is an existing file"),
    (["campaign", *Q, "--workers", "0", "--out", "{tmp}/c"], 2, "Invalid value for '--workers'"),
    (["campaign", *Q, "--set", "campaign.snapshots=0", "--out", "{tmp}/c"], 2, "sim.snapshots"),
    # -- mpc ---------------------------------------------------------------------------------
    (["mpc", "--model", M, *MPC, "--set", "mpc.plugin='hpipm'"], 2, "stage-wise"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.horizon=0"], 2, "mpc.horizon"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.u_max=-1"], 2, "mpc.u_max"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.r=nan"], 2, "finite"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.scale=unit"], 2, "is not one of step, field"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.track=0"], 2, "nothing to minimise but the input"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.rate=-1"], 2, "mpc.rate"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.refit='online'"], 2, "is not one of model, window"),
    (["mpc", "--model", M, *MPC, "--set", "mpc.metric_x_min=2", "--set", "mpc.scale='step'"], 2,
     "needs mpc.scale = \"field\""),
    (["mpc", *Q], 2, "needs --model DIR and --goal FILE"),
    (["mpc", "--model", "{f:m_garbage}", *MPC, "--out", "{tmp}/r"], 1, "damaged or not written by koop"),
    (["mpc", "--model", "{dmd}", "--goal", G, *Q, "--out", "{tmp}/r"], 1, "not an HDF5 file"),
    (["mpc", "--model", M, *MPC, "--out", "{f:file}"], 2, "is an existing file"),
    (["mpc", "analyze", "{tmp}/nowhere"], 1, "summary.json not found"),
    (["mpc", "analyze", "{f:run_badjson}"], 1, "is not a JSON file"),
    (["mpc", "analyze", "{f:run_badjson}", "--region", "everywhere"], 1, "region 'everywhere'"),
    (["mpc", "analyze", "{f:run_badjson}", "--max-lag", "-1"], 2, "--max-lag"),
    (["mpc", "--model", M, *MPC, "--start", E, "--resume", "--out", "{tmp}/r"], 1, "no checkpoint to resume from"),
    (["mpc", "--model", M, *MPC, "--start", "{tmp}/typo.h5", "--out", "{tmp}/r"], 1, "start file"),
    (["bench", "mpc", *Q, "--model", M], 2, "give both --model and --run"),
    (["sim", *Q, "--out", "/proc/koop.h5"], 2, "cannot write in /proc"),
    # -- pcontrol ----------------------------------------------------------------------------
    (["pcontrol", *Q, "--probe", "0.1,0.1"], 1, "inside the cylinder"),
    (["pcontrol", *Q, "--probe", "50,0"], 1, "off the observation grid"),
    (["pcontrol", *Q, "--probe", "d**"], 2, "give d*, d*/2, 2d* or X,Y"),
    (["pcontrol", *Q, "--gain", "nan"], 2, "gain nan must be a finite number"),
    (["pcontrol", *Q, "--from-mpc", "{f:run_nokeys}"], 1, "lacks y_over_d, gain, lag"),
    (["pcontrol", *Q, "--lag", "-1"], 2, "--lag"),
    (["pcontrol", *Q, "--starts", "0"], 2, "--starts"),
    (["mpc", "--model", M, *MPC, "--starts", "2", "--workers", "0"], 2, "--workers"),
    (["pcontrol", *Q, "--lag", "2", "--every-step"], 2, "pcontrol.lag = 2 needs pcontrol.every_step = false"),
    (["pcontrol", *Q, "--set", "pcontrol.steps=2.5"], 2, "pcontrol.steps = 2.5 must be a whole number"),
    (["pcontrol", *Q, "--out", "{f:file}"], 2, "is an existing file"),
    (["pcontrol", *Q, "--start", G, "--out", "{tmp}/p"], 1, "not an HDF5 file"),
    (["pcontrol", "compare", "{tmp}/nowhere"], 1, "summary.json not found"),
    (["pcontrol", "sweep", *Q, "--x", "5:1:0.5"], 2, "start:stop:step"),
    (["pcontrol", "sweep", *Q, "--workers", "0"], 2, "Invalid value for '--workers'"),
    # -- demo: every option refused before the first stage -----------------------------------
    (["demo", *Q, "--control-steps", "0"], 2, "control_steps = 0"),
    (["demo", *Q, "--windows", "0"], 2, "demo: windows = 0 must be an integer >= 1 (--windows)"),  # that one alone
    (["demo", *Q, "--starts", "0"], 2, "--starts"),
    (["demo", *Q, "--set", "train.threads=0"], 2, "train.threads = 0 must be >= 1"),
    (["demo", *Q, "--set", "train.max_minutes=-1"], 2, "train.max_minutes = -1"),
    (["demo", *Q, "--campaign-scale", "0"], 2, "campaign_scale = 0.0 must be in (0, 10]"),
    (["demo", *Q, "--validate-cells", "15"], 2, "validate_cells = 15 must be a multiple of 10"),
    (["demo", *Q, "--dmd-r", "nan"], 2, "dmd_r = nan must be a finite number > 0"),
    (["demo", *Q, "--out", "{f:file}"], 2, "is an existing file"),
    (["demo", *Q, "--device", "foo"], 2, "is not a torch device"),
    (["demo", *Q, "--set", "train.lr=0"], 2, "train.lr and train.clip must be > 0"),
    (["demo", *Q, "--goal", "re50"], 2, "goal = 're50' is not one of re45, base"),
    # -- study: refused before the first demo -------------------------------------------------
    (["study", "--configs", f"{TINY},{TINY}", "--out", "{tmp}/s"], 2, "same Reynolds number"),
    (["study", "--recipe", "{f:sweep.toml}", "--configs", TINY, "--out", "{tmp}/s"], 2, '"start:stop:step"'),
    (["study", "--recipe", "{f:res.toml}", "--configs", TINY, "--out", "{tmp}/s"], 2, "must lie in 10..80 cells per D"),
    (["study", "--recipe", "{f:m_garbage}", "--configs", TINY, "--out", "{tmp}/s"], 2, "is a folder: give a TOML"),
    (["study", "--recipe", "{f:latin1.toml}", "--out", "{tmp}/s"], 2, "is not UTF-8 text (byte 0xe9 on line 2)"),
    (["study", "--configs", TINY, "--seeds", "0", "--out", "{tmp}/s"], 2, "--seeds"),
]


def _materialise(arg: str, tmp: Path, assets: dict) -> str:
    def make(m):
        target = tmp / m.group(1)
        if not target.exists():
            MAKERS[m.group(1)](assets, target)
        return str(target)

    arg = re.sub(r"\{f:([^}]+)\}", make, arg)
    for key in ("ep", "model", "dmd"):
        arg = arg.replace("{" + key + "}", str(assets[key]))
    return arg.replace("{tmp}", str(tmp))


def _listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.mark.parametrize("args,code,phrase", CASES, ids=[" ".join(c[0]).replace(TINY, "tiny")[:70] for c in CASES])
def test_bad_input_is_refused_with_one_clear_line(args, code, phrase, assets, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # anything a command writes by default lands here and is seen
    argv = [_materialise(a, tmp_path, assets) for a in args]
    if "--f" in argv:
        i = argv.index("--f")
        del argv[i:i + 2]
    before = _listing(tmp_path)
    r = runner.invoke(app, argv)
    out = r.output
    assert r.exit_code == code, out
    assert any(phrase in line for line in out.splitlines()), out  # on one line
    assert "Traceback" not in out and (r.exception is None or isinstance(r.exception, SystemExit)), out
    assert "weights_only" not in out, out  # never torch's advice to load an untrusted file
    assert _listing(tmp_path) == before, "left behind: " + ", ".join(sorted(_listing(tmp_path) - before))


def test_the_table_covers_every_command():
    def command(args):
        sub = len(args) > 1 and args[0] in ("bench", "mpc", "pcontrol") and not args[1].startswith("-")
        return f"{args[0]} {args[1]}" if sub else args[0]

    assert len(CASES) >= 60
    assert {"sim", "validate", "bench solver", "bench train", "bench env", "bench mpc", "train", "evaluate", "show",
            "campaign", "mpc", "mpc analyze", "pcontrol", "pcontrol compare", "pcontrol sweep",
            "demo"} <= {command(c[0]) for c in CASES}


def test_a_non_finite_loss_stops_training_and_saves_nothing_non_finite(assets, tmp_path):
    """Training into NaN stops at the first non-finite loss with the epoch and what to change; a
    model file left is the best finite one of an earlier epoch; no empty folder."""
    from learn.config import LearnConfig
    from learn.dynamics import ModelError
    from learn.pipeline import train_files
    from learn.registry import load_model
    from taichi_cfd.config import load_config

    cfg = load_config(Path(TINY), [])
    lc = LearnConfig.from_dict({"model": {"widths": [4, 8], "latent": 6},
                                "train": {"window": 9, "epochs": 4, "batch": 4, "group": 2, "lr": 1e30,
                                          "clip": 1e30, "max_decays": 10}})
    with pytest.raises(ModelError, match=r"training stopped at epoch \d, batch \d+: the loss is (nan|inf)"):
        train_files(cfg, lc, [assets["ep"]], tmp_path / "m", progress=False)
    if (tmp_path / "m" / "model.pt").exists():
        load_model(tmp_path / "m")  # loads: every weight finite (it refuses non-finite ones)
    else:
        assert not (tmp_path / "m").exists()


def test_truncated_episodes_are_used_with_a_warning(assets, tmp_path):
    p = tmp_path / "cut.h5"
    shutil.copy(assets["test"], p)
    with h5py.File(p, "r+") as f:
        f.attrs["truncated"] = True
    r = runner.invoke(app, ["evaluate", "--model", str(assets["dmd"]), "--data", str(p), "--out", str(tmp_path / "ev"),
                            "--set", "eval.horizons=[4]", "--set", "eval.history=2", "--no-animation", "--json"])
    assert r.exit_code == 0, r.output
    assert "interrupted (marked truncated" in r.output and "koop sim --resume" in r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["warnings"]


def test_arch_cuda_without_cuda_says_it_runs_on_the_cpu():
    import contextlib
    import io

    import taichi as ti

    from taichi_cfd.runtime import init_taichi, running_arch

    if ti.lang.misc.is_arch_supported(ti.cuda):
        pytest.skip("this machine has CUDA")
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        init_taichi("cuda", 1)
    assert running_arch() == "cpu" and "solver.arch = 'cuda' is not available" in buf.getvalue()
    init_taichi("cpu", 2)


def test_the_library_api_refuses_what_the_cli_refuses(tmp_path):
    """Validation lives in the dataclasses and loaders, not in the CLI."""
    from taichi_cfd.config import ConfigError, load_config
    from taichi_cfd.episode import run_episode

    with pytest.raises(ConfigError, match="must be a whole number"):
        load_config(Path(TINY), ["sim.snapshots=5.5"])
    with pytest.raises(ConfigError, match="is an existing folder"):
        run_episode(load_config(Path(TINY), []), tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []
    from koop.demo import run_demo
    from learn.config import LearnConfig
    from learn.runtime import configure_torch

    with pytest.raises(ConfigError, match="windows = 0"):  # koop demo --windows 0
        run_demo(load_config(Path(TINY), []), LearnConfig(), tmp_path / "d", windows=0, progress=False)
    with pytest.raises(ConfigError, match="is not a torch device"):  # --device foo
        configure_torch("foo", 2)
    assert list(tmp_path.iterdir()) == []


def test_the_library_api_refuses_what_the_cli_refuses_control_and_data(assets, tmp_path):
    """The control and data cases of the table, called from Python."""
    from koop.benchmarks.mpc import bench_mpc
    from learn.pipeline import evaluate_files
    from mpc.analyze import analyze_run, load_analysis
    from mpc.config import MPCConfig, PControlConfig
    from mpc.loop import load_run_json
    from mpc.pcontrol import pcontrol_policy
    from taichi_cfd.campaign import EpisodeSpec, run_campaign
    from taichi_cfd.config import ConfigError, load_config
    from taichi_cfd.datafile import DataFileError

    cfg = load_config(Path(TINY), [])
    with pytest.raises(ConfigError, match="finite"):  # koop pcontrol --gain nan
        pcontrol_policy(cfg, PControlConfig(), gain=float("nan"))
    with pytest.raises(ConfigError, match="needs pcontrol.every_step = false"):  # --lag 2 --every-step
        PControlConfig(lag=2, every_step=True)
    with pytest.raises(ConfigError, match="max_radius = -1"):  # was: silently no clip
        evaluate_files([assets["model"]], [assets["test"]], tmp_path / "e", max_radius=-1.0)
    with pytest.raises(ConfigError, match="give both --model and --run"):  # koop bench mpc --model M
        bench_mpc(MPCConfig(), model=assets["model"])
    from mpc.spread import phase_leads

    with pytest.raises(ConfigError, match="starts = 0"):  # --starts 0
        phase_leads(cfg, assets["ep"], 0)
    with pytest.raises(ConfigError, match="period = -1"):
        phase_leads(cfg, assets["ep"], 3, period=-1.0)
    with pytest.raises(ConfigError, match="workers = 0"):  # was: silently the default
        run_campaign(cfg, [EpisodeSpec("a")], tmp_path / "c", workers=0)
    bad = tmp_path / "bad"
    MAKERS["run_badjson"](assets, bad)
    with pytest.raises(DataFileError, match="is not a JSON file"):
        load_run_json(bad)
    with pytest.raises(DataFileError, match="region"):
        analyze_run(bad, region="everywhere")
    keys = tmp_path / "keys"
    MAKERS["run_nokeys"](assets, keys)
    with pytest.raises(DataFileError, match="lacks y_over_d, gain, lag"):
        load_analysis(keys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "keys"]


def test_the_library_api_refuses_what_the_cli_refuses_arguments(assets, tmp_path):
    """The argument cases of the table whose library function has the same check, called from Python:
    each refuses before any work (no solver, no file, no Dask cluster)."""
    from koop.benchmarks.campaign import bench_campaign
    from koop.benchmarks.solver import bench_solver
    from koop.benchmarks.train import bench_train
    from koop.demo import check_options
    from learn.config import LearnConfig
    from learn.pipeline import model_folders
    from mpc.config import PControlConfig
    from mpc.spread import run_closed_loop, run_spread
    from mpc.sweep import run_sweep
    from taichi_cfd.config import ConfigError, load_config
    from taichi_cfd.show import show_file
    from taichi_cfd.validate import run_case

    cfg = load_config(Path(TINY), [])
    cases = [
        (lambda: run_case("dfg1", u_lattice=0.5), "must lie in \\(0, 0.2\\]"),  # koop validate --u-lattice 0.5
        (lambda: run_case("dfg1", cells_per_d=3), "--cells-per-d 3 is too coarse"),
        (lambda: bench_solver(cfg, steps=1), "steps >= 2"),  # koop bench solver --steps 1
        (lambda: bench_train(cfg, LearnConfig(), n_batches=0), "n_batches = 0"),  # --batches 0
        (lambda: bench_campaign(TINY, episodes=0), "episodes = 0"),  # --episodes 0
        (lambda: bench_campaign(TINY, initial=str(tmp_path / "no.h5")), "no such file"),  # --initial missing
        (lambda: model_folders(None, None), "no model"),  # koop evaluate without --model
        (lambda: show_file(assets["ep"], tmp_path / "figs", index=99), "--index 99 is outside"),
        (lambda: run_sweep(cfg, PControlConfig(), assets["ep"], [2.0], [0.4], tmp_path / "s", workers=0),
         "workers = 0"),  # koop pcontrol sweep --workers 0
        (lambda: run_spread("pcontrol", cfg, 2, assets["ep"], tmp_path / "p", resume=True), "--resume runs one phase"),
        (lambda: run_spread("pcontrol", cfg, 2, assets["ep"], tmp_path / "p", gain=float("nan")), "finite"),
        (lambda: run_closed_loop("mpc", cfg, assets["ep"], tmp_path / "m", mc=None, model_dir=None, goal=None),
         "needs --model DIR and --goal FILE"),  # koop mpc without --model / --goal
        (lambda: run_closed_loop("pcontrol", cfg, assets["ep"], tmp_path / "p", starts=0), "starts = 0"),
        (lambda: check_options(validate_cells=15), "validate_cells = 15"),  # koop demo --validate-cells 15
        (lambda: check_options(dmd_r=float("nan")), "dmd_r = nan"),
    ]
    for call, phrase in cases:
        with pytest.raises(ConfigError, match=phrase):
            call()
    assert list(tmp_path.iterdir()) == []


def _api_cases(koop, k, run) -> list:
    """(call, the message it must give) for ``test_the_api_refuses_a_wrong_argument_in_one_line``."""
    return [
        (lambda: koop.load_config(TINY, "sim.snapshots=5"), "load_config: sets must be a list of --set entries like "
         "'sim.snapshots=40', got the string 'sim.snapshots=5'; write ['sim.snapshots=5']"),  # was: "--set 's'"
        (lambda: koop.load_config([TINY]), "load_config: path must be a TOML file (a str or Path), got a list"),
        (lambda: koop.load_config(TINY, ["model.rollout=-3"]), "model.rollout = -3 must be >= 0"),  # was: landau
        (lambda: koop.train(k.sim, k.learn, "runs/x.h5", "m"), "train: data must be a list of episode files (.h5), "
         "got the string 'runs/x.h5'; write ['runs/x.h5']"),  # was: "r: no such episode file"
        (lambda: koop.train(k.sim, k.learn, Path("runs/x.h5"), "m"), "got the single path 'runs/x.h5'"),
        (lambda: koop.train(k.sim, k.learn, [], "m"), "train: data is an empty list; give one or more episode files "
         "(.h5)"),  # was: ": 0 snapshots give no training window"
        (lambda: koop.train(k, k.learn, ["a.h5"], "m"), "train: sim_cfg must be a Config (taichi_cfd.config), got a "
         "KoopConfig; pass its .sim"),  # was: AttributeError
        (lambda: koop.train(k.sim, k, ["a.h5"], "m"), "train: cfg must be a LearnConfig (learn.config), got a "
         "KoopConfig; pass its .learn"),
        (lambda: koop.evaluate("runs/dmd", ["a.h5"], "e"), "evaluate: model_dirs must be a list of model folders, got "
         "the string 'runs/dmd'; write ['runs/dmd']"),  # was: "r/model.pt not found"
        (lambda: koop.evaluate(["m"], "a.h5", "e"), "evaluate: data must be a list of episode files (.h5), got the "
         "string 'a.h5'; write ['a.h5']"),
        (lambda: koop.evaluate([], [], "e"), "evaluate: model_dirs is an empty list; give one or more model "
         "folders"),  # was: a bare StopIteration
        (lambda: koop.evaluate([run], ["a.h5"], "e"), "evaluate: model_dirs[0] must be a str or Path (one of the "
         "model folders), got a TrainingRun; give its .out"),
        (lambda: koop.evaluate(["m"], ["a.h5"], "e", cfg=k.learn), "evaluate: cfg must be an EvalConfig "
         "(learn.config), got a LearnConfig; pass its .eval"),
        (lambda: koop.simulate(k, "e.h5"), "simulate: cfg must be a Config (taichi_cfd.config), got a KoopConfig; "
         "pass its .sim"),  # was: AttributeError
        (lambda: koop.steady(k, "g.h5"), "steady: cfg must be a Config (taichi_cfd.config), got a KoopConfig; "
         "pass its .sim"),
        (lambda: koop.run_mpc(k, k.control.mpc, "m", "g.h5", "s.h5", "r"), "run_mpc: cfg must be a Config"),
        (lambda: koop.run_mpc(k.sim, k.control, "m", "g.h5", "s.h5", "r"), "run_mpc: mc must be an MPCConfig "
         "(mpc.config), got a ControlConfig; pass its .mpc"),  # was: "m/model.pt not found"
        (lambda: koop.run_mpc(k.sim, k.control.mpc, ["m"], "g.h5", "s.h5", "r"), "run_mpc: model_dir must be a "
         "model folder (a str or Path), got a list ['m']; give the path alone, 'm'"),
        (lambda: koop.run_mpc(k.sim, k.control.mpc, run, "g.h5", "s.h5", "r"), "got a TrainingRun; give its .out"),
        (lambda: koop.run_pcontrol(k, k.control.pcontrol, "s.h5", "r"), "run_pcontrol: cfg must be a Config"),
        (lambda: koop.run_pcontrol(k.sim, k.control, "s.h5", "r"), "run_pcontrol: pc must be a PControlConfig "
         "(mpc.config), got a ControlConfig; pass its .pcontrol"),  # was: AttributeError
        (lambda: koop.run_demo(k, k.learn, "d"), "run_demo: cfg must be a Config (taichi_cfd.config), got a "
         "KoopConfig; pass its .sim"),  # was: AttributeError
        (lambda: koop.run_demo(k.sim, k, "d"), "run_demo: learn_cfg must be a LearnConfig"),
        (lambda: koop.run_demo(k.sim, k.learn, "d", control=k.control.mpc), "run_demo: control must be a "
         "ControlConfig (mpc.config), got an MPCConfig"),
        (lambda: koop.run_demo(k.sim, k.learn, "d", epochs=3), "run_demo: no option epochs; the options are "
         "validate_cells, windows"),  # was: a TypeError
        (lambda: koop.init(k.sim, "cpu"), "init: k must be a KoopConfig (koop.config), got a Config"),
    ]


def test_the_api_refuses_a_wrong_argument_in_one_line(tmp_path, monkeypatch):
    """``koop``'s API names, called as a Python user might mistype them: a string where a list of files or --set
    entries is expected (Python would take it one character at a time), an empty list, the whole KoopConfig for
    one of its sections, a result for its path. Each is a ``ConfigError`` (``koop`` CLI: exit 2) of one line that
    names the function and the argument, says what was given and what to give, before any work (no file)."""
    import koop
    from taichi_cfd.errors import ConfigError

    monkeypatch.chdir(tmp_path)
    k = koop.load_config(TINY, [])
    run = type("TrainingRun", (), {"out": "runs/dmd"})()  # what koop.train returns: its folder is .out
    cases = _api_cases(koop, k, run)
    for call, message in cases:
        with pytest.raises(ConfigError) as e:
            call()
        assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert list(tmp_path.iterdir()) == []
