import json
from pathlib import Path

import pytest

from taichi_cfd.runtime import ensure_taichi
from tests.helpers import TINY_DEMO, TINY_SETS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Torch on one thread in every test (its default is one per core; a CLI command sets the config's
    train.threads, tiny.toml's 1): the tiny study runs beside the tests, and a 2-thread torch process beside
    another busy process on 2 cores runs ~3x slower (its threads wait for each other), one thread ~1.2x."""
    import torch

    torch.set_num_threads(1)
    yield


@pytest.fixture
def taichi():
    """Taichi on the CPU in fp32 (never initialised at import). The runtime is kept from test to test
    while the settings stay: a re-initialisation drops every built kernel, which the next solver
    then rebuilds (seconds of Taichi's front end per kernel, taichi_cfd/kernels.py)."""
    ensure_taichi("cpu", threads=2, precision="fp32")
    yield


@pytest.fixture
def taichi64():
    """Taichi in fp64, for comparisons to round-off (kept like ``taichi``'s)."""
    ensure_taichi("cpu", threads=2, precision="fp64")
    yield


class TinyStudy:
    """The tiny ``koop study`` at Re 50 and 60, every stage, as a real ``koop study`` process started
    once the tests are collected (``pytest_collection_modifyitems``): it runs beside the other tests,
    on the core they leave idle, and the tests that read it run last."""

    def __init__(self):
        import subprocess
        import sys
        import tempfile

        self.tmp = Path(tempfile.mkdtemp(prefix="koop-tiny-study-"))
        re60 = self.tmp / "tiny_re60.toml"
        re60.write_text((ROOT / "configs" / "tiny.toml").read_text().replace("re = 50.0", "re = 60.0"))
        self.out = self.tmp / "s"
        # the levers and half of the --set entries in a recipe file's [study] table (``koop study --recipe``; some
        # keys in the old hyphenated spelling), the configs, the folder, the phases, the steps and the rest of the
        # sets on the command line; ``whole``: the same study from one recipe holding every option (a rerun with it
        # finds every stage done)
        sets = TINY_SETS[1::2]
        levers = {"sweep_x": [2, 3], "sweep-gain": [0.4], "sweep_steps": 12, "seeds": 2, "seed-re": [60],
                  "validate_cells": 10, "windows": 2, "campaign_scale": 1, "unforced_epochs": 2, "baselines": True,
                  "goal": "re45", "lever_re": [60], "baselines_re": [50], "expert_epochs": 1, "aggregate_rounds": 1,
                  "aggregate_lr": [0.001, 0.0005], "resolution": [12], "resolution_t": 60}
        spelled = [t for k in ("validate_cells", "windows", "campaign_scale", "unforced_epochs", "baselines", "goal")
                   for t in ("--" + k.replace("_", "-"), *(() if levers[k] is True else (str(levers[k]),)))]
        assert sorted([*spelled, "--starts", "2", "--control-steps", "20"]) == sorted(TINY_DEMO)  # koop demo's, as in
        # tests/test_cli.py (its rerun on the study's re50 folder finds every stage done)
        configs = [str(ROOT / "configs" / "tiny.toml"), str(re60)]
        recipe, whole = self.tmp / "recipe.toml", self.tmp / "whole.toml"
        recipe.write_text(_toml({**levers, "set": sets[:8]}))
        whole.write_text(_toml({**levers, "set": sets, "configs": configs, "out": str(self.out), "starts": 2,
                                "control_steps": 20}))
        self.args = ["study", "--recipe", str(recipe), "--configs", ",".join(configs), "--out", str(self.out),
                     "--starts", "2", "--steps", "20", *TINY_SETS[16:], "--json", "--quiet"]
        self.whole = ["study", "--recipe", str(whole), "--json", "--quiet"]
        self.stdout, self.stderr = self.tmp / "stdout.txt", self.tmp / "stderr.txt"
        with open(self.stdout, "w") as out, open(self.stderr, "w") as err:
            # its own process group: a session that ends early stops it and its Dask workers together
            self.proc = subprocess.Popen([sys.executable, "-m", "cli", *self.args], cwd=ROOT, stdout=out, stderr=err,
                                         start_new_session=True)

    def result(self) -> tuple[list[str], Path, dict]:
        """(its arguments, its folder, its --json result), once the process has finished."""
        code = self.proc.wait()
        assert code == 0, f"koop study exited {code}:\n{self.stderr.read_text()[-4000:]}"
        return self.args, self.out, json.loads(self.stdout.read_text().strip().splitlines()[-1])

    def stop(self) -> None:
        import os
        import shutil
        import signal

        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=60)
        shutil.rmtree(self.tmp, ignore_errors=True)


def _toml(table: dict) -> str:
    """A recipe file: ``table`` as its one [study] table (JSON's spelling of these values is TOML's)."""
    return "[study]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items())


_STUDY: list[TinyStudy] = []  # the session's, when a collected test reads it
READERS = (ROOT / "tests" / "test_study.py", ROOT / "tests" / "test_cli.py")  # the files whose tests read it


def pytest_configure(config):
    """Start the study at once when the session's paths hold a file that reads it (collection takes seconds);
    ``pytest_collection_modifyitems`` stops it again if no collected test reads it."""
    if config.option.collectonly:
        return
    paths = [Path(config.invocation_params.dir, a.split("::")[0]).resolve() for a in config.args]
    if any(r == p or p in r.parents for r in READERS for p in paths):
        _STUDY.append(TinyStudy())


def pytest_collection_modifyitems(session, config, items):
    def reads(item) -> bool:
        return bool({"tiny_study", "tiny_study_process"} & set(getattr(item, "fixturenames", ())))

    readers = [item for item in items if reads(item)]
    if readers and not config.option.collectonly:
        # last: the readers; first among them those with work of their own before they wait for the study
        readers.sort(key=lambda item: "tiny_study" in item.fixturenames)
        items[:] = [item for item in items if item not in readers] + readers
        if not _STUDY:
            _STUDY.append(TinyStudy())
    while _STUDY and not readers:
        _STUDY.pop().stop()


def pytest_sessionfinish(session, exitstatus):
    while _STUDY:
        _STUDY.pop().stop()


@pytest.fixture(scope="session")
def tiny_study_process() -> TinyStudy:
    """The running tiny study, for a test that does its own work first (``.result()`` waits for it)."""
    return _STUDY[0]


@pytest.fixture(scope="session")
def tiny_study():
    """The tiny study's (arguments, folder, --json result); its re50 folder is a whole demo with the baselines
    (the demo test reads it)."""
    return _STUDY[0].result()
