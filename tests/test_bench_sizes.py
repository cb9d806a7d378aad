"""`diffphong bench --only sizes,fit_target --quick` end to end: the tables are there, whole,
and say what they measure (the numbers themselves are BENCHMARKS.md's, on a quiet machine)."""

from __future__ import annotations

import csv
import io

import pytest


@pytest.mark.slow  # ~90 s: fresh processes, cold compiles, fits
def test_bench_sizes_and_fit_target_quick(tmp_path):
    from diffphong_apps.cli import main

    out = tmp_path / "bench"
    assert main(["--no-compile-cache", "bench", "--quick", "--only", "sizes,fit_target",
                 "--out", str(out)]) == 0
    table = lambda name: list(csv.DictReader(io.StringIO((out / f"{name}.csv").read_text())))
    padding = table("sizes_padding")
    assert len(padding) == 4
    for row in padding:
        assert int(row["face class"]) >= int(row["faces"])
        assert int(row["vertex class"]) >= int(row["vertices"])
        assert float(row["padded / unpadded median"]) > 0
    process = table("sizes_process")
    assert [r["class (vertices, faces)"] for r in process] == ["(768, 1536)"] * 4
    assert int(process[0]["programs compiled"]) >= 1
    assert [int(r["programs compiled"]) for r in process[1:]] == [0, 0, 0]
    command = table("sizes_command")
    assert "compiling" in command[0]["render report"]
    assert all("no compilation" in r["render report"] for r in command[1:])
    fit = table("fit_target")
    assert [r["solver"] for r in fit] == ["lm", "dogleg"]
    assert all(float(r["max rel. error"]) < 1e-4 for r in fit)
    assert int(fit[0]["steps (coarse + full)"].split(" + ")[0]) == 0  # 64x64: no coarse stage
