"""Imports run one way: every module imports on its own (no circle), and the model layer does not
pull in the trainer."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("taichi_cfd", "learn", "mpc", "koop")

CHECK = """
import importlib, sys
ours = {packages!r}
def forget():
    for k in [k for k in sys.modules if k.split(".")[0] in ours or k == "cli"]:
        del sys.modules[k]
failed = []
for name in {modules!r}:
    forget()
    try:
        importlib.import_module(name)
    except Exception as e:  # a circle shows as an ImportError of a partly initialised module
        failed.append(f"{{name}}: {{type(e).__name__}}: {{e}}")
forget()
import learn.dynamics
assert "learn.train" not in sys.modules, "learn.dynamics imports learn.train"
forget()
import taichi_cfd.errors
assert [k for k in sys.modules if k.split(".")[0] in ours] == ["taichi_cfd", "taichi_cfd.errors"]
print("\\n".join("IMPORT FAILED " + f for f in failed))
"""


def test_every_module_imports_alone_and_learn_dynamics_does_not_import_learn_train():
    modules = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                     for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")) + ["cli"]
    assert len(modules) > 40
    r = subprocess.run([sys.executable, "-c", CHECK.format(packages=PACKAGES, modules=modules)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    failed = [line for line in r.stdout.splitlines() if line.startswith("IMPORT FAILED")]
    assert failed == [], "\n".join(failed)
