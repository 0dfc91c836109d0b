"""Frozen, validated configuration of the flow, the solver and the observation.

A TOML file has one table per section (``[flow]``, ``[solver]``, ``[observation]``).
Every field can be overridden on the command line with ``--set section.field=value``;
overrides go through the same validation as the file. Derived quantities (tau, steps
per convective time, grid size) are properties, never typed by hand.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from taichi_cfd.errors import ConfigError, folder_given, paths_arg
from taichi_cfd.units import Units



CASES = ("unconfined", "dfg")
LATERAL = ("freeslip", "noslip")
OUTLETS = ("pressure", "convective")
COLLISIONS = ("bgk", "trt")
EQUILIBRIA = ("incompressible", "compressible")
PRECISIONS = ("fp32", "fp64")
ARCHS = ("cpu", "cuda", "vulkan", "metal")
KERNELS = ("blocked", "reference")
SIGNAL_KINDS = ("none", "constant", "chirp", "steps", "multisine", "file", "feedback")
CHANNELS = ("rho", "mx", "my", "energy", "ux", "uy", "p", "vorticity")
# DFG 2D benchmark (Schafer & Turek 1996), lengths in cylinder diameters D = 0.1 m.
DFG_LENGTH, DFG_HEIGHT, DFG_CENTRE = 22.0, 4.1, (2.0, 2.0)


def _choice(name: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ConfigError(f"{name} = {value!r} is not one of {', '.join(options)}")


@dataclass(frozen=True)
class FlowConfig:
    """The physical case: a cylinder of diameter D in a uniform (or channel) stream U."""

    case: str = "unconfined"
    """'unconfined': uniform inflow, far-field sides; 'dfg': the Schafer-Turek channel."""
    re: float = 50.0
    """Reynolds number U D / nu (U = mean inflow speed for 'dfg')."""
    u_lattice: float = 0.1
    """Inflow speed U in lattice units; Ma = U / c_s (peak speed 1.5 U for 'dfg')."""
    cells_per_d: int = 20
    """Lattice cells per cylinder diameter."""
    x_min: float = -6.0
    """Inlet position in D, cylinder centre at x = 0 ('unconfined' only)."""
    x_max: float = 18.0
    """Outlet position in D ('unconfined' only)."""
    y_half: float = 7.0
    """Half height of the domain in D; blockage D / (2 y_half) ('unconfined' only)."""
    cylinder: bool = True
    """False removes the cylinder (plain channel or uniform stream, for tests)."""
    lateral: str = "freeslip"
    """Side boundaries of the unconfined case: 'freeslip' (symmetry planes) or 'noslip'."""
    outlet: str = "pressure"
    """'pressure': rho = 1 with extrapolated velocity; 'convective': upwind d/dt + U d/dx = 0."""

    def __post_init__(self) -> None:
        _choice("flow.case", self.case, CASES)
        _choice("flow.lateral", self.lateral, LATERAL)
        _choice("flow.outlet", self.outlet, OUTLETS)
        if not self.re > 0:
            raise ConfigError(f"flow.re = {self.re} must be positive")
        if not self.u_lattice > 0:  # the upper bound is the Mach check of Config (it knows the peak speed)
            raise ConfigError(f"flow.u_lattice = {self.u_lattice}: the lattice inflow speed must be > 0; "
                              "0.05-0.1 is usual")
        if self.cells_per_d < 8:
            raise ConfigError(
                f"flow.cells_per_d = {self.cells_per_d} is too coarse to resolve the "
                "cylinder: use at least 8 (20 or more for quantitative results)")
        if self.case == "dfg":
            ny = DFG_HEIGHT * self.cells_per_d
            if abs(ny - round(ny)) > 1e-9:
                raise ConfigError(
                    f"flow.cells_per_d = {self.cells_per_d}: the DFG channel is 4.1 D high, "
                    "so cells_per_d must be a multiple of 10")
        else:
            if not (self.x_min <= -1.0 and self.x_max >= 1.0 and self.y_half >= 1.0):
                raise ConfigError(
                    f"the cylinder (radius 0.5 D at the origin) must lie inside the domain "
                    f"x in [{self.x_min}, {self.x_max}] D, |y| <= {self.y_half} D with a "
                    "margin: need x_min <= -1, x_max >= 1, y_half >= 1")
            for name in ("x_min", "x_max", "y_half"):
                v = getattr(self, name) * self.cells_per_d
                if abs(v - round(v)) > 1e-6:
                    raise ConfigError(
                        f"flow.{name} = {getattr(self, name)} D is not a whole number of "
                        f"cells at cells_per_d = {self.cells_per_d}")

    @property
    def units(self) -> Units:
        return Units(re=self.re, u_lu=self.u_lattice, cells_per_d=self.cells_per_d)

    @property
    def peak_speed_lu(self) -> float:
        """Largest inflow speed in lattice units (parabolic peak is 1.5 U)."""
        return self.u_lattice * (1.5 if self.case == "dfg" else 1.0)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the domain in D, relative to the cylinder centre."""
        if self.case == "dfg":
            (xc, yc) = DFG_CENTRE
            return (-xc, DFG_LENGTH - xc, -yc, DFG_HEIGHT - yc)
        return (self.x_min, self.x_max, -self.y_half, self.y_half)

    @property
    def blockage(self) -> float:
        """D / H, the fraction of the domain height the cylinder blocks."""
        x0, x1, y0, y1 = self.extent
        return 1.0 / (y1 - y0)


@dataclass(frozen=True)
class SolverConfig:
    """How the lattice Boltzmann equation is advanced."""

    collision: str = "trt"
    """'bgk' (single relaxation time) or 'trt' (two relaxation times, more robust)."""
    equilibrium: str = "incompressible"
    """'incompressible' (He & Luo 1997, u = j / rho_0) or 'compressible' (u = j / rho)."""
    trt_magic: float = 3.0 / 16.0
    """TRT magic parameter Lambda = (tau+ - 1/2)(tau- - 1/2); 3/16 puts bounce-back walls exactly half-way."""
    precision: str = "fp32"
    """Populations in 'fp32' (fast) or 'fp64' (for tests)."""
    arch: str = "cpu"
    """Taichi backend: 'cpu', or 'cuda' / 'vulkan' / 'metal' where present."""
    threads: int = 2
    """CPU threads for the Taichi CPU backend. 1: the steps between two divergence checks run as one
    serial launch (``Kernels.step_pairs``), which saves the per-launch overhead: the fastest per core,
    and what every Dask worker's episode runs with."""
    lanes: int = 16
    """CPU: nodes per SIMD block of the bulk kernel (16 fp32 = one AVX-512 register, 8 for
    AVX2); 1 = scalar code, which compiles faster (smoke tests). Other archs use 1."""
    kernel: str = "blocked"
    """Population layout and bulk kernel: 'blocked' (blocks of ``lanes`` nodes along y, one
    vector each: SIMD code) or 'reference' (the earlier scalar layout, for koop bench solver)."""
    check_every: float = 1.0
    """Divergence check interval in convective times D/U."""
    max_density_deviation: float = 0.2
    """Stop when |rho - 1| exceeds this anywhere in the fluid (Ma^2 effects are ~0.01)."""

    def __post_init__(self) -> None:
        _choice("solver.collision", self.collision, COLLISIONS)
        _choice("solver.precision", self.precision, PRECISIONS)
        _choice("solver.equilibrium", self.equilibrium, EQUILIBRIA)
        _choice("solver.arch", self.arch, ARCHS)
        if self.threads < 1:
            raise ConfigError(f"solver.threads = {self.threads} must be >= 1")
        _choice("solver.kernel", self.kernel, KERNELS)
        if not 1 <= self.lanes <= 64:
            raise ConfigError(f"solver.lanes = {self.lanes} must lie in 1..64 (16 for AVX-512, 8 for AVX2, 1 scalar)")
        if not 0 < self.trt_magic < 1:
            raise ConfigError(f"solver.trt_magic = {self.trt_magic} must lie in (0, 1); 3/16 or 1/4 are usual")
        if self.check_every <= 0:
            raise ConfigError(f"solver.check_every = {self.check_every} must be > 0")

    @property
    def tau_min(self) -> float:
        """Smallest relaxation time accepted for this collision operator."""
        return 0.53 if self.collision == "bgk" else 0.505


# The paper's probe (x, y) = (2.14, 0.02) D, 1.64 D behind the rear surface at x = 0.5 D; d*/2
# and 2 d* are measured from the rear surface too (Morton et al. 2018; docs/method.md).
REAR = 0.5
D_STAR = (2.14, 0.02)
NAMED_PROBES = {"d*": D_STAR, "d*/2": (round(REAR + (D_STAR[0] - REAR) / 2, 10), D_STAR[1]),
                "2d*": (round(REAR + 2 * (D_STAR[0] - REAR), 10), D_STAR[1])}


@dataclass(frozen=True)
class ObservationConfig:
    """The observation grid (the paper's 128 x 256 points) and the point probes."""

    nx: int = 256
    """Points along x."""
    ny: int = 128
    """Points along y."""
    x_min: float = -2.0
    x_max: float = 10.0
    y_min: float = -3.0
    y_max: float = 3.0
    channels: tuple[str, ...] = ("rho", "mx", "my", "energy")
    """Sampled fields: rho, mx, my, energy (conservative, as the paper), ux, uy, p, vorticity."""
    probes: tuple[tuple[float, float], ...] = (NAMED_PROBES["d*/2"], D_STAR, NAMED_PROBES["2d*"])
    """Velocity probes (x, y) in D; default d*/2, d* (the paper's (2.14, 0.02)) and 2 d*."""
    pressure: tuple[float, ...] = ()
    """Surface pressure probes: angles in degrees from the rear stagnation point (+x), counter-clockwise; C_p each."""
    noise_snr: float = 0.0
    """Measurement noise of the probes a controller sees, SNR = reference scale / noise std (U, or 1 in C_p); 0: none."""
    noise_seed: int = 0
    """Seed of the measurement noise (same seed, same noise)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        if isinstance(self.pressure, (str, bytes)) or not hasattr(self.pressure, "__iter__"):
            raise ConfigError(f"observation.pressure = {self.pressure!r}: give a list of angles in degrees, "
                              "e.g. [0, 90, 180]")
        for a in self.pressure:
            if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a):
                raise ConfigError(f"observation.pressure entry {a!r} must be a finite angle in degrees")
        object.__setattr__(self, "pressure", tuple(float(a) for a in self.pressure))
        if not (math.isfinite(self.noise_snr) and self.noise_snr >= 0):
            raise ConfigError(f"observation.noise_snr = {self.noise_snr} must be a finite number >= 0 (0: no noise)")
        if isinstance(self.noise_seed, bool) or not isinstance(self.noise_seed, int) or self.noise_seed < 0:
            raise ConfigError(f"observation.noise_seed = {self.noise_seed!r} must be a whole number >= 0")
        try:
            object.__setattr__(self, "probes", tuple(tuple(float(c) for c in p) for p in self.probes))
        except (TypeError, ValueError):
            raise ConfigError(f"observation.probes = {self.probes!r}: give a list of [x, y] points in D, "
                              "e.g. [[2.14, 0.02]]") from None
        for c in self.channels:
            _choice("observation.channels entry", c, CHANNELS)
        if not self.channels:
            raise ConfigError("observation.channels is empty: name at least one of " + ", ".join(CHANNELS))
        if self.nx < 2 or self.ny < 2:
            raise ConfigError(f"observation grid {self.ny} x {self.nx} needs at least 2 points each way")
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ConfigError("observation: need x_min < x_max and y_min < y_max")
        if not self.probes:
            raise ConfigError("observation.probes is empty: give at least one [x, y] point in D")
        for p in self.probes:
            if len(p) != 2 or not all(math.isfinite(c) for c in p):
                raise ConfigError(f"observation.probes entry {p} must be [x, y], finite numbers in D")
            if math.hypot(*p) <= 0.5:
                raise ConfigError(f"probe {p} lies inside the cylinder (radius 0.5 D at the origin)")


@dataclass(frozen=True)
class ForcingConfig:
    """The input signal of an episode (section ``[forcing]``)."""

    kind: str = "none"
    """One of none, constant, chirp, steps, multisine, file, feedback (closed loop, see taichi_cfd.policy)."""
    amplitude: float = 1.0
    """Peak |u| of constant, chirp and steps (Morton et al. 2018; u = Omega D / U: the paper's 0.3 is u ~ 1.27)."""
    u_max: float = 1.5
    """Hard bound |u| <= u_max on every signal."""
    f_lo: float = 0.05
    """Chirp start frequency, in U/D (the Re 50 shedding frequency is ~0.125)."""
    f_hi: float = 0.25
    """Chirp end frequency, in U/D."""
    sweep: float = 60.0
    """Chirp sweep duration T, D/U."""
    rest: float = 20.0
    """Zero-input rest after each sweep, D/U."""
    hold_min: float = 2.0
    """Shortest hold of a steps level, D/U."""
    hold_max: float = 10.0
    """Longest hold of a steps level, D/U."""
    seed: int = 0
    """Seed of the steps signal."""
    path: str = ""
    """CSV file for kind = 'file'."""
    tones: int = 12
    """Multisine: number of frequencies evenly spaced in [f_lo, f_hi]."""
    gain_lo: float = -1.0
    """Feedback: smallest gain K of u = K v(probe) / U (drawn per segment)."""
    gain_hi: float = 1.0
    """Feedback: largest gain K."""
    dither: float = 0.05
    """Feedback: uniform random input added per interval, |.| <= dither (exploration)."""

    def __post_init__(self) -> None:
        _choice("forcing.kind", self.kind, SIGNAL_KINDS)
        if self.u_max <= 0:
            raise ConfigError(f"forcing.u_max = {self.u_max} must be > 0")
        if not isinstance(self.tones, int) or self.tones < 1:
            raise ConfigError(f"forcing.tones = {self.tones!r} must be an integer >= 1")
        if not self.gain_lo <= self.gain_hi or self.dither < 0:
            raise ConfigError("forcing: need gain_lo <= gain_hi and dither >= 0")
        if self.kind in ("constant", "chirp", "steps", "multisine") and abs(self.amplitude) > self.u_max:
            raise ConfigError(f"forcing.amplitude = {self.amplitude} exceeds forcing.u_max = {self.u_max}")
        if not 0 <= self.f_lo <= self.f_hi:
            raise ConfigError(f"forcing: need 0 <= f_lo <= f_hi, got {self.f_lo}, {self.f_hi}")
        if self.sweep <= 0 or self.rest < 0:
            raise ConfigError("forcing: sweep must be > 0 and rest >= 0")
        if not 0 < self.hold_min <= self.hold_max:
            raise ConfigError("forcing: need 0 < hold_min <= hold_max")
        if self.kind == "file" and Path(self.path).is_dir():
            raise ConfigError(folder_given(f"forcing.path = {self.path!r}", "a CSV file"))
        if self.kind == "file" and not Path(self.path).is_file():
            raise ConfigError(f"forcing.path = {self.path!r}: CSV file not found")


@dataclass(frozen=True)
class SimConfig:
    """An episode of ``koop sim``: warm-up, recording, checkpoints, goal states."""

    snapshots: int = 400
    """Snapshots to record."""
    snapshot_interval: float = 0.5
    """Time between snapshots, D/U (~16 per shedding period at Re 50); the input may change at each."""
    warmup_min: float = 30.0
    """Shortest warm-up, D/U."""
    warmup_max: float = 300.0
    """Longest warm-up, D/U; recording starts then even if shedding has not settled (and says so)."""
    developed_tol: float = 0.02
    """Shedding counts as developed when the last 4 lift peaks agree to this relative tolerance."""
    kick: float = 1.0
    """Rotation u applied for 2 D/U at t = 5 D/U to break the symmetry (0: none)."""
    initial: str = ""
    """Episode file whose final state starts this episode (skips the warm-up): a developed
    shedding state, the Re 45 steady state (``koop sim --steady``) or the SFD base flow
    (``--base-flow``) - the last two give the near-steady wakes a controller produces."""
    lead: float = 0.0
    """D/U of unforced flow from ``initial`` before recording starts: another phase of the limit
    cycle from the same start file (a shedding period is ~7.5 D/U at Re 50)."""
    checkpoint_every: int = 50
    """Snapshots between checkpoints of the solver state."""
    full_fields: bool = False
    """Also store u, v, p and vorticity on the whole lattice at every snapshot (``fields/``, for
    ParaView via ``koop show F.h5 --xdmf``); large: 4 x nx x ny floats per snapshot."""
    steady_tol: float = 1e-3
    """--steady / --base-flow stop when both momentum residuals fall below this."""
    steady_max: float = 2000.0
    """Longest --steady / --base-flow run, D/U."""
    sfd_chi: float = 0.3
    """Selective frequency damping gain chi, U/D (must exceed the growth rate)."""
    sfd_delta: float = 10.0
    """SFD filter width Delta, D/U: cut-off 1/Delta = 0.1 rad U/D, below both the shedding (~0.8) and the
    domain's slowest acoustic mode (c_s / 4L ~ 0.4 rad U/D), which a cut-off near it lets grow."""

    def __post_init__(self) -> None:
        if self.snapshots < 1:
            raise ConfigError(f"sim.snapshots = {self.snapshots} must be >= 1")
        if self.snapshot_interval <= 0:
            raise ConfigError(f"sim.snapshot_interval = {self.snapshot_interval} must be > 0")
        if not 0 <= self.warmup_min <= self.warmup_max:
            raise ConfigError("sim: need 0 <= warmup_min <= warmup_max")
        if self.checkpoint_every < 1:
            raise ConfigError("sim.checkpoint_every must be >= 1")
        if self.steady_tol <= 0 or self.sfd_chi <= 0 or self.sfd_delta <= 0:
            raise ConfigError("sim: steady_tol, sfd_chi and sfd_delta must be > 0")
        if self.initial and Path(self.initial).is_dir():
            raise ConfigError(folder_given(f"sim.initial = {self.initial!r}", "an episode file"))
        if self.initial and not Path(self.initial).is_file():
            raise ConfigError(f"sim.initial = {self.initial!r}: episode file not found")
        if not (math.isfinite(self.lead) and self.lead >= 0):
            raise ConfigError(f"sim.lead = {self.lead} must be a finite time >= 0 (D/U)")
        if self.lead > 0 and not self.initial:
            raise ConfigError("sim.lead applies to a start from sim.initial; without one the warm-up "
                              "(sim.warmup_min / warmup_max) sets where recording starts")


# [observation] fields added after the format was fixed: left out of Config.to_dict at these defaults
OPTIONAL_OBSERVATION: dict[str, Any] = {"pressure": (), "noise_snr": 0.0, "noise_seed": 0}

SECTIONS: dict[str, type] = {"flow": FlowConfig, "solver": SolverConfig, "observation": ObservationConfig,
                             "sim": SimConfig, "forcing": ForcingConfig}


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration; cross-section checks live here."""

    flow: FlowConfig = field(default_factory=FlowConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    forcing: ForcingConfig = field(default_factory=ForcingConfig)

    def __post_init__(self) -> None:
        u = self.flow.units
        if u.tau < self.solver.tau_min:
            hint = " or switch to solver.collision = 'trt'" if self.solver.collision == "bgk" else ""
            raise ConfigError(
                f"tau = {u.tau:.4f} is unstable (need >= {self.solver.tau_min} for "
                f"{self.solver.collision}): lower flow.re, raise flow.cells_per_d or "
                f"flow.u_lattice{hint}")
        ma = self.flow.peak_speed_lu / math.sqrt(1 / 3)
        if ma > 0.3:
            raise ConfigError(
                f"Mach number {ma:.3f} > 0.3 breaks the weakly compressible limit: lower "
                f"flow.u_lattice (now {self.flow.u_lattice}; 0.1 or less is usual)")
        n = self.sim.snapshot_interval * u.steps_per_tc
        if abs(n - round(n)) > 1e-6 * n:
            raise ConfigError(
                f"sim.snapshot_interval = {self.sim.snapshot_interval} D/U is {n:.3f} time steps: choose "
                f"a multiple of the step {1 / u.steps_per_tc:.6g} D/U")
        x0, x1, y0, y1 = self.flow.extent
        o = self.observation
        h = 1.0 / self.flow.cells_per_d
        if o.x_min < x0 or o.x_max > x1 - h or o.y_min < y0 + h / 2 or o.y_max > y1 - h / 2:
            raise ConfigError(
                f"observation grid x in [{o.x_min}, {o.x_max}], y in [{o.y_min}, {o.y_max}] D "
                f"leaves the domain x in [{x0}, {x1}], y in [{y0}, {y1}] D: shrink it or "
                "enlarge the domain")
        for p in o.probes:
            if not (x0 <= p[0] <= x1 - h and y0 + h / 2 <= p[1] <= y1 - h / 2):
                raise ConfigError(f"probe {p} lies outside the domain x in [{x0}, {x1}], y in [{y0}, {y1}] D")
        if o.pressure and not self.flow.cylinder:
            raise ConfigError("observation.pressure samples the cylinder's surface: it needs flow.cylinder = true")

    def to_dict(self) -> dict[str, Any]:
        """The config as plain data; the optional observation fields (OPTIONAL_OBSERVATION) are left
        out at their defaults, so that a config without them has the same JSON (episode attributes,
        checkpoints, manifests) as before they existed."""
        out = dataclasses.asdict(self)
        o = out["observation"]
        for name, default in OPTIONAL_OBSERVATION.items():
            if o.get(name) == default:
                del o[name]
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        unknown = set(data) - set(SECTIONS)
        if unknown:
            raise ConfigError(f"unknown config section(s) {sorted(unknown)}; known: {sorted(SECTIONS)}")
        return cls(**{name: build_section(SECTIONS[name], data.get(name, {}), name) for name in SECTIONS})


def check_fields(cls: type, data: dict[str, Any], name: str) -> None:
    """Refuse keys that are not fields of dataclass ``cls`` (section ``name``) and values of the
    wrong scalar type, naming the field."""
    names = {f.name for f in fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown field(s) {sorted(unknown)} in [{name}]; known: {sorted(names)}")
    for f in fields(cls):
        if f.name in data:
            check_type(f"{name}.{f.name}", str(f.type), data[f.name])


def build_section(cls: type, data: dict[str, Any], name: str):
    """Construct dataclass ``cls`` from a dict, refusing unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"[{name}] must be a table, got {data!r}")
    check_fields(cls, data, name)
    try:
        return cls(**data)
    except (TypeError, ValueError) as e:  # values of the wrong shape reaching the checks
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"[{name}]: {e}") from None


def check_type(key: str, annotation: str, value: Any) -> None:
    """Refuse a value of the wrong scalar type (int, float, bool, str), or a non-finite number,
    naming the field: '--set sim.snapshots=5.5' must not reach the simulation."""
    if annotation == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} must be true or false")
    elif annotation == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r} must be a whole number")
    elif annotation == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r} must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r} must be a finite number")
    elif annotation == "str" and not isinstance(value, str):
        raise ConfigError(f"{key} = {value!r} must be a string")


def parse_override(text: str) -> tuple[str, str, Any]:
    """'section.field=value' -> (section, field, value); value parsed as TOML, else a string."""
    key, sep, raw = text.partition("=")
    section, dot, name = key.strip().partition(".")
    if not sep or not dot or not name:
        raise ConfigError(f"--set {text!r}: expected section.field=value, e.g. flow.re=45")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, name.strip(), value


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Return a copy of the raw config dict with ``--set`` overrides applied."""
    out = {k: dict(v) for k, v in data.items()}
    for text in overrides:
        section, name, value = parse_override(text)
        out.setdefault(section, {})[name] = value
    return out


def replace_fields(cfg: Config, changes: dict[str, Any]) -> Config:
    """``cfg`` with ``{"section.field": value}`` changed by ``dataclasses.replace``: each value is
    checked as if it came from a file (the field exists, its type, the section's and the
    cross-section checks), so a campaign episode is refused before any run, naming the field."""
    by_section: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        section, dot, name = key.partition(".")
        if section not in SECTIONS or not dot:
            raise ConfigError(f"{key!r}: expected section.field with section one of {', '.join(SECTIONS)}")
        by_section.setdefault(section, {})[name] = value
    for section, kw in by_section.items():  # the checks of a file's section
        check_fields(SECTIONS[section], kw, section)
    try:
        return dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **kw) for s, kw in by_section.items()})
    except (TypeError, ValueError) as e:  # values of the wrong shape reaching the checks
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{', '.join(changes)}: {e}") from None


# Sections of the same TOML file that belong to the packages downstream (learn, mpc).
OTHER_SECTIONS = ("model", "train", "eval", "mpc", "pcontrol", "campaign")


def load_raw(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The TOML file as a dict of sections (``{}`` when ``path`` is None), overrides applied."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if p.is_dir():
            raise ConfigError(folder_given(f"config file {p}", "a TOML file"))
        if not p.is_file():
            raise ConfigError(f"config file {p} not found")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{p}: not a UTF-8 text file; save the config as UTF-8 TOML") from None
        for name, value in data.items():
            if not isinstance(value, dict):
                raise ConfigError(f"{p}: [{name}] must be a table (a [{name}] header with fields under it), "
                                  f"got {name} = {value!r}")
    return apply_overrides(data, overrides)


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load the flow sections of a TOML config (defaults when ``path`` is None), overrides applied."""
    data = load_raw(path, paths_arg(overrides, "load_config: overrides", "--set entries like 'sim.snapshots=40'",
                                    empty_ok=True, strings=True))
    return Config.from_dict({k: v for k, v in data.items() if k not in OTHER_SECTIONS})
