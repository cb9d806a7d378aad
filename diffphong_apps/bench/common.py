"""Shared pieces of the benchmarks: test scenes, timing, machine facts, tables.

Every number in a table is a value measured in this run (timings are medians over repeats
after a warm-up call that includes compilation); nothing is estimated or copied.
"""

from __future__ import annotations

import csv
import datetime
import io
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

# the catalogue's scenes, under the names the families use
from data_synth.catalogue import SUBDIVISIONS, sphere_mesh  # noqa: F401
from data_synth.catalogue import peer_sphere as sphere_scene  # noqa: F401

#: the clock of every timing (tests replace it to check that tables show what was measured)
clock = time.perf_counter


def block(x):
    import jax
    return jax.block_until_ready(x)


def time_call(fn, repeats: int = 5, warmup: int = 1) -> dict:
    """Median, min and all wall times (seconds) of `fn()` after `warmup` calls (blocking)."""
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        start = clock()
        block(fn())
        times.append(clock() - start)
    return {"median": float(np.median(times)), "min": float(np.min(times)), "times": times}


def time_interleaved(fns: dict, repeats: int = 5, warmup: int = 1, run: int = 1) -> dict:
    """Wall times (seconds) of several calls measured side by side: after `warmup` calls of
    each, every round calls each function `run` times in a row, the order rotating from
    round to round, so that a slow spell of a shared machine falls on all of them alike
    instead of on whichever was being timed then. Returns, per name, the times of each
    round's first call ("times": right after another function, with caches and memory as it
    left them; their median and min) and, for run > 1, the median of each round's other
    calls ("warm_times": as in a loop of one renderer; "warm_median")."""
    names = list(fns)
    for name in names:
        for _ in range(warmup):
            block(fns[name]())
    times = {name: [] for name in names}
    warm = {name: [] for name in names}
    for r in range(repeats):
        for i in range(len(names)):
            name = names[(r + i) % len(names)]
            calls = []
            for _ in range(run):
                start = clock()
                block(fns[name]())
                calls.append(clock() - start)
            times[name].append(calls[0])
            if run > 1:
                warm[name].append(float(np.median(calls[1:])))
    out = {name: {"median": float(np.median(t)), "min": float(np.min(t)), "times": t}
           for name, t in times.items()}
    if run > 1:
        for name in names:
            out[name]["warm_times"] = warm[name]
            out[name]["warm_median"] = float(np.median(warm[name]))
    return out


def round_ratios(a: dict, b: dict, key: str = "times") -> tuple[float, float, float]:
    """Quartiles (25, 50, 75%) of the per-round ratios a / b of two `time_interleaved`
    entries (of their first calls, or with key="warm_times" of their warm calls)."""
    ratios = np.asarray(a[key]) / np.asarray(b[key])
    return tuple(float(q) for q in np.percentile(ratios, [25, 50, 75]))


# ----------------------------------------------------------------------------- scenes

def loss_grad(scene):
    """A jitted function: gradient of the image sum with respect to every leaf of `scene`
    (vertices, material, lights, camera): the forward+backward measured against peers."""
    import equinox as eqx
    import jax.numpy as jnp

    from diffphong.render import render

    render(scene)  # sizes the capacities outside the transformation
    return eqx.filter_jit(eqx.filter_grad(lambda s: jnp.sum(render(s))))


# ----------------------------------------------------------------------------- machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_gib() -> float | None:
    try:
        with open("/proc/meminfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("MemTotal"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        return None
    return None


def _version(module: str) -> str:
    from importlib import metadata
    try:
        return metadata.version(module)
    except metadata.PackageNotFoundError:
        return "not installed"


def _memory_kept() -> bool:
    from diffphong import memory

    return memory.kept()


def machine_info() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": _cpu_model(), "cores": os.cpu_count(), "ram_gib": _ram_gib(),
        "load_average_at_start": None if load is None else [round(x, 2) for x in load],
        "python": platform.python_version(),
        "freed memory kept (diffphong.memory)": _memory_kept(),
        **{name: _version(name) for name in
           ("jax", "jaxlib", "numpy", "equinox", "optimistix", "optax", "mitsuba", "drjit")},
        "command": "diffphong bench " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["bench"]
        else " ".join(sys.argv),
    }


# ----------------------------------------------------------------------------- tables


def fmt(value) -> str:
    """The one formatting of a cell, shared by the Markdown and the CSV of a table."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not np.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    return str(value)


@dataclass
class Table:
    name: str
    title: str
    columns: list[str]
    rows: list[list] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def add(self, *row):
        if len(row) != len(self.columns):
            raise ValueError(f"table {self.name}: {len(row)} cells for {len(self.columns)} columns")
        self.rows.append(list(row))

    def cells(self) -> list[list[str]]:
        return [[fmt(v) for v in row] for row in self.rows]

    def to_markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.columns) + " |",
                 "|" + "---|" * len(self.columns)]
        lines += ["| " + " | ".join(row) + " |" for row in self.cells()]
        lines += [""] + [f"- {n}" for n in self.notes] + ([""] if self.notes else [])
        return "\n".join(lines)

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.columns)
        writer.writerows(self.cells())
        return buf.getvalue()

    def column(self, name: str) -> list:
        i = self.columns.index(name)
        return [row[i] for row in self.rows]


def run_worker(spec: dict, timeout: float = 900.0) -> dict:
    """Runs one measurement in a fresh Python (bench/worker.py): cold compile times and the
    peak memory of exactly that case. Returns the worker's JSON, or {"error": ...}."""
    from diffphong.environment import flag
    from diffphong.memory import ENV, allocator_environment

    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    # glibc reads its allocator settings when the worker starts: kept memory (the bench's
    # setting, or the spec's) is set through them, a user's default by leaving them out
    keep = spec.get("keep_memory", flag(ENV, False))
    for name, value in allocator_environment().items():
        if keep:
            env[name] = value
        else:
            env.pop(name, None)
    try:
        proc = subprocess.run([sys.executable, "-m", "diffphong_apps.bench.worker", json.dumps(spec)],
                              capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [l for l in proc.stdout.splitlines() if l.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {proc.returncode}: {tail[:200]}"}
    return json.loads(lines[-1])


def save_plot(fig, path: str, dpi: int = 120) -> str:
    """Writes a matplotlib figure as PNG atomically (never a half-written file), closes it,
    and returns the path."""
    import matplotlib.pyplot as plt

    from diffphong.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path
