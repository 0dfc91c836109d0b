"""``koop campaign``: many episodes as Dask distributed tasks, one ``koop sim`` file each.

A campaign is the ``[campaign]`` section of a TOML file: a list of episodes, each a name and
the field changes (``"section.field" = value``) that turn the file's flow config into that
episode (``taichi_cfd.config.replace_fields``: ``dataclasses.replace``, every value checked as
from a file), and/or a generator ``kinds x amplitudes x seeds``::

    [campaign]
    snapshots = 300
    initial = "runs/start/shedding.h5"        # start state of every episode ("" = warm up)
    [campaign.generate]
    kinds = ["chirp", "multisine", "steps"]
    amplitudes = [0.5, 1.0]
    seeds = [1, 2]
    [[campaign.episodes]]
    name = "feedback_1"
    set = { "forcing.kind" = "feedback", "forcing.seed" = 1 }

Every episode runs through ``run_episode`` (the function ``koop sim`` calls) on a worker of a
``dask.distributed`` cluster (``taichi_cfd.pool.Pool``) - a ``LocalCluster`` of cores /
``solver.threads`` worker processes by default, or the scheduler at ``--scheduler ADDRESS``. Each worker initialises
its own Taichi runtime; results come back as files on the shared output folder, never as
arrays. ``manifest.json`` records each episode's settings, path, content hash and status, and
is rewritten atomically as episodes finish. Re-running skips finished episodes (file present,
hash as recorded) and resumes interrupted ones from their checkpoints; a worker killed
mid-episode has its task retried by the scheduler, which resumes from the checkpoint; an episode
that fails for a reason a retry cannot change (it diverged, a file is bad) is recorded as failed
with its message, not rerun.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from taichi_cfd.config import ConfigError, Config, replace_fields
from taichi_cfd.datafile import DataFileError, open_episode, write_json_atomic
from taichi_cfd.errors import KoopError
from taichi_cfd.policy import PPolicy
from taichi_cfd.pool import Pool, check_workers
from taichi_cfd.resources import check_output_folder

# Taichi (taichi_cfd.episode, .runtime) and dask are imported where used: koop.config imports this at CLI start

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: its name (the file stem) and the field changes of the base config."""

    name: str
    changes: dict = field(default_factory=dict, hash=False)
    """{"section.field": value} applied to the base config by ``replace_fields``."""
    policy: dict = field(default_factory=dict, hash=False)
    """A closed-loop law instead of the config's forcing: {"kind": "pcontrol", "probe": [x, y], "gain": K,
    "u_max": u_max} and optionally "substeps" (updates per interval) and "lag" (a delayed sensor)."""

    @property
    def key(self) -> str:
        return hashlib.sha256(json.dumps([self.name, self.changes, self.policy], sort_keys=True).encode()).hexdigest()[:12]


def _entry(spec: EpisodeSpec, path: Path, **fields_) -> dict:
    """A manifest entry: the episode's settings and file, then ``fields_`` (status, ...)."""
    return {"name": spec.name, "key": spec.key, "set": spec.changes, "policy": spec.policy, "path": str(path),
            **fields_}


def expand(section: dict) -> list[EpisodeSpec]:
    """The ``[campaign]`` section -> episode specs (generator first, then the listed episodes)."""
    if not isinstance(section, dict):
        raise ConfigError("[campaign] must be a table")
    known = {"snapshots", "initial", "generate", "episodes"}
    if set(section) - known:
        raise ConfigError(f"unknown field(s) {sorted(set(section) - known)} in [campaign]; known: {sorted(known)}")
    common = {f"sim.{k}": section[k] for k in ("snapshots", "initial") if k in section}
    specs = []
    gen = section.get("generate")
    if gen:
        for k in ("kinds", "amplitudes", "seeds"):
            if not isinstance(gen.get(k), list) or not gen[k]:
                raise ConfigError(f"campaign.generate.{k} must be a non-empty list")
        for kind, amp, seed in itertools.product(gen["kinds"], gen["amplitudes"], gen["seeds"]):
            specs.append(EpisodeSpec(f"{kind}_a{amp:g}_s{seed}", {**common, "forcing.kind": kind,
                                                                   "forcing.amplitude": amp, "forcing.seed": seed}))
    for i, ep in enumerate(section.get("episodes", [])):
        if not isinstance(ep, dict) or not isinstance(ep.get("set", {}), dict):
            raise ConfigError(f"campaign.episodes[{i}] must be a table with a name and a 'set' table")
        name = str(ep.get("name") or f"episode_{i}")
        specs.append(EpisodeSpec(name, {**common, **ep.get("set", {})}))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"campaign episode names repeat: {sorted({n for n in names if names.count(n) > 1})}")
    if not specs:
        raise ConfigError("[campaign] has no episodes: give [campaign.generate] or [[campaign.episodes]]")
    return specs


def episode_config(base: Config, spec: EpisodeSpec) -> Config:
    """The resolved flow config of one episode (validated: a bad episode is refused before any run)."""
    try:
        return replace_fields(base, spec.changes)
    except ConfigError as e:
        raise ConfigError(f"campaign episode {spec.name!r}: {e}") from None


def run_one(base: Config, spec: EpisodeSpec, out_dir: str) -> dict:
    """Run (or resume) one episode on this process; returns its manifest entry. Runs on a worker."""
    from taichi_cfd.episode import checkpoint_path, resume_or_restart
    from taichi_cfd.runtime import ensure_taichi

    cfg = episode_config(base, spec)
    ensure_taichi(cfg.solver.arch, cfg.solver.threads, cfg.solver.precision)  # once per worker process
    path = Path(out_dir) / f"{spec.name}.h5"
    policy = None
    if spec.policy:
        xy = tuple(spec.policy["probe"])
        probes = list(cfg.observation.probes)
        policy = PPolicy(probes.index(xy), xy, float(spec.policy["gain"]), float(spec.policy["u_max"]),
                         substeps=int(spec.policy.get("substeps", 1)), lag=int(spec.policy.get("lag", 0)))
    t0 = time.perf_counter()
    resume = checkpoint_path(path).exists()
    running = Path(out_dir) / ".running" / f"{spec.name}.pid"  # which process runs what, while it runs
    running.parent.mkdir(exist_ok=True)
    running.write_text(str(os.getpid()))
    try:
        info = resume_or_restart(cfg, path, progress=False, policy=policy)
    except KoopError as e:  # deterministic (a divergence, a bad file): recorded, not retried by Dask
        return _entry(spec, path, status="failed", error=str(e).splitlines()[0], worker_pid=os.getpid())
    finally:
        running.unlink(missing_ok=True)
    with open_episode(path) as ep:
        digest = str(ep.attrs["content_hash"])
    return _entry(spec, path, content_hash=digest, status="done", snapshots=info.snapshots, resumed=resume,
                  wall_s=time.perf_counter() - t0, worker_pid=os.getpid())


@dataclass(frozen=True)
class Campaign:
    """A campaign folder and its manifest (``to_dict()``: manifest.json): the base config and one
    entry per episode ({name, key, set, policy, path, status, ...}: pending, done or failed)."""

    folder: Path
    config: dict
    episodes: dict[str, dict]
    wall_s: float | None = None  # of the last run that had episodes to run

    def to_dict(self) -> dict:
        d = {"config": self.config, "episodes": self.episodes}
        return d if self.wall_s is None else {**d, "wall_s": self.wall_s}

    def files(self, status: str = "done") -> list[Path]:
        """The episode files of that status (recorded paths, else beside the manifest)."""
        return [_episode_path(self.folder, e["path"]) for e in self.episodes.values() if e.get("status") == status]

    def unfinished(self) -> list[str]:
        """Names of the episodes that are not done (the same command retries them)."""
        return [e["name"] for e in self.episodes.values() if e["status"] != "done"]

    def rows(self) -> list[tuple[str, ...]]:
        """One row per episode, under ``COLUMNS``."""
        return [(e["name"], e["status"], str(e.get("snapshots", "")), f"{e.get('wall_s', 0):.0f}",
                 str(e.get("resumed", ""))) for e in self.episodes.values()]


def read_manifest(out_dir: Path) -> dict:
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return {"episodes": {}}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e}); move it away to start the campaign afresh") from None


def finished(entry: dict | None, spec: EpisodeSpec) -> bool:
    """A manifest entry that is done, for these settings, with its file present and unchanged."""
    if not entry or entry.get("status") != "done" or entry.get("key") != spec.key:
        return False
    try:
        with open_episode(entry["path"]) as ep:
            return str(ep.attrs.get("content_hash")) == entry["content_hash"] and not ep.truncated
    except DataFileError:
        return False


def default_workers(threads: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(threads, 1))


def run_campaign(base: Config, specs: list[EpisodeSpec], out_dir: Path, scheduler: str | None = None,
                 workers: int | None = None, progress: bool = True, log=print) -> Campaign:
    """Run every unfinished episode (``base`` with the spec's changes) on Dask; returns the campaign
    (its manifest also ``out_dir/manifest.json``)."""
    return run_campaigns(base, [(specs, out_dir)], scheduler, workers, progress, log)[0]


def run_campaigns(base: Config, groups: list[tuple[list[EpisodeSpec], Path]], scheduler: str | None = None,
                  workers: int | None = None, progress: bool = True, log=print) -> list[Campaign]:
    """Several campaigns - (specs, out_dir) each, one manifest per folder - as one set of tasks on one pool,
    submitted in order (the longest first keeps the workers busy: no worker waits for one campaign's last
    episode while the next campaign's are still to come); returns each folder's campaign."""
    check_workers(workers, "one per {solver.threads} cores")
    folders = [check_output_folder(out_dir) for _, out_dir in groups]
    cfgs = [episode_config(base, s) for specs, _ in groups for s in specs]  # every episode validated before any runs
    pending = [_pending(base, specs, folder, log) for (specs, _), folder in zip(groups, folders)]
    todo = [(s, folder, manifest) for (manifest, specs), folder in zip(pending, folders) for s in specs]
    if todo:
        t0 = time.perf_counter()
        pool = Pool(workers or min(default_workers(cfgs[0].solver.threads), len(todo)), scheduler)
        try:
            _run_pending(pool, base, todo, progress, log)
        finally:
            pool.close()
        wall = time.perf_counter() - t0
        for (manifest, specs), folder in zip(pending, folders):
            if specs:  # the folders that had episodes to run: this run's wall time
                manifest["wall_s"] = wall
                write_json_atomic(folder / MANIFEST, manifest)
    return [Campaign(folder, manifest["config"], manifest["episodes"], manifest.get("wall_s"))
            for (manifest, _), folder in zip(pending, folders)]


def _pending(base: Config, specs: list[EpisodeSpec], out_dir: Path, log) -> tuple[dict, list[EpisodeSpec]]:
    """The manifest with ``base`` as its config and every unfinished episode marked pending (written
    to disk), and those episodes, in the order of ``specs``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(out_dir)
    manifest["config"] = base.to_dict()
    entries = manifest.setdefault("episodes", {})
    todo = [s for s in specs if not finished(entries.get(s.name), s)]
    for s in todo:
        entries[s.name] = _entry(s, out_dir / f"{s.name}.h5", status="pending")
    write_json_atomic(out_dir / MANIFEST, manifest)
    skipped = len(specs) - len(todo)
    if skipped:
        log(f"[campaign] {skipped} of {len(specs)} episodes already finished: skipped")
    return manifest, todo


def _run_pending(pool, base: Config, todo: list[tuple[EpisodeSpec, Path, dict]], progress: bool, log) -> None:
    """Every episode of ``todo`` - (spec, its folder, that folder's manifest) - as a task on ``pool`` (retried when
    its worker dies); each entry of its manifest is replaced by the episode's result, and the manifest rewritten,
    as it finishes."""
    from dask.distributed import as_completed

    client = pool.start()
    log(f"[campaign] {len(todo)} episodes on {len(client.scheduler_info()['workers'])} Dask workers; "
        f"dashboard {client.dashboard_link}")
    # the task's key names the folder too: the same episode in two folders is two tasks, not one
    owner = {pool.submit(run_one, base, s, str(folder), retries=3,
                         key=f"episode-{s.key}-{hashlib.sha256(str(folder).encode()).hexdigest()[:8]}"):
             (s, folder, manifest) for s, folder, manifest in todo}
    cols = (TextColumn("[bold]campaign"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TimeRemainingColumn(), TextColumn("{task.fields[last]}"))
    with Progress(*cols, disable=not progress) as bar:
        task = bar.add_task("campaign", total=len(todo), last="")
        for fut in as_completed(list(owner)):
            spec, folder, manifest = owner[fut]
            entries, name = manifest["episodes"], spec.name
            try:
                entries[name] = fut.result()
            except Exception as e:  # a failed episode is recorded, the others go on
                entries[name] = {**entries[name], "status": "failed", "error": str(e).splitlines()[0]}
            write_json_atomic(folder / MANIFEST, manifest)
            bar.update(task, advance=1, last=f"{name}: {entries[name]['status']}")


def manifest_files(path: Path, status: str = "done") -> list[Path]:
    """The episode files of a manifest (for ``koop train --data DIR/manifest.json``)."""
    folder = Path(path).parent if Path(path).name == MANIFEST else Path(path)
    m = read_manifest(folder)
    return Campaign(folder, m.get("config", {}), m["episodes"]).files(status)


def _episode_path(folder: Path, recorded: str) -> Path:
    """The recorded path (relative to the working folder the campaign ran in), or, where that
    does not exist - the campaign was run elsewhere or moved - the file of that name beside the manifest."""
    p = Path(recorded)
    return p if p.exists() or not (folder / p.name).exists() else folder / p.name


COLUMNS = ("episode", "status", "snapshots", "wall s", "resumed")
