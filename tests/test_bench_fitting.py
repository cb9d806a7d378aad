"""The fitting benchmark family: its tables show what the clock measured, LM really reaches
1e-4, Adam descends on the fitter's objective, and a curve ends at the returned fit."""

import itertools

import numpy as np
import pytest

from diffphong_apps.bench import common
from diffphong_apps.bench import fitting_family as ff

# diffphong_apps.bench.fit_problems._scene, typed out by hand: the truth the benchmark's errors are against
TRUTH = {"diffuse": [0.7, 0.5, 0.3], "specular": [0.4, 0.35, 0.3], "shininess": [20.0],
         "attenuation_k": [1.0], "light_position": [2.0, 2.0, 3.0]}


def _free_numbers(scene) -> dict:
    m = scene.objects[0].material
    return {"diffuse": m.diffuse, "specular": m.specular, "shininess": m.shininess,
            "attenuation_k": scene.attenuation_k, "light_position": scene.lights[0].position}


def _max_relative_error(scene, truth) -> float:
    fitted, true = _free_numbers(scene), _free_numbers(truth)
    return max(float(np.max(np.abs(np.ravel(np.asarray(fitted[k], np.float64))
                                   - np.ravel(np.asarray(true[k], np.float64)))
                            / np.abs(np.ravel(np.asarray(true[k], np.float64)))))
               for k in TRUTH)


def _start_scene():
    from diffphong_apps.bench.fit_problems import benchmark_problem
    return benchmark_problem(32)[2]


@pytest.fixture(scope="module")
def measured():
    """A tiny run (32x32, noise-free, LM and Adam) under a clock that ticks 1 s a call."""
    ticks = itertools.count()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(common, "clock", lambda: float(next(ticks)))
        tables = ff.measure([32], [0.0], solvers=("lm",), adam_lrs=(0.1,), adam_steps=40,
                            warm=1, render_repeats=2)
    return tables


def _row(table, solver_prefix):
    i = table.column("solver").index(next(s for s in table.column("solver")
                                          if s.startswith(solver_prefix)))
    return dict(zip(table.columns, table.rows[i])), table.curves[i]


@pytest.mark.slow  # the module's measured fits: ~20 s; in .ci/run's slow step
def test_times_in_the_table_come_from_the_clock(measured):
    table = measured[0]
    for prefix in ("lm", "adam"):
        row, curve = _row(table, prefix)
        # one tick before the fit, one per step, one when it returned: 1, 2, ..., n + 1
        assert curve["seconds"] == [float(i) for i in range(1, len(curve["seconds"]) + 1)]
        assert row["render (ms)"] == 1000.0  # every timed render took one tick
        for thr, col in zip(ff.THRESHOLDS, ("to 1e-2 (s)", "to 1e-3 (s)", "to 1e-4 (s)")):
            first = next((i + 1.0 for i, e in enumerate(curve["errors"]) if e <= thr), None)
            assert row[col] == ("not reached" if first is None else first)
    row, _ = _row(table, "lm")
    assert row["to 1e-4 / render"] == row["to 1e-4 (s)"] / 1.0
    _, curve = _row(table, "lm")
    target = dict(zip(measured[1].columns, measured[1].rows[0]))
    assert target["solver"] == "lm" and target["to 1e-4 (s)"] == row["to 1e-4 (s)"]
    assert target["hard render (ms)"] == target["prepare (ms)"] == 1000.0
    assert target["first step (s)"] == curve["seconds"][0] == 1.0
    assert target["renders"] == row["to 1e-4 / render"]
    assert target["renders after the first step"] == row["to 1e-4 (s)"] - 1.0
    assert target["renders, fastest fit / fastest render"] == row["to 1e-4 (s)"]  # one warm fit


@pytest.mark.slow  # the module's measured fits; in .ci/run's slow step
def test_lm_reaches_1e4_on_the_noise_free_case(measured):
    row, curve = _row(measured[0], "lm")
    truth = curve["truth"]
    for k, v in TRUTH.items():  # the benchmark's truth is the scene typed out above
        np.testing.assert_allclose(np.ravel(np.asarray(_free_numbers(truth)[k])), v, rtol=1e-6)
    error = _max_relative_error(curve["scene"], truth)
    assert error < 1e-4
    assert _max_relative_error(_start_scene(), truth) > 0.3  # it started far away
    assert isinstance(row["to 1e-4 (s)"], float)


@pytest.mark.slow  # the module's measured fits; in .ci/run's slow step
def test_curves_end_at_the_returned_fit(measured):
    table = measured[0]
    for prefix in ("lm", "adam"):
        row, curve = _row(table, prefix)
        independent = _max_relative_error(curve["scene"], curve["truth"])
        assert curve["errors"][-1] == pytest.approx(independent, rel=1e-9, abs=1e-12)
        assert row["final max rel. error"] == curve["errors"][-1]


@pytest.mark.slow  # the module's measured fits; in .ci/run's slow step
def test_adam_descends_on_the_fitters_objective(measured):
    _, curve = _row(measured[0], "adam")
    losses = np.asarray(curve["losses"])
    assert losses[-1] < 0.2 * losses[0]
    assert np.mean(losses[-10:]) < np.mean(losses[:10])


def test_adam_loss_is_the_sum_of_squares_of_the_rendered_image():
    """Adam's first recorded loss is the cost at the start: the sum of squared differences
    between a hard render of the start scene and the target, computed here without the
    fitter's cached fragments."""
    import diffphong
    from fitting.adam import fit_adam
    from diffphong_apps.bench.fit_problems import FREE, benchmark_problem

    _, target, start, _, _ = benchmark_problem(32)
    expected = float(np.sum((np.asarray(diffphong.render(start), np.float64)
                             - np.asarray(target, np.float64)) ** 2))
    res = fit_adam(start, target, FREE, learning_rate=0.1, steps=3)
    assert res.history[0]["loss"] == pytest.approx(expected, rel=1e-4)
    assert len(res.history) == res.steps == 3


def test_first_time_and_floor_cells_by_hand():
    curve = {"seconds": [1.0, 2.0, 3.0, 4.0], "errors": [0.5, 2e-2, 5e-3, 5e-5]}
    assert ff.first_time(curve, 1e-2) == 3.0
    assert ff.first_time(curve, 1e-5) is None
    assert ff._cell(curve, 1e-4, None) == 4.0
    assert ff._cell(curve, 1e-3, 2e-3) == "below floor"
    assert ff._cell({"seconds": [1.0], "errors": [0.5]}, 1e-2, None) == "not reached"


@pytest.mark.slow
def test_quick_family_runs_and_plots(tmp_path):
    tables = ff.run(True)
    table = tables[0]
    assert len(table.rows) == 2 * (len(ff.SOLVERS) + 1)
    assert {r[1] for r in table.rows} == {0.0, ff.NOISE}
    paths = ff.plot(tables, str(tmp_path))
    assert paths == [f"{tmp_path}/fitting.png"]
    assert (tmp_path / "fitting.png").stat().st_size > 1000
    assert (tmp_path / "fitting_curves.csv").read_text().startswith("size,noise,solver")
