"""``import koop``: the package's version and main names, and the README's Python example, run as it stands."""

import ast
import json
import os
import re
import shutil
import zipfile
import subprocess
import sys
from pathlib import Path

import koop

ROOT = Path(__file__).resolve().parents[1]


def test_import_koop_is_light_and_names_the_main_api():
    r = subprocess.run([sys.executable, "-c", "import sys, koop; print(koop.__version__); "
                        "print(sorted(m for m in ('taichi', 'torch', 'casadi') if m in sys.modules))"],
                       capture_output=True, text=True, timeout=120)
    version, heavy = r.stdout.split("\n")[:2]
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", version) and heavy == "[]"  # no solver, no torch at import
    for name in ("load_config", "init", "simulate", "steady", "train", "evaluate", "run_mpc", "run_pcontrol",
                 "run_demo", "run_study"):
        assert callable(getattr(koop, name)), name
    assert set(dir(koop)) >= {"__version__", "load_config", "run_demo"}


def test_the_readme_python_example_runs(tmp_path):
    code = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    table = ast.literal_eval(r.stdout.strip().splitlines()[-1])  # the printed dict of dicts
    dmd, mean_field = table["dmd"]["32"]["fluct_err"], table["mean_field"]["32"]["fluct_err"]
    assert dmd < 0.5 * mean_field, table  # the model predicts: well below the time-mean predictor
    assert (tmp_path / "runs/api/eval/summary.json").exists()


def test_a_wheel_installs_only_the_four_packages_and_cli(tmp_path):
    src = tmp_path / "src"  # a copy: the build leaves build/ and *.egg-info beside the sources
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "runs", "build", "*.egg-info",
                                                              "__pycache__", "docs"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path), str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (wheel,) = tmp_path.glob("koop-*.whl")
    with zipfile.ZipFile(wheel) as z:
        top = next(n for n in z.namelist() if n.endswith(".dist-info/top_level.txt"))
        assert sorted(z.read(top).decode().split()) == ["cli", "koop", "learn", "mpc", "taichi_cfd"]
        assert "koop/benchmarks/numpy_lbm.py" in z.namelist() and "koop/__init__.py" in z.namelist()


def docstring_example() -> str:
    """The example of ``koop.__doc__``: the indented block after its ``::`` line, dedented."""
    import textwrap

    block = re.search(r"::\n\n((?:    .*\n|\n)+)", koop.__doc__).group(1)
    return textwrap.dedent(block)


def test_the_docstring_example_runs(tmp_path):
    """``koop.__doc__``'s example as it stands, in an empty folder, on the repository's configs/tiny.toml: every
    API name it uses exists and runs, from the config to MPC toward the goal it makes with ``koop.steady``."""
    code = docstring_example().replace('"configs/tiny.toml"', repr(str(ROOT / "configs" / "tiny.toml")))
    assert "koop.run_mpc(" in code and "koop.steady(" in code and "m.out" in code
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    table = json.loads((tmp_path / "runs/api/eval/summary.json").read_text())["table"]
    assert table["dmd"]["32"]["fluct_err"] < table["mean_field"]["32"]["fluct_err"], table  # the model predicts
    mpc = json.loads((tmp_path / "runs/api/mpc/summary.json").read_text())
    assert mpc["goal"].endswith("goal_re45.h5") and mpc["start"].endswith("steps.h5") and mpc["steps"] == 40
