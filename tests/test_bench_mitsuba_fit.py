"""Benchmark family mitsuba_fit: the quick run's tables show what was measured, our fitter's
recovered values from Mitsuba's target are within 1% of the truth and equal the reported error,
Mitsuba's Adam loss decreases. The target is Mitsuba's render: without Mitsuba nothing runs,
and the tests that need it are skipped with the reason."""

import numpy as np
import pytest

from diffphong_apps.bench import common
from diffphong_apps.bench.common import fmt

#: the truth, written out here (not taken from the module): reflectance RGB, light position
TRUTH = np.array([0.7, 0.5, 0.3, 2.0, 2.0, 3.0])
#: the fake clock's tick: every interval timed through common.clock is exactly this long
TICK = 0.5


def _error(x):
    return float(np.max(np.abs(np.asarray(x, np.float64) - TRUTH) / TRUTH))


@pytest.fixture(scope="module")
def quick():
    """run(True) once, every common.clock call advancing a fake clock by TICK."""
    from diffphong_apps.bench import mitsuba_fit

    ticks = iter(np.arange(0.0, 1e6, TICK))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(common, "clock", lambda: float(next(ticks)))
        tables = mitsuba_fit.run(True)
    return mitsuba_fit, tables


def _need_mitsuba():
    pytest.importorskip("mitsuba")
    from diffphong_apps.bench.mitsuba_side import import_mitsuba
    try:
        import_mitsuba()
    except RuntimeError as exc:
        pytest.skip(str(exc))


def _row(table, prefix):
    return dict(zip(table.columns, next(r for r in table.rows if str(r[0]).startswith(prefix))))


def test_time_to_threshold_by_hand():
    from diffphong_apps.bench.mitsuba_fit import time_to
    seconds, errors = [0.5, 1.0, 1.5, 2.0], [0.3, 0.05, 0.2, 0.001]
    assert time_to(seconds, errors, 0.1) == (1.0, 2)
    assert time_to(seconds, errors, 0.01) == (2.0, 4)
    assert time_to(seconds, errors, 1e-4) is None
    assert time_to(seconds, errors, 0.3) == (0.5, 1)


@pytest.mark.slow  # the module's quick run: ~25 s; in .ci/run's slow step
def test_quick_tables_show_the_measured_times(quick, tmp_path):
    _need_mitsuba()
    module, tables = quick
    table, grid = tables
    config = module.QUICK
    mitsuba = _row(table, "Mitsuba")
    # every Adam iteration is one clock interval (TICK), the warm-up two of them
    assert mitsuba["total s"] == TICK * config.iterations
    assert mitsuba["compile / warm-up s"] == 2 * TICK
    assert [fmt(v) for v in grid.column("median s / iteration")] == [fmt(TICK)] * len(
        config.learning_rates)
    assert grid.column("best").count(True) == 1
    best = table.curves["mitsuba"]["best"]
    for t in module.THRESHOLDS:
        cell = mitsuba[f"s to {t:g}"]
        hit = next((i for i, e in enumerate(best["errors"]) if e <= t), None)
        if hit is None:
            assert cell.startswith(f"not reached in {config.iterations} iterations")
            assert f"{_error(best['values'][-1]):.2g}" in cell
        else:
            assert cell == TICK * (hit + 1)
    ours = _row(table, "ours")
    assert ours["total s"] == TICK                      # the warm fit's wall time, one interval
    assert ours["compile / warm-up s"] > 0
    hist = table.curves["ours"]
    ratio = _row(table, "ratio")
    for t in module.THRESHOLDS:
        first = next((s for s, e in zip(hist["seconds"], hist["errors"]) if e <= t), None)
        if first is None:  # below the floor where the models differ (no shadows here)
            assert ours[f"s to {t:g}"].startswith("not reached")
            assert ratio[f"s to {t:g}"] == "ours did not reach it"
            continue
        assert ours[f"s to {t:g}"] == first > 0
        m = next((TICK * (i + 1) for i, e in enumerate(best["errors"]) if e <= t), None)
        expected = (f"> {TICK * config.iterations / first:.3g} (Adam did not reach it)"
                    if m is None else m / first)
        assert ratio[f"s to {t:g}"] == expected
    paths = module.plot(tables, str(tmp_path))
    assert len(paths) == 1 and (tmp_path / "mitsuba_fit.png").stat().st_size > 1000


@pytest.mark.slow  # the module's quick run; in .ci/run's slow step
def test_our_fit_is_within_its_reported_error(quick):
    _need_mitsuba()
    _, tables = quick
    table = tables[0]
    ours = table.curves["ours"]
    error = _error(ours["values"])                      # from the fitted scene, computed here
    reported = _row(table, "ours")["final max rel. error"]
    assert error <= 1e-2                                # a peer's image: the 1%
    assert error == pytest.approx(reported, rel=1e-6, abs=1e-12)
    assert isinstance(_row(table, "ours")["s to 0.01"], float)


def test_without_mitsuba_nothing_is_fitted(monkeypatch):
    """The target is Mitsuba's: without it the table says why, and no row claims a time."""
    from diffphong_apps.bench import mitsuba_fit

    def unavailable():
        raise RuntimeError("mitsuba is not installed (test)")

    monkeypatch.setattr(mitsuba_fit, "_import", unavailable)
    tables = mitsuba_fit.run(True)
    assert len(tables) == 1 and tables[0].rows == []
    assert any("mitsuba is not installed (test)" in n for n in tables[0].notes)
    assert mitsuba_fit.plot(tables, "/nonexistent") == []


@pytest.mark.slow  # the module's quick run; in .ci/run's slow step
def test_mitsuba_adam_loss_decreases(quick):
    _need_mitsuba()
    _, tables = quick
    start_error = _error(TRUTH * np.array([1.4, 0.65, 1.35, 1.3, 0.7, 1.3]))
    for run in tables[0].curves["mitsuba"]["runs"]:
        losses = run["losses"]
        assert np.mean(losses[-5:]) < 0.5 * losses[0], run["lr"]
        assert _error(run["values"][-1]) < start_error, run["lr"]
