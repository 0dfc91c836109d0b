"""The model layer never calls its trainer: no import of ``learn.train`` (or of the pipeline above it)
anywhere in the model modules, not even inside a function (tests/test_imports.py checks import time)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL_LAYER = ("dynamics", "model", "koopman", "vbf", "dmd")
ABOVE = {"learn.train", "learn.pipeline"}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_no_model_module_imports_the_trainer_even_inside_a_function():
    for name in MODEL_LAYER:
        found = _imports(ROOT / "learn" / f"{name}.py") & ABOVE
        assert not found, f"learn/{name}.py imports {sorted(found)}"
