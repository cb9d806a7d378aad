"""The operation-level profile of a soft forward+backward (diffphong_apps/bench/ops.py)."""

import pytest

from diffphong_apps.bench import ops


def test_op_names_are_read_from_hlo_metadata():
    text = ('  %fusion.3 = f32[8]{0} fusion(%a), kind=kLoop, calls=%fc, metadata={op_name='
            '"jit(f)/transpose(jvp(jit(g)))/mul" stack_frame_id=3}\n'
            '  ROOT %while.2 = (s32[]) while(%t), metadata={op_name="jit(f)/jvp(jit(g))/while"}\n'
            '  %copy.1 = f32[8]{0} copy(%b)\n')
    names = ops._op_names(text)
    assert names == {"fusion.3": "jit(f)/transpose(jvp(jit(g)))/mul",
                     "while.2": "jit(f)/jvp(jit(g))/while"}
    assert ops._phase(names["fusion.3"]) == "backward"
    assert ops._phase(names["while.2"]) == "forward: selection loop"
    assert ops._phase("jit(f)/jvp(jit(g))/gather") == "forward"
    assert ops._phase("") == "other"


@pytest.mark.slow  # a profiled soft forward+backward: ~40 s cold; in .ci/run's slow step
def test_quick_profile_adds_up():
    summary, table, hard_summary, hard_table = ops.run(quick=True)
    phases = dict(zip(summary.column("phase"), summary.column("ms per frame")))
    busy = phases.pop("all operations (both cores, summed)")
    wall = phases.pop("wall time per frame")
    assert abs(sum(phases.values()) - busy) < 1e-6 * busy
    # a gradient has a backward part, and the soft selection pass runs in a while loop
    assert phases["backward"] > 0 and phases["forward: selection loop"] > 0
    assert 0 < wall
    times = table.column("ms per frame")
    assert times == sorted(times, reverse=True) and len(times) == ops.TOP
    # the expensive operations are matched to the JAX code that made them
    assert sum(1 for name in table.column("JAX op") if name) >= ops.TOP // 2
    assert abs(sum(table.column("share of op time")) - sum(times) / busy) < 1e-9
    # the hard forward: no backward part, the same bookkeeping, and the counts add up
    hard = dict(zip(hard_summary.column("phase"), hard_summary.column("ms per frame")))
    busy = hard.pop("all operations (both cores, summed)")
    assert hard.pop("wall time per frame") > 0
    runs = hard.pop("operation runs per frame (count)")
    small = hard.pop("in operations under 0.1 ms a frame")
    assert "backward" not in hard and hard["forward"] > 0
    assert abs(sum(hard.values()) - busy) < 1e-6 * busy
    assert runs >= sum(hard_table.column("runs per frame")) >= ops.TOP
    assert 0 <= small <= busy
    assert hard_table.name == "profile_hard_ops" and hard_summary.name == "profile_hard_phases"
