"""``koop bench``: the throughput measurements of this package, each beside its reference in the same run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from koop.console import QUICK, ConfigOpt, DeviceOpt, JsonOpt, SetOpt, done, grid, init_torch, load
from taichi_cfd.errors import ConfigError

# each command imports its benchmark (Taichi, torch, casadi, numba) when it runs: `koop --help` starts without them

bench_app = typer.Typer(no_args_is_help=True, help="Throughput measurements.")


@bench_app.command("solver")
def bench_solver(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    steps: Annotated[int, typer.Option(min=2, help="Steps per repeat of the Taichi kernels and numba on the config's "
                                       "grid (a grid with s^2 times the cells runs s^2 times fewer).")] = 400,
    numpy_steps: Annotated[int, typer.Option(min=1, help="Steps per repeat of the numpy oracle, likewise.")] = 10,
    threads: Annotated[Optional[list[int]], typer.Option("--threads", min=1, help="CPU thread counts (repeatable; default 1 and 2).")] = None,
    scale: Annotated[Optional[list[int]], typer.Option("--scale", min=1, help="Grids: cells per D times this (repeatable; default 1 and 4: the config's grid and one 16x larger).")] = None,
    repeats: Annotated[int, typer.Option(min=1, help="Repeats per implementation (best is reported).")] = 5,
    reference: Annotated[bool, typer.Option("--reference/--no-reference", help="Also time the earlier scalar-layout kernel.")] = True,
    json_: JsonOpt = False,
) -> None:
    """Time the full cylinder step beside the earlier kernel, a numba loop nest, numpy and a memory copy."""
    from koop.benchmarks import solver as b

    r = b.bench_solver(load(config, set_).sim, threads=tuple(threads or (1, 2)), scales=tuple(scale or (1, 4)),
                       steps=steps, numpy_steps=numpy_steps, repeats=repeats, reference=reference)
    grid(b.title(r), b.COLUMNS, b.rows(r))
    done(r, json_)


@bench_app.command("train")
def bench_train_cmd(
    configs: Annotated[Optional[list[Path]], typer.Option("--config", "-c", help="Configs to time (repeatable).")] = None,
    batches: Annotated[int, typer.Option(min=1, help="Timed training batches per setting (after one warm-up).")] = 2,
    device: DeviceOpt = "cpu",
    json_: JsonOpt = False,
) -> None:
    """Training throughput (frames/s, windows/s) for the quick and paper configs, fp32 vs bf16."""
    from koop.benchmarks.train import bench_train, table

    init_torch(device, 2)
    results = {}
    for path in configs or [QUICK, Path("configs/paper.toml")]:
        project = load(path, None)
        results[path.stem] = bench_train(project.sim, project.learn, n_batches=batches, device=device)
    grid("koop bench train (one training step = encode, fit A, roll out, decode, backward)", *table(results))
    done(results, json_)


@bench_app.command("mpc")
def bench_mpc_cmd(
    model: Annotated[Optional[Path], typer.Option("--model", "-m", help="Model folder; without one, a random stable "
                                                  "32-state system.")] = None,
    run: Annotated[Optional[Path], typer.Option("--run", help="A koop mpc run folder whose QPs are replayed.")] = None,
    solves: Annotated[int, typer.Option(min=1, help="QPs in the sequence.")] = 200,
    config: ConfigOpt = QUICK,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Every QP plugin on the same recorded sequence of QPs: ms per solve, iterations, deviation."""
    from koop.benchmarks.mpc import bench_mpc, table

    project = load(config, set_)
    init_torch("cpu", 1)
    r = bench_mpc(project.control.mpc, model=model, run=run, solves=solves)
    grid(f"koop bench mpc: {r['solves']} QPs of {r['horizon']} inputs ({r['source']})", *table(r))
    done(r, json_)


@bench_app.command("campaign")
def bench_campaign_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = QUICK,
    episodes: Annotated[int, typer.Option(min=1, help="N, the episodes of the timed campaigns.")] = 4,
    snapshots: Annotated[int, typer.Option(min=1, help="Snapshots per episode.")] = 40,
    workers: Annotated[int, typer.Option(min=1, help="Dask workers of the parallel run (1 solver thread each).")] = 2,
    initial: Annotated[Optional[Path], typer.Option(help="Start every episode from this file's final state "
                                                    "(default: the config's warm-up).")] = None,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Wall time of N episodes as one Dask campaign (serial and parallel) against N x one episode."""
    from koop.benchmarks.campaign import bench_campaign, table

    project = load(config, set_)
    r = bench_campaign(str(config), episodes, snapshots, project.sim.solver.threads, workers,
                       None if initial is None else str(initial), tuple(set_ or ()))
    grid(f"koop bench campaign: {episodes} episodes of {snapshots} snapshots ({config})",
          *table(r, episodes, snapshots, workers))
    done(r, json_)


@bench_app.command("env")
def bench_env_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML config.")] = QUICK,
    steps: Annotated[int, typer.Option(min=1, help="Environment steps timed (after reset).")] = 100,
    obs: Annotated[str, typer.Option(help="Observation: probes, forces or snapshot.")] = "probes",
    json_: JsonOpt = False,
) -> None:
    """Gymnasium environment steps per second, and the fraction of the time spent in the solver."""
    try:
        from koop.benchmarks.env import bench_env, table
    except ImportError:
        raise ConfigError('the environment needs gymnasium: pip install -e ".[rl]"') from None
    r = bench_env(str(config), steps=steps, obs=obs)
    grid(f"koop bench env ({config}, obs = {obs})", *table(r))
    done(r, json_)
