"""Running cells: one in this process, many on a local process pool or on Ray, each failure
kept apart; ``run`` runs the grid's missing cells and rebuilds the tables.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import multiprocessing
import os
import pathlib
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

from testbed import atomic, ray_jobs
from testbed.experiments.active_inference import run_active_inference
from testbed.experiments.dqn import run_dqn
from testbed.experiments.evaluation import EVALUATION_PROTOCOL
from testbed.experiments.kept_models import model_fingerprint
from testbed.experiments.protocols import PROTOCOLS, TASKS, Cell, Protocol, cells_for, silent
from testbed.experiments.provenance import cell_provenance
from testbed.experiments.report import report, seed_ranges
from testbed.experiments.reuse import kept_source_model, source_folder
from testbed.experiments.store import (
    cell_of,
    cell_path,
    check_folder,
    evaluated_before_resets,
    explored_by_timesteps,
    is_done,
    read_stored,
    settings_record,
    store_cell,
    stored_cell,
    stored_seeds,
)
from testbed.experiments.wording import cells
from training.devices import check_device_name, describe_device, resolve_device


@contextlib.contextmanager
def _sigterm_unwinds():
    """Turn SIGTERM (``kill``, a scheduler stopping the job) into ``SystemExit`` while a cell
    runs, so its work folder (a racing dataset of 1,000 episodes is ~12 GB) is removed."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers; a thread's cell relies on its caller
        return

    def unwind(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the cleanup
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, unwind)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def compute_cell(cell: Cell, protocol: Protocol, reused: dict | None = None,
                 phases: bool = False, device: str = "auto") -> dict:
    """Run one cell (with ``reused``, :func:`kept_source_model`'s files); returns its result
    (the cell's fields, its scores, where it ran, its wall time). ``phases``: print each
    phase and the evaluation's progress, timed and named by the cell (a log of hour-long
    cells shows where each one is, from a pool or Ray worker as well). ``device``, a
    :mod:`training.devices` name, is resolved where the cell runs."""
    started, made_by = time.perf_counter(), cell_provenance()
    say = functools.partial(_print_phase, cell) if phases else silent
    device = resolve_device(device)
    with _sigterm_unwinds():
        if cell.agent in protocol.active_inference:
            with tempfile.TemporaryDirectory(prefix="aif-cell-") as work:
                result = run_active_inference(cell, protocol, pathlib.Path(work), reused, say,
                                              device)
        else:
            result = run_dqn(cell, protocol, say, device)
    ran_on = describe_device(device if _uses_device(cell, protocol) else "cpu")
    return {**dataclasses.asdict(cell), **result, "evaluation_protocol": EVALUATION_PROTOCOL,
            "device": ran_on, "wall_seconds": round(time.perf_counter() - started, 1),
            "provenance": made_by}


def _uses_device(cell: Cell, protocol: Protocol) -> bool:
    """Whether the cell computes on ``--device``: an active-inference cell or a CNN DQN (an
    MLP DQN learns on the CPU)."""
    return cell.agent in protocol.active_inference or cell.agent == "dqn-cnn"


def _print_phase(cell: Cell, text: str) -> None:
    """One whole line in one write: workers share the stdout, and ``print`` writes the line
    and its newline apart, so another worker's line could land between them."""
    sys.stdout.write(f"{time.strftime('%H:%M:%S')} {cell.name}: {text}\n")
    sys.stdout.flush()


def run_cell(cell: Cell, protocol: Protocol, out: pathlib.Path) -> dict:
    """Run one cell and store its result atomically; returns the result."""
    return store_cell(compute_cell(cell, protocol, kept_source_model(out, cell, protocol)),
                      out, protocol)


class CellsFailed(RuntimeError):
    """Some cells raised; the others were stored. Each traceback is in ``OUT/failures``."""


def _cell_job(cell, protocol, reused=None, phases=False, device="auto"):  # for the pool and Ray
    """The cell's result, or ``{"failed": traceback}``: one failing cell must not take down
    the cells running beside it on the pool or the cluster."""
    try:
        return compute_cell(cell, protocol, reused, phases, device)
    except Exception:
        return _failed(cell, traceback.format_exc())


def _failed(cell: Cell, reason: str) -> dict:
    return {**dataclasses.asdict(cell), "failed": reason}


def _worker_cell_job(cell, protocol, reused=None, phases=False, device="auto"):
    """:func:`_cell_job` in a pool or Ray worker, which exits once SIGTERM has unwound its
    cell (a pool worker would otherwise report the exit and go on to the next cell)."""
    try:
        return _cell_job(cell, protocol, reused, phases, device)
    except SystemExit as stop:
        os._exit(stop.code if isinstance(stop.code, int) else 1)


@contextlib.contextmanager
def _pool_results(todo: list[Cell], protocol: Protocol, workers: int, out: pathlib.Path,
                  phases: bool, device: str) -> Iterator[Iterator[dict]]:
    """The cells' results from a local process pool, as they finish. If the caller stops
    early (SIGTERM, an error), the workers are terminated, each unwinding its own cell.
    Workers are forked, or spawned where the cells use CUDA (a forked child cannot use CUDA
    once its parent has)."""
    sys.stdout.flush()  # forked workers would write a copy of what is still buffered
    sys.stderr.flush()
    start = "spawn" if resolve_device(device).type == "cuda" else "fork"
    jobs = [(c, kept_source_model(out, c, protocol)) for c in todo]  # before any worker starts
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start))

    def results(futures):
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception:  # a worker that died (OOM killer, a crash) breaks the pool
                yield _failed(futures[future], traceback.format_exc())

    try:
        yield results({pool.submit(_worker_cell_job, c, protocol, reused, phases, device): c
                       for c, reused in jobs})
    except BaseException:
        processes = list((pool._processes or {}).values())  # shutdown() forgets them
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(timeout=60)
        raise
    pool.shutdown()


@contextlib.contextmanager
def _results(todo: list[Cell], protocol: Protocol, workers: int, ray_address: str | None,
             out: pathlib.Path, phases: bool = False,
             device: str = "auto") -> Iterator[Iterator[dict]]:
    """Every cell's result (or failure), from Ray, a process pool or this process. A cell
    whose arm plans with another arm's model gets that model if it is kept by then: when the
    cell is submitted (pool, Ray) or starts (this process). On Ray, ``cuda`` (or ``cuda:N``)
    gives each cell that computes on the device one GPU of the cluster, which the task sees
    as ``cuda``; Ray hides the GPUs from the other tasks, so they, and every cell under
    ``auto``, run on CPUs."""
    if ray_address is not None:  # results come back here, so nodes share no filesystem
        def on_gpu(cell):
            return device.startswith("cuda") and _uses_device(cell, protocol)

        jobs = [(c, protocol, kept_source_model(out, c, protocol), phases,
                 "cuda" if on_gpu(c) else "cpu" if device.startswith("cuda") else device)
                for c in todo]
        with contextlib.closing(ray_jobs.as_completed(
                ray_address, _worker_cell_job, jobs,
                on_error=lambda job, error: _failed(job[0], repr(error)),
                worker_output=phases, gpus=lambda job: 1 if on_gpu(job[0]) else 0)) as results:
            yield results
    elif workers > 1:
        with _pool_results(todo, protocol, workers, out, phases, device) as results:
            yield results
    else:
        yield (_cell_job(c, protocol, kept_source_model(out, c, protocol), phases, device)
               for c in todo)


def run(task: str, preset: str, seeds: int, out, workers: int = 1, ray_address=None,
        progress=print, agents: list[str] | None = None, budgets: list[int] | None = None,
        only_seeds: list[int] | None = None, phases: bool = False,
        device: str = "auto") -> list[dict]:
    """Run every missing cell (of ``agents``, ``budgets`` and ``only_seeds`` only, if given),
    then write the tables and the figure; returns all results. Two runs may share ``out``:
    cells are written atomically, the tables by one run at a time. ``phases``: each cell
    prints its phases (see :func:`compute_cell`). ``device`` (:mod:`training.devices`) is
    checked here, before any cell, unless the cells run on a Ray cluster (whose nodes may
    have GPUs this machine lacks; a local instance has this machine's)."""
    if (task, preset) not in PROTOCOLS:
        raise ValueError(f"no protocol for task {task!r} and preset {preset!r}; tasks are "
                         f"{sorted(TASKS)} and presets smoke, paper")
    protocol = PROTOCOLS[task, preset]
    unknown = set(agents or ()) - set(protocol.agents)
    if unknown:
        raise ValueError(f"unknown agents {sorted(unknown)}; {task} has {list(protocol.agents)}")
    unknown_budgets = set(budgets or ()) - set(protocol.budgets)
    if unknown_budgets:
        raise ValueError(f"unknown budgets {sorted(unknown_budgets)}; {task} {preset} has "
                         f"{list(protocol.budgets)}")
    unknown_seeds = set(only_seeds or ()) - set(range(seeds))
    if unknown_seeds:
        raise ValueError(f"unknown seeds {sorted(unknown_seeds)}; --seeds {seeds} has seeds "
                         f"{seed_ranges(range(seeds))} (raise --seeds for more)")
    check_device_name(device)
    if ray_address in (None, "local"):  # a local instance has this machine's devices
        resolve_device(device)
    out = pathlib.Path(out).resolve()  # Minari mishandles relative dataset paths
    (out / "cells").mkdir(parents=True, exist_ok=True)
    check_folder(out, task, preset)
    for path in sorted((out / "cells").glob("*.json")):
        read_stored(path)  # a damaged cell stops the run now, not at the first report
    # a run of fewer seeds is part of the grid: the folder keeps the largest it has held
    manifest = {"task": task, "env_id": TASKS[task], "preset": preset,
                "seeds": max(seeds, stored_seeds(out) or 0),
                **settings_record(task, protocol)}
    manifest_path = out / "experiment.json"
    atomic.write_text(manifest_path, json.dumps(manifest, indent=1))
    todo = [c for c in cells_for(task, protocol, seeds)
            if not is_done(out, c)
            and (not agents or c.agent in agents) and (not budgets or c.budget in budgets)
            and (not only_seeds or c.seed in only_seeds)]
    # small budgets first (a partial grid is a whole low-budget column), and in a budget the
    # cells that only evaluate a kept model
    todo.sort(key=lambda c: (c.budget, source_folder(out, c, protocol) is None, c.seed, c.agent))
    for cell in todo:  # a kept model that cannot be read stops the run now, not mid-grid
        folder = source_folder(out, cell, protocol)
        if folder is not None:
            try:
                model_fingerprint(folder)
            except Exception as error:  # torch, zip and the checkpoint checks raise many kinds
                raise ValueError(f"{cell.name} would plan with the model kept in {folder}, which "
                                 f"cannot be read ({error}); restore it, or delete the folder to "
                                 "train it again") from error
    done = sum(is_done(out, c) for c in cells_for(task, protocol, seeds))
    again = [stored_cell(out, c) for c in todo if cell_path(out, c).is_file()]
    evaluated = sum(map(evaluated_before_resets, again))
    explored = sum(map(explored_by_timesteps, again))
    again_reasons = ([f"{evaluated} evaluated again, their agent reset before every episode "
                      f"this time"] if evaluated else []) \
        + ([f"{explored} DQN trained again, epsilon falling over its episodes this time"]
           if explored else [])
    progress(f"{cells(len(todo))} to run"
             + (f" ({'; '.join(again_reasons)})" if again_reasons else "")
             + f", {done} already done in {out / 'cells'}")
    failures = []
    try:
        with _sigterm_unwinds(), _results(todo, protocol, workers, ray_address, out,
                                          phases, device) as finished:
            for result in finished:
                name = cell_of(result).name
                if "failed" in result:
                    failures.append(name)
                    (out / "failures").mkdir(exist_ok=True)
                    atomic.write_text(out / "failures" / f"{name}.txt", result["failed"])
                    progress(f"FAILED {name}: {result['failed'].strip().splitlines()[-1]}")
                    continue
                store_cell(result, out, protocol)
                progress(f"done {name}: success {result['success_rate']:.2f}")
                report(out, task)
    except ray_jobs.RayUnavailable as error:
        raise ValueError(str(error)) from error
    results = report(out, task)
    if failures:
        raise CellsFailed(f"{len(failures)} of {len(todo)} cells failed ({', '.join(failures)}); "
                          f"the others are stored. Tracebacks: {out / 'failures'}; rerun the "
                          f"same command to retry only the missing cells")
    return results
