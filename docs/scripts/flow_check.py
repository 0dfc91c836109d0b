"""The flow check of a config past Re 100: developed shedding after an impulsive start (the study's resolution
check, ``taichi_cfd.validate.saturated_shedding``), St and mean C_D blockage-corrected against Williamson's fit
(``koop.study.flow_check``), at the config's resolution and others.

    python docs/scripts/flow_check.py configs/re150.toml 20 30
    python docs/scripts/flow_check.py configs/re120.toml 20

Prints one JSON line per resolution.
"""

from __future__ import annotations

import json
import sys

import koop
from koop.study import flow_check
from taichi_cfd import validate as v
from taichi_cfd.runtime import ensure_taichi

KEYS = ("st", "st_corrected", "cd_mean", "cl_amplitude", "mlups")


def check(config: str, cells: int, t_end: float = 200.0) -> dict:
    """St, C_D and lift amplitude of the developed shedding at ``cells`` per D, and the flow check on them."""
    k = koop.load_config(config, [f"flow.cells_per_d={cells}"])
    ensure_taichi(k.sim.solver.arch, k.sim.solver.threads, k.sim.solver.precision)
    _, _, top = v.saturated_shedding(k.sim, t_end=t_end, progress=False)
    top = {x: float(top[x]) for x in KEYS}
    return {"config": config, "cells_per_d": cells, **top, "check": flow_check(k.sim.flow.re, top, k.sim.flow.blockage)}


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python docs/scripts/flow_check.py CONFIG CELLS_PER_D [CELLS_PER_D ...]")
    for c in sys.argv[2:]:
        print(json.dumps(check(sys.argv[1], int(c))), flush=True)
