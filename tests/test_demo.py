"""`diffphong demo --quick` runs as a user runs it, and its printed table holds the truth."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow  # the whole demo (~12 s on an idle machine)
def test_demo_quick_recovers_every_parameter(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    done = subprocess.run([sys.executable, "-m", "diffphong_apps", "demo", "--quick", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [line.split() for line in done.stdout.splitlines()
            if re.match(r"^(ambient|diffuse|specular|shininess|attenuation_k|light_position)",
                        line)]
    assert len(rows) == 17  # 3 + 3 + 3 + 1 + 1 + 2 x 3 numbers
    for label, truth, start, fitted, se, rel in rows:
        truth, start, fitted, rel = float(truth), float(start), float(fitted), float(rel)
        if not label.startswith("light"):  # scaled by 1 + r or 1 / (1 + r), r in [0.3, 0.5]
            ratio = start / truth
            assert 0.3 - 2e-3 <= max(ratio, 1 / ratio) - 1 <= 0.5 + 2e-3, label
        assert rel < 1e-3, label
        assert abs(fitted - truth) <= 1e-3 * abs(truth) + 1e-4, label  # the printed columns
        assert float(se) < 1e-3 * abs(truth) + 1e-6, label
    summary = [line for line in done.stdout.splitlines() if "largest relative error" in line]
    assert summary and summary[0].startswith("successful")
    for name in ("demo.png", "convergence.png", "target.png", "fit.png", "residual.png",
                 "target.exr", "fitted.json"):
        assert (out / name).stat().st_size > 100, name
