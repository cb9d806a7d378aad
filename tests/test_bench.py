"""`diffphong bench`: tables are what was measured, Markdown and CSV agree, --quick runs."""

import csv
import io
import os

import numpy as np
import pytest

from diffphong_apps.bench import common
from diffphong_apps.bench.common import Table, fmt, round_ratios, time_call, time_interleaved
from diffphong_apps.bench.speed_error import pareto


def test_time_call_reports_the_measured_intervals(monkeypatch):
    ticks = iter([0.0, 0.5, 10.0, 10.25, 20.0, 21.0])  # intervals 0.5, 0.25, 1.0
    monkeypatch.setattr(common, "clock", lambda: next(ticks))
    calls = []
    result = time_call(lambda: calls.append(1), repeats=3, warmup=2)
    assert len(calls) == 5
    assert result["times"] == [0.5, 0.25, 1.0]
    assert result["median"] == 0.5 and result["min"] == 0.25


def test_time_interleaved_rotates_the_order_and_times_each_call(monkeypatch):
    """Each call advances a fake clock by its own duration (a: 1 s, b: 3 s, c: 4 s, d: 8 s
    in round 2, a slow spell); the order of the calls rotates from round to round."""
    now = [0.0]
    monkeypatch.setattr(common, "clock", lambda: now[0])
    order = []

    def call(name, seconds):
        def fn():
            order.append(name)
            now[0] += seconds(len([n for n in order if n == name]))
        return fn

    fns = {"a": call("a", lambda n: 1.0), "b": call("b", lambda n: 3.0),
           "c": call("c", lambda n: 8.0 if n == 3 else 4.0)}  # the 3rd call of c is round 2
    result = time_interleaved(fns, repeats=3, warmup=1)
    assert order == ["a", "b", "c",  # warm-up
                     "a", "b", "c", "b", "c", "a", "c", "a", "b"]
    assert result["a"]["times"] == [1.0, 1.0, 1.0]
    assert result["c"]["times"] == [4.0, 8.0, 4.0]
    assert result["c"]["median"] == 4.0 and result["c"]["min"] == 4.0
    # per-round ratios c / b: 4/3, 8/3, 4/3 -> quartiles by linear interpolation
    assert round_ratios(result["c"], result["b"]) == pytest.approx((4 / 3, 4 / 3, 2.0))


def test_time_interleaved_runs_separate_the_first_call_from_the_warm_ones(monkeypatch):
    """run=3: each round calls each function three times in a row; the first call of a run
    (a: 5 s, b: 2 s) goes to "times", the median of the other two (a: 1 and 2 s, b: 1 s) to
    "warm_times"."""
    now = [0.0]
    monkeypatch.setattr(common, "clock", lambda: now[0])
    order = []
    durations = {"a": [5.0, 1.0, 2.0], "b": [2.0, 1.0, 1.0]}

    def call(name):
        def fn():
            order.append(name)
            n = len([x for x in order if x == name]) - 1  # warm-up was call 0
            now[0] += durations[name][(n - 1) % 3] if n else 0.0
        return fn

    result = time_interleaved({"a": call("a"), "b": call("b")}, repeats=2, warmup=1, run=3)
    assert order == ["a", "b"] + ["a"] * 3 + ["b"] * 3 + ["b"] * 3 + ["a"] * 3
    assert result["a"]["times"] == [5.0, 5.0] and result["b"]["times"] == [2.0, 2.0]
    assert result["a"]["warm_times"] == [1.5, 1.5] and result["b"]["warm_times"] == [1.0, 1.0]
    assert result["a"]["warm_median"] == 1.5
    assert round_ratios(result["a"], result["b"], "warm_times") == pytest.approx((1.5,) * 3)
    assert round_ratios(result["a"], result["b"]) == pytest.approx((2.5,) * 3)


def _parse_markdown(text):
    rows = [l for l in text.splitlines() if l.startswith("|")]
    cells = [[c.strip() for c in r.strip("|").split("|")] for r in rows]
    return cells[0], cells[2:]  # header, body (skipping the --- line)


def test_markdown_and_csv_carry_the_same_numbers():
    t = Table("t", "T", ["a", "b", "c"])
    t.add("x", 1.23456789, 3)
    t.add("y", None, float("inf"))
    header, body = _parse_markdown(t.to_markdown())
    rows = list(csv.reader(io.StringIO(t.to_csv())))
    assert header == rows[0] == ["a", "b", "c"]
    assert body == rows[1:] == [["x", "1.235", "3"], ["y", "", "inf"]]
    with pytest.raises(ValueError):
        t.add("too", "few")


def test_fmt_keeps_four_significant_digits():
    assert fmt(0.000123456) == "0.0001235"
    assert fmt(12345.6) == "1.235e+04"
    assert fmt(True) == "yes" and fmt(np.int32(7)) == "7"


def test_pareto_front_by_hand():
    points = [(1.0, 5.0), (2.0, 3.0), (2.5, 4.0), (3.0, 1.0), (0.5, 9.0), (4.0, 1.0)]
    assert sorted(pareto(points)) == [0, 1, 3, 4]


@pytest.mark.slow  # ~50 s cold; in .ci/run's slow step
def test_bench_quick_model_family_writes_consistent_tables(tmp_path):
    """The cheapest family end to end through the command line: stdout, bench.md and the
    CSV show the same cells, one row per case."""
    from diffphong_apps.cli import main

    out = tmp_path / "bench"
    assert main(["--no-compile-cache", "bench", "--quick", "--only", "model",
                 "--out", str(out)]) == 0
    md = (out / "bench.md").read_text()
    assert "diffphong bench" in md and "jax" in md and "cores" in md
    header, body = _parse_markdown(md[md.index("### Model"):])
    rows = list(csv.reader(io.StringIO((out / "model.csv").read_text())))
    assert rows[0] == header and rows[1:] == body
    assert len(body) == 6
    assert os.path.exists(out / "machine.json")


def test_bench_rejects_unknown_family(tmp_path, capsys):
    from diffphong_apps.cli import main

    assert main(["bench", "--only", "nonsense", "--out", str(tmp_path)]) == 2
    assert "nonsense" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_quick_families_without_a_test_of_their_own(tmp_path):
    """speed_error, scaling (a fresh process per row) and profile end to end through the
    command line. The other families have their own tests: model above, ops in
    test_bench_ops.py, fitting in test_bench_fitting.py, mitsuba_fit in
    test_bench_mitsuba_fit.py (mitsuba is skipped there without Mitsuba installed)."""
    from diffphong_apps.cli import main

    out = tmp_path / "bench"
    assert main(["--no-compile-cache", "bench", "--quick", "--only",
                 "speed_error,scaling,profile", "--out", str(out)]) == 0
    md = (out / "bench.md").read_text()
    # 2 cases x hard, soft; compile: 4 rows (cold and warm, two ways) x hard, soft
    counts = {"scaling_faces": 4, "scaling_pixels": 4, "compile": 8}
    for name in ("speed_error", "scaling_faces", "scaling_pixels", "compile", "profile"):
        rows = list(csv.reader(io.StringIO((out / f"{name}.csv").read_text())))
        assert len(rows) > 1, name
        if name in counts:
            assert len(rows) - 1 == counts[name], name
            errors = [r[rows[0].index("error")] for r in rows[1:]]
            assert errors == [""] * counts[name], errors  # every worker process ran
        # every table is in bench.md with the same header
        assert "| " + " | ".join(rows[0]) + " |" in md, name
    assert {r[0] for r in csv.reader(io.StringIO((out / "profile.csv").read_text()))} >= \
        {"hard", "soft"}
    # the compile profile (hard only in --quick): a real compile, its kernels attributed
    rows = list(csv.DictReader(io.StringIO((out / "compile_profile.csv").read_text())))
    parts = {r["part"]: r for r in rows}
    total = int(parts["compile, wall"]["kernels"])
    emitted = [int(r["kernels"]) for r in rows if r["part"].startswith("emission of kernels")]
    assert {r["mode"] for r in rows} == {"hard"} and total > 20
    assert emitted and sum(emitted) == total  # every kernel is in exactly one row
    assert float(parts["kernel emission (MLIR), all threads"]["seconds"]) > 0
    assert "| " + " | ".join(rows[0]) + " |" in md
    assert (out / "speed_error.png").stat().st_size > 1000
