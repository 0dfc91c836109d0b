"""The episode file (HDF5): snapshots of the flow, the inputs, forces, probes, residuals.

Layout (N snapshots, C channels, H x W observation grid, P probes)::

    snapshots  (N, C, H, W) float32   chunked one snapshot per chunk, gzip-compressed
    u          (N,)   float64         input applied after each snapshot (held for one interval)
    t          (N,)   float64         time of each snapshot, D/U, from the start of recording
    cd, cl     (N,)   float64         drag and lift coefficients at the snapshots
    probes     (N, P, 2) float64      (u, v) / U at the probe points
    probe_xy   (P, 2) float64         probe coordinates, D
    residual   (N, 2) float64         x- and y-momentum residuals (PyFR definition)
    row_hash   (N,)   bytes           SHA-256 of each snapshot row; content_hash hashes them
    final_state (Q, nx, ny)           solver populations after the last snapshot (to continue)
    control/<name> (N,) float64       closed-loop episodes: the controller's columns (qp_ms, ...)
    fields/<name> (N, ny, nx) float32 sim.full_fields: u, v, p, vorticity on the whole lattice

    optional, only when configured (readers of the files without them need nothing new; the
    format_version is unchanged, since every earlier field keeps its meaning):
    pressure   (N, M) float64         [observation] pressure: surface C_p (clean)
    pressure_angle (M,) float64       their angles, degrees from the rear stagnation point, ccw
    pressure_xy (M, 2) float64        the points sampled, D (radius 0.5 + 1.5 cells)
    probes_noisy   (N, P, 2) float64  [observation] noise_snr > 0: the probes as the controller saw them
    pressure_noisy (N, M) float64     the same for C_p (with pressure probes)

    attrs: format, format_version, kind (episode | steady | base_flow), config (JSON),
           channels (JSON), grid_extent [x_min, x_max, y_min, y_max], grid_shape [H, W],
           re, version, content_hash, truncated, plus the run summary (JSON)

A file is written under a temporary name and renamed when complete, or when an
interrupted run closes it marked ``truncated``; a crash leaves no file at the final path.
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import h5py
import numpy as np

from taichi_cfd.errors import DataFileError, folder_given

FORMAT = "koop-episode"
FULL_FIELDS = ("u", "v", "p", "vorticity")  # sim.full_fields: fields/<name> (N, ny, nx) on the lattice
FORMAT_VERSION = 1
SERIES = ("u", "t", "cd", "cl")
SENSORS = ("pressure", "probes_noisy", "pressure_noisy")  # optional per-row datasets (N, ...)



def package_version() -> str:
    try:
        return version("koop")
    except Exception:  # running from a source tree without installation
        return "0+unknown"


def fsync_path(path: Path) -> None:
    """Flush a written file to disk before it is renamed into place (a power cut then leaves the
    old file or the new one, never an empty one)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path | str):
    """``with atomic_path(p) as tmp: write(tmp)``: the one way koop writes a file. ``tmp`` sits beside
    ``p`` with the same suffix (so writers that infer the format from it still do); when the block
    ends it is flushed to disk and renamed over ``p`` (a crash leaves the old file or the new one,
    never a torn one); when the block raises it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> Path:
    """Write text through ``atomic_path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json_atomic(path: Path, obj: dict) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2, default=float))


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


class EpisodeWriter:
    """Append snapshots to ``PATH.partial``; ``close(truncated)`` renames it to ``PATH``."""

    def __init__(self, path: str | Path, channels: tuple[str, ...], grid_shape: tuple[int, int],
                 probe_xy: np.ndarray, attrs: dict, resume_rows: int | None = None,
                 columns: tuple[str, ...] = (), full_shape: tuple[int, int] | None = None,
                 pressure_angle: np.ndarray | None = None, pressure_xy: np.ndarray | None = None,
                 noisy: bool = False):
        self.path = Path(path)
        m = 0 if pressure_angle is None else len(pressure_angle)
        # the optional sensor datasets (SENSORS) this file has, and their row shapes
        self.sensors = {name: shape for name, shape, on in (
            ("pressure", (m,), m > 0), ("probes_noisy", (len(probe_xy), 2), noisy),
            ("pressure_noisy", (m,), noisy and m > 0)) if on}
        self.columns = tuple(columns)  # controller columns, control/<name> (N,)
        self.full = ["fields/" + n for n in FULL_FIELDS] if full_shape else []  # (N, ny, nx) each
        self.tmp = partial_path(self.path)
        self._ds: dict[str, h5py.Dataset] | None = None  # by append
        self.path.parent.mkdir(parents=True, exist_ok=True)
        c, (h, w), p = len(channels), grid_shape, len(probe_xy)
        if resume_rows is not None:
            if not self.tmp.exists() and self.path.exists():
                os.replace(self.path, self.tmp)  # a truncated file goes back to work
            if not self.tmp.exists():
                raise DataFileError(f"{self.tmp}: nothing to resume (no partial file)")
            self.f = h5py.File(self.tmp, "r+")
            self.n = resume_rows
            for name in ("snapshots", "probes", "residual", "row_hash", *SERIES, *self._control, *self.full,
                         *self.sensors):
                if name not in self.f or self.f[name].shape[0] < resume_rows:
                    raise DataFileError(f"{self.tmp}: field {name!r} has fewer rows than the checkpoint")
                self.f[name].resize(resume_rows, axis=0)
            return
        self.f = h5py.File(self.tmp, "w")
        self.n = 0
        self.f.create_dataset("snapshots", (0, c, h, w), maxshape=(None, c, h, w), dtype="f4",
                              chunks=(1, c, h, w), compression="gzip", compression_opts=1, shuffle=True)
        for name in SERIES:
            self.f.create_dataset(name, (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        self.f.create_dataset("probes", (0, p, 2), maxshape=(None, p, 2), dtype="f8", chunks=(1024, p, 2))
        self.f.create_dataset("residual", (0, 2), maxshape=(None, 2), dtype="f8", chunks=(1024, 2))
        self.f.create_dataset("row_hash", (0,), maxshape=(None,), dtype="S64", chunks=(1024,))
        for name in self._control:
            self.f.create_dataset(name, (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        for name in self.full:
            fh, fw = full_shape
            self.f.create_dataset(name, (0, fh, fw), maxshape=(None, fh, fw), dtype="f4", chunks=(1, fh, fw),
                                  compression="gzip", compression_opts=1, shuffle=True)
        for name, shape in self.sensors.items():
            self.f.create_dataset(name, (0, *shape), maxshape=(None, *shape), dtype="f8", chunks=(1024, *shape))
        if m:
            self.f.create_dataset("pressure_angle", data=np.asarray(pressure_angle, float))
            self.f.create_dataset("pressure_xy", data=np.asarray(pressure_xy, float).reshape(m, 2))
        self.f.create_dataset("probe_xy", data=np.asarray(probe_xy, float))
        a = self.f.attrs
        a["format"], a["format_version"], a["version"] = FORMAT, FORMAT_VERSION, package_version()
        a["channels"] = json.dumps(list(channels))
        a["grid_shape"] = list(grid_shape)
        a["truncated"] = True
        for k, v in attrs.items():
            a[k] = v

    @property
    def _control(self) -> list[str]:
        return [f"control/{c}" for c in self.columns]

    def append(self, snapshot: np.ndarray, u: float, t: float, cd: float, cl: float,
               probes: np.ndarray, residual: np.ndarray, control: dict[str, float] | None = None,
               full: np.ndarray | None = None, pressure: np.ndarray | None = None,
               probes_noisy: np.ndarray | None = None, pressure_noisy: np.ndarray | None = None) -> None:
        """One row; ``pressure`` (M,) and the noisy copies go to the datasets the file was made with
        (``self.sensors``), which must then be given; the row hash covers them too."""
        k = self.n
        given = {"pressure": pressure, "probes_noisy": probes_noisy, "pressure_noisy": pressure_noisy}
        extra = {}
        for name in self.sensors:
            if given[name] is None:
                raise ValueError(f"{self.path}: the file has a {name!r} dataset: give its row")
            extra[name] = np.asarray(given[name], float)
        if self._ds is None:  # the datasets' handles, looked up once (a lookup by name costs ~0.2 ms)
            self._ds = {name: self.f[name] for name in ("snapshots", "probes", "residual", "row_hash", *SERIES,
                                                         *self._control, *self.full, *self.sensors)}
        d = self._ds
        for ds in d.values():
            ds.resize(k + 1, axis=0)
        for name, field in zip(self.full, full if full is not None else []):
            d[name][k] = field
        for c in self.columns:
            d[f"control/{c}"][k] = float((control or {}).get(c, np.nan))
        snap = np.ascontiguousarray(snapshot, dtype=np.float32)
        d["snapshots"][k] = snap
        row = np.array([u, t, cd, cl], float)
        for name, v in zip(SERIES, row):
            d[name][k] = v
        d["probes"][k] = probes
        d["residual"][k] = residual
        for name, v in extra.items():
            d[name][k] = v
        h = hashlib.sha256(snap.tobytes() + row.tobytes() + np.asarray(probes, float).tobytes()
                           + b"".join(v.tobytes() for v in extra.values()))
        d["row_hash"][k] = h.hexdigest().encode()
        self.n = k + 1

    def flush(self) -> None:
        self.f.flush()

    def discard(self) -> None:
        """Close and delete the partial file (a run that cannot be finished or resumed)."""
        self.f.close()
        self.tmp.unlink(missing_ok=True)

    def close(self, truncated: bool, attrs: dict | None = None, final_state: np.ndarray | None = None) -> Path:
        """Finish the file: summary attributes, content hash, then rename to the final path."""
        a = self.f.attrs
        for k, v in (attrs or {}).items():
            a[k] = v
        if final_state is not None:
            if "final_state" in self.f:
                del self.f["final_state"]
            self.f.create_dataset("final_state", data=final_state, compression="gzip", compression_opts=1)
        a["content_hash"] = hashlib.sha256(b"".join(self.f["row_hash"][: self.n])).hexdigest()
        a["truncated"] = bool(truncated)
        self.f.close()
        fsync_path(self.tmp)
        os.replace(self.tmp, self.path)
        return self.path


@dataclass
class Episode:
    """An opened episode file; ``snapshots`` is read lazily from the HDF5 dataset."""

    path: Path
    snapshots: h5py.Dataset
    u: np.ndarray
    t: np.ndarray
    cd: np.ndarray
    cl: np.ndarray
    probes: np.ndarray
    probe_xy: np.ndarray
    residual: np.ndarray
    attrs: dict
    file: h5py.File
    control: dict[str, np.ndarray] | None = None
    """Controller columns (N,) by name (closed-loop episodes), else empty."""
    pressure: np.ndarray | None = None
    """(N, M) surface C_p ([observation] pressure), None in a file without pressure probes."""
    pressure_angle: np.ndarray | None = None
    """(M,) their angles in degrees (0 = rear stagnation point, counter-clockwise), or None."""
    pressure_xy: np.ndarray | None = None
    """(M, 2) the points sampled, D, or None."""
    probes_noisy: np.ndarray | None = None
    """(N, P, 2) the probes as a controller saw them ([observation] noise_snr > 0), else None."""
    pressure_noisy: np.ndarray | None = None
    """(N, M) the C_p a controller saw, else None."""

    @property
    def channels(self) -> list[str]:
        return json.loads(self.attrs["channels"])

    @property
    def config(self) -> dict:
        return json.loads(self.attrs["config"])

    @property
    def truncated(self) -> bool:
        return bool(self.attrs.get("truncated", False))

    def final_state(self) -> np.ndarray:
        if "final_state" not in self.file:
            raise DataFileError(f"{self.path}: field 'final_state' is missing (the run was interrupted)")
        return self.file["final_state"][...]

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_episode(path: str | Path) -> Episode:
    """Open and check an episode file; every problem names the file and the field."""
    path = Path(path)
    if path.is_dir():
        raise DataFileError(folder_given(str(path), "an episode file (.h5, written by koop sim)"))
    if not path.is_file():
        raise DataFileError(f"{path}: no such episode file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataFileError(f"{path}: not an HDF5 file ({e})") from None
    try:
        if f.attrs.get("format") != FORMAT:
            raise DataFileError(f"{path}: attribute 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        if int(f.attrs.get("format_version", -1)) != FORMAT_VERSION:
            raise DataFileError(f"{path}: format_version {f.attrs.get('format_version')} is not {FORMAT_VERSION}")
        for name in ("snapshots", "probes", "probe_xy", "residual", *SERIES):
            if name not in f:
                raise DataFileError(f"{path}: field {name!r} is missing")
        for name in ("config", "channels", "grid_shape"):
            if name not in f.attrs:
                raise DataFileError(f"{path}: attribute {name!r} is missing")
        snaps = f["snapshots"]
        n = snaps.shape[0]
        channels = json.loads(f.attrs["channels"])
        h, w = (int(x) for x in f.attrs["grid_shape"])
        if snaps.ndim != 4 or snaps.shape[1:] != (len(channels), h, w):
            raise DataFileError(f"{path}: field 'snapshots' has shape {snaps.shape}, expected (N, {len(channels)}, {h}, {w})")
        series = {k: f[k][...] for k in SERIES}
        for k, v in series.items():
            if v.shape != (n,):
                raise DataFileError(f"{path}: field {k!r} has shape {v.shape}, expected ({n},)")
        probes, pxy, res = f["probes"][...], f["probe_xy"][...], f["residual"][...]
        if probes.shape != (n, len(pxy), 2):
            raise DataFileError(f"{path}: field 'probes' has shape {probes.shape}, expected ({n}, {len(pxy)}, 2)")
        if res.shape != (n, 2):
            raise DataFileError(f"{path}: field 'residual' has shape {res.shape}, expected ({n}, 2)")
        sensors = {k: f[k][...] for k in ("pressure", "pressure_angle", "pressure_xy", *SENSORS) if k in f}
        m = len(sensors["pressure_angle"]) if "pressure_angle" in sensors else 0
        want = {"pressure": (n, m), "pressure_angle": (m,), "pressure_xy": (m, 2),
                "probes_noisy": (n, len(pxy), 2), "pressure_noisy": (n, m)}
        if ("pressure" in sensors) != ("pressure_angle" in sensors):
            raise DataFileError(f"{path}: fields 'pressure' and 'pressure_angle' come together; one is missing")
        for k, v in sensors.items():
            if v.shape != want[k]:
                raise DataFileError(f"{path}: field {k!r} has shape {v.shape}, expected {want[k]}")
    except DataFileError:
        f.close()
        raise
    except (ValueError, TypeError, KeyError) as e:  # attributes that are not JSON, not numbers
        f.close()
        raise DataFileError(f"{path}: malformed attributes ({type(e).__name__}: {str(e)[:100]}); the file is "
                            "damaged or not written by koop: simulate it again") from None
    control = {k: f["control"][k][...] for k in f["control"]} if "control" in f else {}
    return Episode(path=path, snapshots=snaps, probes=probes, probe_xy=pxy, residual=res,
                   attrs=dict(f.attrs), file=f, control=control, **series, **sensors)
