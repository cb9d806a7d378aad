"""fitting.distributed: 2 processes on localhost (CPU, jax.distributed over gloo) split a
dataset of 3 problems (2 + 1) and gather on process 0 exactly what one process computes."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import scenes as ts  # noqa: E402

WORKER = textwrap.dedent("""
    import json, sys
    folder, port, pid, count = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    from fitting.distributed import fit_distributed, initialize, shard_of
    if count > 1:
        initialize(f"localhost:{port}", count, pid, initialization_timeout=60)
    import jax, numpy as np
    from diffphong.render import render
    from diffphong.scene import load_scene

    loaded = []
    def load(i):
        loaded.append(i)
        target = np.asarray(render(load_scene(f"{folder}/truth_{i}.json")))
        return load_scene(f"{folder}/start_{i}.json"), target, None

    records = fit_distributed(load, 3, "diffuse,specular,shininess", batch_size=2,
                              linear_init=False)
    out = {"loaded": loaded, "devices": len(jax.devices()), "records": records}
    with open(f"{folder}/out_{count}_{pid}.json", "w") as fh:
        json.dump(out, fh)
""")


def _write_problems(folder: Path):
    sphere = ts.icosphere(1)
    for i, (diffuse, shininess) in enumerate([((0.7, 0.5, 0.3), 20.0), ((0.3, 0.6, 0.8), 35.0),
                                              ((0.5, 0.5, 0.2), 12.0)]):
        truth = ts.scene_dict([("sphere.obj", ts.material(diffuse=diffuse, shininess=shininess))],
                              width=24, height=24)
        start = ts.scene_dict([("sphere.obj", ts.material(
            diffuse=[1.3 * d for d in diffuse], specular=0.3, shininess=1.4 * shininess))],
            width=24, height=24)
        ts.write_scene(folder, truth, {"sphere.obj": sphere}, name=f"truth_{i}.json")
        ts.write_scene(folder, start, {"sphere.obj": sphere}, name=f"start_{i}.json")
    (folder / "worker.py").write_text(WORKER)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ, JAX_ENABLE_X64="1", TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return env


@pytest.mark.slow  # two JAX processes compile the same fit: ~100 s on 2 shared cores
def test_two_processes_gather_what_one_process_computes(tmp_path):
    _write_problems(tmp_path)
    port = str(_free_port())
    worker = [sys.executable, str(tmp_path / "worker.py"), str(tmp_path), port]
    procs = [subprocess.Popen(worker + [str(pid), "2"], env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for pid in (0, 1)]
    single = subprocess.run(worker + ["0", "1"], env=_env(), capture_output=True, text=True,
                            timeout=180)
    logs = [p.communicate(timeout=180)[0] for p in procs]
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    assert single.returncode == 0, single.stderr[-3000:]

    out0 = json.loads((tmp_path / "out_2_0.json").read_text())
    out1 = json.loads((tmp_path / "out_2_1.json").read_text())
    one = json.loads((tmp_path / "out_1_0.json").read_text())
    # each process loaded only its share; both saw the devices of both processes
    assert out0["loaded"] == [0, 1] and out1["loaded"] == [2]
    assert out0["devices"] == out1["devices"] == 2 and one["devices"] == 1
    # process 0 holds every record, the others none
    assert out1["records"] is None
    dist, ref = out0["records"], one["records"]
    assert [r["index"] for r in dist] == [0, 1, 2] == [r["index"] for r in ref]
    for a, b in zip(dist, ref):
        assert a["fit"]["result"] == b["fit"]["result"] == "successful"
        assert a["fit"]["iterations"] == b["fit"]["iterations"]
        for name in ("diffuse", "specular", "shininess"):
            # float64; the same compiled program per problem row: equal to rounding
            np.testing.assert_allclose(a["fit"]["values"][name], b["fit"]["values"][name],
                                       rtol=1e-9)
            np.testing.assert_allclose(a["fit"]["standard_errors"][name],
                                       b["fit"]["standard_errors"][name], rtol=1e-6, atol=1e-12)
        assert a["scene"]["objects"][0]["mesh"] == b["scene"]["objects"][0]["mesh"]
    # and the fits are right: noise-free targets, truth recovered
    truth = [(0.7, 0.5, 0.3, 20.0), (0.3, 0.6, 0.8, 35.0), (0.5, 0.5, 0.2, 12.0)]
    for r, t in zip(dist, truth):
        np.testing.assert_allclose(r["fit"]["values"]["diffuse"], t[:3], rtol=1e-6)
        np.testing.assert_allclose(r["fit"]["values"]["shininess"], t[3], rtol=1e-6)


def test_shard_of_splits_contiguously_and_completely():
    from fitting.distributed import shard_of

    for n in (1, 2, 3, 7, 10):
        for processes in (1, 2, 3, 4):
            parts = [list(shard_of(n, p, processes)) for p in range(processes)]
            assert [i for part in parts for i in part] == list(range(n))
            sizes = [len(part) for part in parts]
            assert max(sizes) - min(sizes) <= 1
    assert list(shard_of(7, 0, 3)) == [0, 1, 2] and list(shard_of(7, 2, 3)) == [5, 6]


def test_initialize_rejects_a_bad_environment(monkeypatch):
    from diffphong.errors import DiffphongError
    from fitting.distributed import initialize

    monkeypatch.setenv("DIFFPHONG_NUM_PROCESSES", "two")
    with pytest.raises(DiffphongError, match="DIFFPHONG_NUM_PROCESSES: 'two' is not an integer"):
        initialize("localhost:1", None, 0)
