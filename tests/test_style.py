"""The repository reads as steps with names: no function over 60 lines (the Taichi kernels excepted)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 60  # lines from a function's `def` (its decorators not counted) to its last line
EXEMPT = {"taichi_cfd/kernels.py"}  # Taichi kernels: one launch is one function body


def python_files():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0].startswith(".") or "site-packages" in rel.parts or rel.as_posix() in EXEMPT:
            continue  # .venv, .git and the like
        yield rel, path


def test_no_function_is_longer_than_60_lines():
    long = []
    for rel, path in python_files():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(rel))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > LIMIT:
                    long.append(f"{rel}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, f"functions over {LIMIT} lines (split them into named steps): " + "; ".join(long)


def test_koop_study_fits_a_screen():
    """``koop study --help`` at the default terminal width and at 100 columns, and the command's own body."""
    import os
    import subprocess
    import sys

    from typer.testing import CliRunner

    import cli

    r = CliRunner().invoke(cli.app, ["study", "--help"])
    assert r.exit_code == 0 and len(r.output.splitlines()) <= 60, r.output
    assert "[study] section" in r.output and "configs/study.toml" in r.output
    wide = subprocess.run([sys.executable, "-m", "cli", "study", "--help"], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "100"}, check=True)
    assert len(wide.stdout.splitlines()) <= 60, wide.stdout
    fn = next(n for n in ast.parse((ROOT / "cli.py").read_text()).body if getattr(n, "name", "") == "study")
    assert fn.end_lineno - fn.lineno + 1 <= LIMIT
