"""`diffphong synth` output re-fitted by `diffphong fit` recovers every parameter of every
scene of a 10-scene dataset to relative error 1e-3 (command line end to end, small images)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    done = subprocess.run([sys.executable, "-m", "diffphong_apps", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


@pytest.mark.slow
def test_synth_then_fit_recovers_every_parameter_of_every_scene(tmp_path):
    out = tmp_path / "ds"
    _cli("synth", str(out), "--count", "10", "--seed", "2024", "--size", "40x32",
         "--detail", "2", "--quiet")
    index = json.loads((out / "index.json").read_text())
    assert len(index["scenes"]) == 10
    worst = {}
    for entry in index["scenes"]:
        fitted_path = out / entry["name"] / "fitted.json"
        _cli("fit", str(out / entry["start"]), str(out / entry["target"]), "--free",
             entry["free"], "-o", str(fitted_path), "--quiet")
        truth = json.loads((out / entry["scene"]).read_text())["ground_truth"]["values"]
        fit = json.loads(fitted_path.read_text())["fit"]
        start = json.loads((out / entry["start"]).read_text())
        assert start["synth"]["start"]["free"] == entry["free"]
        for name in entry["free"].split(","):
            t, f = np.asarray(truth[name], float), np.asarray(fit["values"][name], float)
            rel = float(np.linalg.norm(f - t) / np.linalg.norm(t))
            worst[f"{entry['name']}.{name}"] = rel
    bad = {k: v for k, v in worst.items() if v > 1e-3}
    assert not bad, bad
    assert len(worst) == 10 * len(index["free"].split(","))
