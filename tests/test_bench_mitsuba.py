"""The bench's `mitsuba` family (diffphong_apps/bench/mitsuba_side.py): both tables of a quick
run, their ratios against their own columns. Skipped, with the reason, without Mitsuba 3."""

import pytest


@pytest.mark.slow  # Mitsuba's kernels and our soft gradient compile: ~1 min; .ci/run's slow step
def test_quick_tables_are_measured_side_by_side():
    from diffphong_apps.bench import mitsuba_side

    try:
        mitsuba_side.import_mitsuba()
    except RuntimeError as exc:
        pytest.skip(str(exc))
    forward, gradients = mitsuba_side.run(True)
    assert len(forward.rows) == 1 and len(gradients.rows) == 1
    row = dict(zip(gradients.columns, gradients.rows[0]))
    times = [row[c] for c in gradients.columns if c.endswith(" ms")]
    assert len(times) == 5 and all(t > 0 for t in times)
    for ratio, (a, b) in {
            "hard grad / forward": ("ours hard grad ms", "ours hard forward ms"),
            "hard grad / reflectance grad": ("ours hard grad ms", "Mitsuba grad to reflectance ms"),
            "soft / vertex grad": ("ours soft fwd+bwd ms", "Mitsuba grad to vertices ms")}.items():
        assert row[ratio] == pytest.approx(row[a] / row[b], rel=1e-9), ratio
    assert any("targets" in note for note in gradients.notes)
