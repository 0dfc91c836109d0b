"""Resource estimates made before anything is allocated, and checks of output paths made before
any work starts: a run that cannot fit in memory, on disk or at its output path is refused with
the estimate and what is free, not ended by a MemoryError or a failed rename hours later."""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

from taichi_cfd.config import Config, ConfigError
from taichi_cfd.lattice import Q

GIB = 2.0**30


def lattice_cells(cfg: Config) -> int:
    """Cells of the lattice, from the domain extent alone (no geometry is built)."""
    x0, x1, y0, y1 = cfg.flow.extent
    n = cfg.flow.cells_per_d
    return int(round((x1 - x0) * n) + 1) * int(round((y1 - y0) * n) + 1)


def memory_estimate(cfg: Config) -> int:
    """Bytes a solver and its observation need: two population arrays (Q per cell), the SFD filter,
    macroscopic fields and their numpy copies, the geometry masks; the observation grid's
    interpolation weights and one snapshot of every channel (float32), a few copies deep."""
    prec = 4 if cfg.solver.precision == "fp32" else 8
    cells = lattice_cells(cfg)
    lattice = cells * (3 * Q * prec + 9 * prec + 16)
    o = cfg.observation
    grid = o.nx * o.ny * (64 + 3 * 4 * len(o.channels))
    full = cells * 4 * 4 * 2 if cfg.sim.full_fields else 0
    return lattice + grid + full


def disk_estimate(cfg: Config, snapshots: int) -> int:
    """Bytes of an episode file before compression: snapshots x channels x H x W float32, the
    series, and the final state (Q populations per cell)."""
    o = cfg.observation
    row = len(o.channels) * o.ny * o.nx * 4 + 8 * (8 + 2 * len(o.probes)) + 64
    if cfg.sim.full_fields:
        row += 4 * 4 * lattice_cells(cfg)
    prec = 4 if cfg.solver.precision == "fp32" else 8
    return snapshots * row + lattice_cells(cfg) * Q * prec


def available_memory() -> int | None:
    """MemAvailable from /proc/meminfo (bytes), or None where there is no such file."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(cfg: Config) -> None:
    need, free = memory_estimate(cfg), available_memory()
    if free is not None and need > 0.8 * free:
        raise ConfigError(
            f"this run needs about {need / GIB:.1f} GiB of memory ({lattice_cells(cfg):,} lattice cells at "
            f"flow.cells_per_d = {cfg.flow.cells_per_d}, a {cfg.observation.ny} x {cfg.observation.nx} observation "
            f"grid) but {free / GIB:.1f} GiB are free: lower flow.cells_per_d or observation.nx / ny")


def check_disk(cfg: Config, snapshots: int, out: Path) -> None:
    need = disk_estimate(cfg, snapshots)
    base = existing_ancestor(Path(out).parent)
    free = shutil.disk_usage(base).free
    if need > free:
        raise ConfigError(
            f"{out}: {snapshots:,} snapshots need up to {need / GIB:.1f} GiB before compression but {base} has "
            f"{free / GIB:.1f} GiB free: record fewer (sim.snapshots) or a smaller observation grid")


def existing_ancestor(path: Path) -> Path:
    p = Path(os.path.abspath(path))
    while not p.exists():
        p = p.parent
    return p


# Why a folder takes no new file, by errno, in words; the system's own text ("No such file or
# directory" for a folder that exists, on /proc) would mislead.
WRITE_REFUSED = {errno.ENOENT: "no file can be created there (a virtual file system such as /proc or /sys)",
                 errno.EACCES: "permission denied", errno.EPERM: "permission denied",
                 errno.EROFS: "a read-only file system", errno.ENOSPC: "no space left on the device"}


def _writable(base: Path, what: str, path: Path) -> None:
    """Refuse a folder no file can be created in - tried, not inferred from permission bits (root
    passes those even on /proc)."""
    try:
        fd, tmp = tempfile.mkstemp(dir=base, prefix=".koop-write-test-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        why = WRITE_REFUSED.get(e.errno, (e.strerror or str(e)).lower())
        raise ConfigError(f"{what} {path}: cannot write in {base}: {why}; choose a writable folder") from None


def _check_parent(path: Path, what: str) -> None:
    base = existing_ancestor(path.parent)
    if not base.is_dir():
        raise ConfigError(f"{what} {path}: {base} is a file, not a folder; choose another path")
    _writable(base, what, path)


def check_output_file(path: Path | str, what: str = "--out") -> Path:
    """A file koop will write: not empty, not a folder, in a folder that exists or can be made."""
    if str(path).strip() in ("", "."):
        raise ConfigError(f"{what} is empty: give a file path, e.g. runs/sim/episode.h5")
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} {path} is an existing folder; give a file path inside it, e.g. {path / 'episode.h5'}")
    _check_parent(path, what)
    return path


def check_output_folder(path: Path | str, what: str = "--out") -> Path:
    """A folder koop will write into: not empty, not an existing file, creatable and writable."""
    if str(path).strip() == "":
        raise ConfigError(f"{what} is empty: give a folder, e.g. runs/demo")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {path} is an existing file, not a folder; give a folder path")
    if path.is_dir():
        _writable(path, what, path)
        return path
    _check_parent(path, what)
    return path
