"""`fit_batch` across processes and hosts, with `jax.distributed` as the engine.

Every process runs the same program (SPMD). After `initialize`, `jax.devices()` lists the
devices of every process; the batch is sharded over a 1-D "problems" mesh of all of them.
Each process loads and rasterizes only its own block of the dataset (`shard_of`), supplies
its rows of each global batch (`jax.make_array_from_process_local_data`), analyses its own
results, and the per-problem records are gathered (`multihost_utils.process_allgather`) so
that process 0 can write them. Padding shapes and chunk counts are agreed between processes
first, so that every process compiles the same function and makes the same calls.

See docs/distributed.md for running it on a GPU cluster (SLURM) and on several CPU hosts.
"""

from __future__ import annotations

import json
import os
import time
from typing import Callable, Sequence

import jax
import numpy as np

from diffphong import DiffphongError, scene_to_dict

from .batch import (Shapes, _config, chunk_size, finish, padded_to, prepare_problems,
                    program_counts, programs_since,
                    problem_mesh, solve_prepared)
from .uncertainty import TOLERANCE

__all__ = ["fit_distributed", "gather_json", "initialize", "record", "shard_of"]

ENV = {"coordinator_address": "DIFFPHONG_COORDINATOR", "num_processes": "DIFFPHONG_NUM_PROCESSES",
       "process_id": "DIFFPHONG_PROCESS_ID"}


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, **kwargs) -> None:
    """`jax.distributed.initialize`, before any other JAX work. Arguments not given come from
    DIFFPHONG_COORDINATOR ("host:port"), DIFFPHONG_NUM_PROCESSES, DIFFPHONG_PROCESS_ID; with
    none of them set, JAX detects the cluster itself (SLURM, Open MPI, Kubernetes...). CPU
    processes talk through gloo (jax_cpu_collectives_implementation)."""
    given = {"coordinator_address": coordinator_address, "num_processes": num_processes,
             "process_id": process_id}
    for name, var in ENV.items():
        if given[name] is None and os.environ.get(var):
            value = os.environ[var]
            if name != "coordinator_address":
                try:
                    value = int(value)
                except ValueError:
                    raise DiffphongError(f"{var}: {value!r} is not an integer") from None
            given[name] = value
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(**given, **kwargs)
    except (RuntimeError, ValueError) as exc:
        raise DiffphongError(f"jax.distributed.initialize({', '.join(f'{k}={v!r}' for k, v in given.items() if v is not None)}) "
                             f"failed: {exc}") from None


def shard_of(n: int, process: int | None = None, processes: int | None = None) -> range:
    """The contiguous block of problem indices 0..n-1 that `process` fits (sizes differ by
    at most one; the first n % processes processes take one more)."""
    process = jax.process_index() if process is None else process
    processes = jax.process_count() if processes is None else processes
    base, extra = divmod(n, processes)
    start = process * base + min(process, extra)
    return range(start, start + base + (process < extra))


def gather_json(obj) -> list:
    """`obj` (JSON-able) of every process, in process order, on every process."""
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(obj).encode("utf-8"), np.uint8)
    lengths = multihost_utils.process_allgather(np.asarray([data.size], np.int64))
    padded = np.zeros(int(np.max(lengths)), np.uint8)
    padded[:data.size] = data
    everything = np.asarray(multihost_utils.process_allgather(padded))
    return [json.loads(bytes(row[:int(k)]).decode("utf-8"))
            for row, k in zip(everything.reshape(len(lengths), -1), np.ravel(lengths))]


def record(index: int, name: str, result) -> dict:
    """The JSON-able summary of one fitted problem that processes exchange: its index and
    name, the fitted scene (mesh paths absolute) and the fit report."""
    return {"index": index, "name": name, "scene": scene_to_dict(result.scene),
            "fit": result.report()}


def _global_rows(tree, sharding):
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def _local_rows(tree):
    def rows(x):
        shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
        return np.concatenate([np.asarray(s.data) for s in shards])
    return jax.tree_util.tree_map(rows, tree)


def fit_distributed(load: Callable[[int], tuple], n: int, free, *, names: Sequence[str] | None = None,
                    solver: str = "lm", max_steps: int = 100, rtol: float = 1e-10,
                    atol: float = 1e-12, linear_init: bool = True, tol: float = TOLERANCE,
                    batch_size: int | None = None,
                    annotate: Callable[[int, object], dict] | None = None,
                    load_progress: Callable[[int], None] | None = None,
                    progress: Callable[[int], None] | None = None) -> list[dict] | None:
    """Fits problems 0..n-1 over every process: this process calls `load(i)` -> (scene,
    target, mask or None) for its own `shard_of(n)` only. Every process must call this with
    the same n, free and settings. `annotate(i, result)` adds entries to problem i's record
    (on the process that fitted it). Returns the `record` of every problem, in order, on
    process 0 and None on the others. A DiffphongError on any process is raised on all
    (named by the process that met it), so that no process waits for a failed one."""
    config = _config(solver, max_steps, rtol, atol, linear_init)
    start = time.perf_counter()
    processes = jax.process_count()
    mine = list(shard_of(n))
    names = list(names) if names is not None else [f"problem {i}" for i in range(n)]
    error, prepared = None, None
    before = program_counts()
    try:
        # a process with nothing to do still takes part in every call, with a filler problem
        indices = mine or [0]
        loaded = [load(i) for i in indices]
        prepared = prepare_problems([x[0] for x in loaded], [x[1] for x in loaded], free,
                                    masks=[x[2] for x in loaded],
                                    names=[names[i] for i in indices], progress=load_progress)
    except DiffphongError as exc:
        error = str(exc)
    errors = gather_json(error)
    for p, message in enumerate(errors):
        if message is not None:
            raise DiffphongError(message if p == jax.process_index() else
                                 f"process {p}: {message}")
    shapes = Shapes(*np.max(np.asarray(gather_json(list(prepared.shapes))), axis=0).tolist())
    prepared = padded_to(prepared, shapes)
    mesh = problem_mesh()
    longest = -(-n // processes)
    size = chunk_size(longest, batch_size, len(jax.local_devices()))
    out, compile_seconds = solve_prepared(prepared, config, mesh, size=size,
                                          chunks=-(-longest // size), put=_global_rows,
                                          local=_local_rows, progress=progress)
    wall = time.perf_counter() - start
    results = finish(prepared, out, config, wall, compile_seconds, tol,
                     programs_since(before, prepared)) if mine else []
    records = [dict(record(i, names[i], r), **(annotate(i, r) if annotate else {}))
               for i, r in zip(mine, results)]
    everything = [r for part in gather_json(records) for r in part]
    if jax.process_index() != 0:
        return None
    return sorted(everything, key=lambda r: r["index"])
