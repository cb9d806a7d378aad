"""examples/fit_camera.py --quick recovers the perturbed eye to within 1e-3 (it starts 0.52
away), printing the error per step, and writes the target | start | fitted PNG."""

import importlib.util
import os
import re

import numpy as np
import pytest

import diffphong

EXAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples",
                       "fit_camera.py")


@pytest.mark.slow  # soft-mode Jacobians compile for ~50 s
def test_fit_camera_quick(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("example_fit_camera", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.main(["--quick", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    printed = [float(m) for m in re.findall(r"^\s*\d+\s+\S+\s+\S+\s+(\S+)$", out, re.M)]
    assert len(printed) == result["steps"] >= 10
    final = float(re.search(r"final \|eye - truth\| = (\S+)", out).group(1))
    assert final == printed[-1] == float(f"{result['final_error']:.3e}")
    assert final < 1e-3 < 0.5 < np.linalg.norm(module.START_OFFSET)
    assert result["ok"] and all(c[3] for c in result["checks"])
    image = diffphong.read_image(result["figure"])
    assert image.shape[1] > 2 * image.shape[0]  # three panels side by side
    assert np.ptp(image) > 0.1
