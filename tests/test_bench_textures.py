"""`diffphong bench --only textures --quick` end to end: the texel fit's row meets its error and
coverage claims, and Adam's rows come at growing step counts and times (the numbers themselves
are BENCHMARKS.md's, on a quiet machine)."""

from __future__ import annotations

import csv
import io

import pytest


@pytest.mark.slow  # ~60 s: compiles, three fits, two Adam runs of a few seconds
def test_bench_textures_quick(tmp_path):
    from diffphong_apps.cli import main

    out = tmp_path / "bench"
    assert main(["bench", "--quick", "--only", "textures", "--out", str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO((out / "textures.csv").read_text())))
    lm = rows[0]
    assert lm["solver"].startswith("texel LM")
    assert float(lm["max rel. error (seen)"]) <= 1e-3
    assert 0.90 <= float(lm["95% coverage (noise 0.01)"]) <= 0.99
    adam = [r for r in rows[1:] if r["solver"] == "Adam lr 0.01"]
    steps = [int(r["steps"]) for r in adam]
    assert len(adam) >= 2 and steps == sorted(steps)
    assert (out / "textures.png").stat().st_size > 1000
