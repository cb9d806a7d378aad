"""Where the time of a frame goes, XLA operation by operation: the soft forward+backward and
the hard forward that the Mitsuba comparison times (`mitsuba_side`).

Each frame (256x256, 20,480 faces; soft with K=8 and the gradient with respect to every
leaf, as in the Mitsuba comparison) is compiled once, then run under `jax.profiler.trace`;
the trace's per-operation events are summed per XLA operation and matched to the JAX
operation that produced each (the `op_name` metadata of the compiled HLO). Forward
operations are the `jvp(...)` part, backward ones the `transpose(jvp(...))` part; the
selection pass is the `while` loop of `raster.select_candidates` (forward only, no gradient). The
hard summary also counts the operation runs per frame and the time in operations under
0.1 ms, which tell a frame made of many tiny operations from one of a few large ones.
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


def op_profile(scene, repeats: int = 3, *, backward: bool = True
               ) -> tuple[dict, list[tuple[str, float, int, str]], float]:
    """(milliseconds per phase, [(operation, ms per call, events per call, op_name)] sorted by
    time, wall ms per call) of the scene's forward+backward (`backward`) or forward render,
    from one profiler trace."""
    import equinox as eqx
    import jax

    from diffphong.render import render

    fn = loss_grad(scene) if backward else render
    params, static = eqx.partition(scene, eqx.is_array)
    compiled = jax.jit(lambda p: fn(eqx.combine(p, static))).lower(params).compile()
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


NOTE = ("op times are summed over the operations' trace events (jax.profiler) and divided "
        "by the frames traced; XLA runs some on both cores, so the sum can exceed the wall "
        "time; the JAX op is the op_name metadata of the compiled HLO")


def _tables(prefix: str, title: str, phases: dict, rows: list, wall: float) -> list[Table]:
    busy = sum(phases.values())
    ops = Table(f"{prefix}_ops", f"{title}, XLA operation by operation",
                ["operation", "ms per frame", "runs per frame", "share of op time", "JAX op"])
    for op, ms, n, name in rows[:TOP]:
        ops.add(op, ms, n, ms / busy, name[-90:])
    summary = Table(f"{prefix}_phases", f"{title}, by phase (same trace)",
                    ["phase", "ms per frame", "share of op time"])
    for phase, ms in sorted(phases.items(), key=lambda kv: -kv[1]):
        summary.add(phase, ms, ms / busy)
    summary.add("all operations (both cores, summed)", busy, 1.0)
    summary.add("wall time per frame", wall, None)
    ops.notes.append(NOTE)
    summary.notes.append(NOTE)
    return [summary, ops]


def run(quick: bool) -> list[Table]:
    sub, side = (3, 64) if quick else (5, 256)
    repeats = 2 if quick else 3
    soft = sphere_scene(sub, side, side, mode="soft", k=8)
    tables = _tables("profile", f"Soft forward+backward ({side}x{side}, {soft.num_faces} "
                     "faces, K=8)", *op_profile(soft, repeats))
    hard = sphere_scene(sub, side, side, mode="hard")
    phases, rows, wall = op_profile(hard, repeats, backward=False)
    hard_tables = _tables("profile_hard", f"Hard forward ({side}x{side}, {hard.num_faces} "
                          "faces)", phases, rows, wall)
    summary = hard_tables[0]
    small = sum(ms for _, ms, _, _ in rows if ms < 0.1)
    summary.add("operation runs per frame (count)", sum(n for _, _, n, _ in rows), None)
    summary.add("in operations under 0.1 ms a frame", small, small / sum(phases.values()))
    return tables + hard_tables
