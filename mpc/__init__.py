"""Control over the learned models: the condensed QP, MPC and P-law closed loops, their analysis.

Only the default start file lives here (no imports beyond pathlib), so that the command line can
name it without loading the package's numerical modules.
"""

from pathlib import Path

DEFAULT_START = Path("runs/start/shedding.h5")  # closed loops' --start: the developed Re 50 wake, simulated once
