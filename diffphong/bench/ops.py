"""Where the time of a soft forward+backward goes, XLA operation by operation.

The 256x256, 20,480-face, K=8 soft frame's gradient (with respect to every leaf, as in the
Mitsuba comparison) is compiled once, then run under `jax.profiler.trace`; the trace's
per-operation events are summed per XLA operation and matched to the JAX operation that
produced each (the `op_name` metadata of the compiled HLO). Forward operations are the
`jvp(...)` part, backward ones the `transpose(jvp(...))` part; the selection pass is the
`while` loop of `raster._select` (forward only, no gradient).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile

from .common import Table, block, loss_grad, sphere_scene, time_call

#: how many of the most expensive operations the table lists
TOP = 15


def _op_names(hlo_text: str) -> dict:
    """HLO instruction name -> the JAX op_name metadata it carries."""
    names = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            names.setdefault(m.group(1), m.group(2))
    return names


def _phase(op_name: str) -> str:
    if "transpose(" in op_name:
        return "backward"
    if "/while/" in op_name or op_name.endswith("/while"):
        return "forward: selection loop"
    return "forward" if op_name else "other"


def op_profile(scene, repeats: int = 3) -> tuple[dict, list[tuple[str, float, int, str]], float]:
    """(milliseconds per phase, [(operation, ms per call, events per call, op_name)] sorted by
    time, wall ms per call) of the scene's forward+backward, from one profiler trace."""
    import equinox as eqx
    import jax

    grad = loss_grad(scene)
    params, static = eqx.partition(scene, eqx.is_array)
    compiled = jax.jit(lambda p: grad(eqx.combine(p, static))).lower(params).compile()
    names = _op_names(compiled.as_text())
    run = lambda: jax.tree_util.tree_leaves(compiled(params))
    wall = 1e3 * time_call(run, repeats)["median"]
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            for _ in range(repeats):
                block(run())
        found = glob.glob(f"{folder}/**/*.trace.json.gz", recursive=True)
        with gzip.open(found[0]) as fh:
            events = json.load(fh)["traceEvents"]
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        op = (e.get("args") or {}).get("hlo_op")
        if e.get("ph") == "X" and op:
            total[op] += e.get("dur", 0.0)
            count[op] += 1
    rows = [(op, total[op] / 1e3 / repeats, count[op] // repeats, names.get(op, ""))
            for op in total]
    rows.sort(key=lambda r: -r[1])
    phases = collections.Counter()
    for op, ms, _, name in rows:
        phases[_phase(name)] += ms
    return dict(phases), rows, wall


def run(quick: bool) -> list[Table]:
    sub, side = (3, 64) if quick else (5, 256)
    scene = sphere_scene(sub, side, side, mode="soft", k=8)
    phases, rows, wall = op_profile(scene, 2 if quick else 3)
    busy = sum(phases.values())
    ops = Table("profile_ops", f"Soft forward+backward, XLA operation by operation "
                f"({side}x{side}, {scene.num_faces} faces, K=8)",
                ["operation", "ms per frame", "runs per frame", "share of op time", "JAX op"])
    for op, ms, n, name in rows[:TOP]:
        ops.add(op, ms, n, ms / busy, name[-90:])
    summary = Table("profile_phases", "Soft forward+backward by phase (same trace)",
                    ["phase", "ms per frame", "share of op time"])
    for phase, ms in sorted(phases.items(), key=lambda kv: -kv[1]):
        summary.add(phase, ms, ms / busy)
    summary.add("all operations (both cores, summed)", busy, 1.0)
    summary.add("wall time per frame", wall, None)
    note = ("op times are summed over the operations' trace events (jax.profiler) and divided "
            "by the frames traced; XLA runs some on both cores, so the sum can exceed the wall "
            "time; the JAX op is the op_name metadata of the compiled HLO")
    ops.notes.append(note)
    summary.notes.append(note)
    return [summary, ops]
