"""fitting.batch and `diffphong fit-batch`.

The sharded batch runs in a subprocess with 2 simulated CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=2): 5 problems of two meshes and two image
sizes (so problems, images, meshes and drawn-pixel counts are all padded) give, in float64,
the answers of `fitting.fit` on each problem alone, to rtol 1e-7 on the values (both
converge to the same optimum; they differ only by rounding inside the solver), with noisy
targets also the same standard errors (rtol 1e-6), and the batch's
outputs are split over both devices.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import scenes as ts  # noqa: E402

from diffphong import caches  # noqa: E402
from diffphong.errors import DiffphongError  # noqa: E402

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from diffphong.render import render
    from diffphong.scene import load_scene
    from fitting.fitter import fit
    from fitting import batch

    folder = sys.argv[1]
    free = "diffuse,specular,shininess"
    starts = [load_scene(f"{folder}/start_{i}.json") for i in range(5)]
    targets = [np.asarray(render(load_scene(f"{folder}/truth_{i}.json"))) for i in range(5)]
    results = batch.fit_batch(starts, targets, free, linear_init=False)

    # the same batch, by hand, to look at how its outputs are laid out
    mesh = batch.problem_mesh()
    prepared = batch.prepare_problems(starts, targets, free)
    sharding = NamedSharding(mesh, P(batch.AXIS))
    config = batch._config("lm", 100, 1e-10, 1e-12, False)
    size = batch.chunk_size(5, None, 2)
    args = jax.device_put(batch._rows((prepared.problems, prepared.theta0), 0, size), sharding)
    fn, _ = batch._compiled(mesh, config, *args)
    theta = fn(*args)["theta"]
    shards = sorted(theta.addressable_shards, key=lambda s: s.index[0].start)
    alone = [fit(s, t, free, linear_init=False) for s, t in zip(starts, targets)]
    # noisy targets: the standard errors are then well above rounding (noise-free, sigma is
    # ~1e-16 and the errors are rounding noise of the last steps, on both sides)
    rng = np.random.default_rng(7)
    noisy = [t + rng.normal(0.0, 1e-3, t.shape) for t in targets]
    noisy_batch = batch.fit_batch(starts, noisy, free)
    noisy_alone = [fit(s, t, free) for s, t in zip(starts, noisy)]
    out = {
        "devices": [str(d) for d in jax.devices()],
        "spec": str(theta.sharding.spec), "shape": list(theta.shape),
        "shards": [[str(s.device), s.index[0].start, s.index[0].stop] for s in shards],
        "shards_match": bool(np.allclose(np.concatenate([np.asarray(s.data) for s in shards])[:5],
                                          np.stack([r.theta for r in results]), rtol=1e-12)),
        "shapes": list(prepared.shapes),
        "batch": [{k: np.asarray(v).tolist() for k, v in r.values.items()} for r in results],
        "batch_se": [{k: np.asarray(v).tolist() for k, v in r.standard_errors.items()} for r in results],
        "batch_result": [r.result for r in results],
        "alone": [{k: np.asarray(v).tolist() for k, v in r.values.items()} for r in alone],
        "alone_se": [{k: np.asarray(v).tolist() for k, v in r.standard_errors.items()} for r in alone],
        "alone_result": [r.result for r in alone],
        "noisy_batch": [{k: np.asarray(v).tolist() for k, v in r.values.items()} for r in noisy_batch],
        "noisy_alone": [{k: np.asarray(v).tolist() for k, v in r.values.items()} for r in noisy_alone],
        "noisy_batch_se": [{k: np.asarray(v).tolist() for k, v in r.standard_errors.items()}
                           for r in noisy_batch],
        "noisy_alone_se": [{k: np.asarray(v).tolist() for k, v in r.standard_errors.items()}
                           for r in noisy_alone],
    }
    print("RESULT" + json.dumps(out))
""")

TRUTH = [((0.7, 0.5, 0.3), (0.4, 0.4, 0.4), 20.0), ((0.3, 0.6, 0.8), (0.2, 0.3, 0.5), 35.0),
         ((0.5, 0.5, 0.2), (0.5, 0.2, 0.3), 12.0), ((0.8, 0.3, 0.4), (0.3, 0.3, 0.3), 25.0),
         ((0.2, 0.4, 0.6), (0.6, 0.5, 0.4), 8.0)]


def _write_problems(folder):
    meshes = {"ico.obj": ts.icosphere(1), "uv.obj": ts.uv_sphere(6, 10)}
    for i, (diffuse, specular, shininess) in enumerate(TRUTH):
        mesh, (w, h) = ("ico.obj", (24, 24)) if i < 3 else ("uv.obj", (20, 16))
        truth = ts.scene_dict([(mesh, ts.material(diffuse=diffuse, specular=specular,
                                                  shininess=shininess))], width=w, height=h)
        start = ts.scene_dict([(mesh, ts.material(diffuse=[1.3 * d for d in diffuse],
                                                  specular=[0.7 * s for s in specular],
                                                  shininess=1.4 * shininess))], width=w, height=h)
        ts.write_scene(folder, truth, meshes, name=f"truth_{i}.json")
        ts.write_scene(folder, start, meshes, name=f"start_{i}.json")


@pytest.mark.slow  # a subprocess with 2 simulated devices compiles a batch: ~70 s
def test_two_devices_split_the_batch_and_match_fitting_alone(tmp_path):
    _write_problems(tmp_path)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_ENABLE_X64="1", TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    # 5 problems padded to 6 rows, 3 on each of the two devices, in order
    assert len(out["devices"]) == 2
    assert out["spec"] in ("P('problems',)", "PartitionSpec('problems',)") and out["shape"][0] == 6
    assert [s[1:] for s in out["shards"]] == [[0, 3], [3, 6]]
    assert out["shards"][0][0] != out["shards"][1][0]
    assert out["shards_match"]
    # padded to the larger image and mesh
    assert out["shapes"][:2] == [24, 24]
    assert out["batch_result"] == out["alone_result"] == ["successful"] * 5
    for b, a, (diffuse, specular, shininess) in zip(out["batch"], out["alone"], TRUTH):
        for name in ("diffuse", "specular", "shininess"):
            np.testing.assert_allclose(b[name], a[name], rtol=1e-7)
        np.testing.assert_allclose(b["diffuse"], diffuse, rtol=1e-6)
        np.testing.assert_allclose(b["specular"], specular, rtol=1e-6)
        np.testing.assert_allclose(b["shininess"], shininess, rtol=1e-6)
    # with noise (1e-3): the same optimum and the same standard errors (delta method at it)
    for b, a, be, ae in zip(out["noisy_batch"], out["noisy_alone"], out["noisy_batch_se"],
                            out["noisy_alone_se"]):
        for name in ("diffuse", "specular", "shininess"):
            np.testing.assert_allclose(b[name], a[name], rtol=1e-7)
            assert np.all(np.asarray(ae[name]) > 1e-6)  # far above rounding
            np.testing.assert_allclose(be[name], ae[name], rtol=1e-6)


# ------------------------------------------------------------------------ bad input


@pytest.fixture
def two_scenes(tmp_path):
    from diffphong.scene import load_scene

    mesh = {"ico.obj": ts.icosphere(1)}
    one = ts.write_scene(tmp_path, ts.scene_dict([("ico.obj", ts.material())], width=16,
                                                 height=12), mesh, name="one.json")
    lights = [{"position": [2, 2, 3], "intensity": 1.0}, {"position": [-2, 1, 3], "intensity": 0.5}]
    two = ts.write_scene(tmp_path, ts.scene_dict([("ico.obj", ts.material())], width=16,
                                                 height=12, lights=lights), mesh, name="two.json")
    return load_scene(one), load_scene(two)


def test_bad_input_is_one_clear_error(two_scenes):
    from fitting.batch import fit_batch

    one, two = two_scenes
    good = np.zeros((12, 16, 3))
    with pytest.raises(DiffphongError, match=r"b: .*shape \(12, 15, 3\)"):
        fit_batch([one, one], [good, np.zeros((12, 15, 3))], "diffuse", names=["a", "b"])
    with pytest.raises(DiffphongError, match="non-finite"):
        fit_batch([one], [np.full((12, 16, 3), np.nan)], "diffuse")
    with pytest.raises(DiffphongError, match="mean other leaves"):
        fit_batch([one, two], [good, good], "light_position")
    with pytest.raises(DiffphongError, match="unknown name"):
        fit_batch([one], [good], "glossiness")
    with pytest.raises(DiffphongError, match="solver"):
        fit_batch([one], [good], "diffuse", solver="newton")
    with pytest.raises(DiffphongError, match="2 scenes and 1 targets"):
        fit_batch([one, one], [good], "diffuse")


def test_chunk_size_rounds_up_to_the_devices():
    from fitting.batch import chunk_size

    assert chunk_size(5, None, 2) == 6
    assert chunk_size(100, 64, 1) == 64
    assert chunk_size(100, 63, 2) == 64
    assert chunk_size(3, 64, 4) == 4


def _run_cli(args):
    from diffphong_apps.cli import main

    return main(["--no-compile-cache", "fit-batch", *args])


def test_cli_bad_input_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "results"
    assert _run_cli([str(tmp_path / "missing"), "-o", str(out)]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    (tmp_path / "index.json").write_text(json.dumps({"scenes": [{"scene": "a.json"}]}))
    assert _run_cli([str(tmp_path), "-o", str(out), "--free", "diffuse"]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "needs \"target\"" in err
    assert _run_cli([str(tmp_path), "-o", str(out), "--batch-size", "0"]) == 2
    assert "--batch-size" in capsys.readouterr().err
    assert not out.exists()


def test_cli_folder_of_pairs_needs_targets(tmp_path, capsys):
    (tmp_path / "a.json").write_text("{}")
    assert _run_cli([str(tmp_path), "-o", str(tmp_path / "r"), "--free", "diffuse"]) == 2
    assert "no problems found" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_fits_a_synth_dataset(tmp_path, capsys):
    from data_synth import write_dataset

    data = tmp_path / "data"
    write_dataset(data, 3, seed=3, width=24, height=24, mesh_kind="icosphere", progress=False)
    out = tmp_path / "results"
    assert _run_cli([str(data), "-o", str(out), "--batch-size", "2", "--quiet"]) == 0
    rows = (out / "summary.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 4 and header[:2] == ["name", "result"]
    for row in rows[1:]:
        cells = dict(zip(header, row.split(",")))
        assert cells["result"] == "successful"
        assert float(cells["max_rel_err"]) < 1e-3
    fitted = json.loads((out / "scene_0000.json").read_text())
    assert fitted["fit"]["result"] == "successful" and "truth_errors" in fitted
    assert os.path.exists(os.path.join(out, fitted["objects"][0]["mesh"]))
    # one mesh kind, one size class: what the batch compiled is in every record's report
    assert fitted["fit"]["programs"]["size_classes"] == 1
    assert fitted["fit"]["programs"]["solve"] in (0, 1)  # 0: compiled by an earlier test


# ------------------------------------------------------------------------ batched paths


def _mixed_problems(folder, noise=0.0):
    """Four problems of two meshes and two image sizes (two groups for the batched
    preparation); in the dense group, problem 3's sphere is farther away, with more faces per
    screen tile, so that it needs larger binning capacities than problem 2 (busiest 8x8 tile:
    40 candidates, capacity 64, against 96, capacity 128)."""
    from diffphong.render import render
    from diffphong.scene import load_scene

    meshes = {"ico.obj": ts.icosphere(1), "dense.obj": ts.icosphere(3)}
    rng = np.random.default_rng(5)
    starts, targets, masks = [], [], []
    cases = [("ico.obj", 24, 20, (0.0, 0.3, 3.5)), ("ico.obj", 24, 20, (0.4, 0.2, 3.2)),
             ("dense.obj", 20, 16, (0.0, 0.3, 2.0)), ("dense.obj", 20, 16, (0.0, 0.3, 3.0))]
    for i, (mesh, w, h, eye) in enumerate(cases):
        camera = ts.perspective_camera(eye=eye, far=20.0)
        truth = ts.scene_dict([(mesh, ts.material(diffuse=(0.6, 0.4, 0.3), specular=0.3,
                                                  shininess=15.0 + 7 * i))],
                              width=w, height=h, camera=camera)
        start = ts.scene_dict([(mesh, ts.material(diffuse=(0.8, 0.3, 0.4), specular=0.2,
                                                  shininess=25.0))], width=w, height=h,
                              camera=camera)
        truth = load_scene(ts.write_scene(folder, truth, meshes, name=f"truth_{i}.json"))
        starts.append(load_scene(ts.write_scene(folder, start, meshes, name=f"start_{i}.json")))
        image = np.asarray(render(truth), np.float64)
        targets.append(image + rng.normal(0.0, noise, image.shape) if noise else image)
        mask = np.ones((h, w))
        mask[: h // 3, : w // 2] = 0.0  # some drawn pixels without weight
        masks.append(mask)
    return starts, targets, masks


@pytest.mark.slow  # compiles the rasterizer for 2 structures, single and vmapped: ~17 s
def test_batched_preparation_equals_building_each_problem(tmp_path, monkeypatch):
    """The vmapped rasterize + NumPy gathering gives the stacked arrays that building each
    problem alone (`objective.build_problem`, the fitter's own path) and padding gives, with
    capacities grown for the problem that needs more (none of its faces dropped)."""
    import jax

    import fitting
    from diffphong.render import rasterize
    from fitting import batch, batch_padding
    from fitting.objective import build_problem
    from fitting.params import make_layout

    free = "diffuse,specular,shininess"
    starts, targets, masks = _mixed_problems(tmp_path)
    caches.CAPACITIES.clear()
    rasterize(starts[2])  # seeds the capacities of the dense group with problem 2's needs
    seeded = dict(caches.CAPACITIES)
    prepared = batch.prepare_problems(starts, targets, free, masks=masks)
    key = next(iter(seeded))
    assert caches.CAPACITIES[key].per_tile > seeded[key].per_tile  # grown for problem 3

    layout = make_layout(free, [starts[0]])
    alone = []
    for s, t, m in zip(starts, targets, masks):
        sqrt_w = np.sqrt(np.repeat(m[..., None], 3, axis=-1))
        alone.append(build_problem([s], [t], layout, [sqrt_w]))
    assert prepared.shapes == batch_padding.Shapes(20, 24, max(int(p.views[0].target.shape[0])
                                                       for p in alone), 0, 0)
    expected = batch_padding.stack([batch_padding.padded(p, prepared.shapes) for p in alone])
    got, want = jax.tree_util.tree_leaves(prepared.problems), jax.tree_util.tree_leaves(expected)
    assert jax.tree_util.tree_structure(prepared.problems) == jax.tree_util.tree_structure(expected)
    for a, b in zip(got, want):
        assert a.shape == b.shape and a.dtype == b.dtype
        # float32: the vmapped call rounds a few normals and view directions differently
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
    assert prepared.counts == [int(np.count_nonzero(np.sqrt(m))) * 3 for m in masks]
    assert [r.stop for r in prepared.rows] == [p.num_residuals for p in alone]
    np.testing.assert_array_equal(prepared.theta0[0], np.asarray(fitting.to_theta(layout, starts[0])))


@pytest.mark.slow  # float64 compiles of the model and its Jacobian: ~30 s
def test_batched_report_equals_analyse_per_problem(tmp_path, x64):
    """`uncertainty.analyse_batch` over the padded batch gives what `analyse` gives for each
    unpadded problem (noisy targets, so the standard errors are well above rounding)."""
    import jax
    import jax.numpy as jnp

    from fitting import batch, batch_report
    from fitting.objective import build_problem
    from fitting.params import make_layout
    from fitting.uncertainty import (
        analyse,
        analyse_batch,
        length_scales,
        residuals_and_jacobian,
    )

    free = "diffuse,specular,shininess,light_position"
    starts, targets, masks = _mixed_problems(tmp_path, noise=2e-3)
    prepared = batch.prepare_problems(starts, targets, free, masks=masks)
    layout = prepared.layout
    thetas = prepared.theta0 + 0.01  # any point will do: the report is a function of it
    stacked = jax.tree_util.tree_map(jnp.asarray, prepared.problems)
    both = jax.jit(residuals_and_jacobian)
    r, jac = jax.vmap(both)(stacked, jnp.asarray(thetas))
    view = prepared.problems.views[0]
    models = np.asarray(view.target * view.sqrt_weight).reshape(len(starts), -1)
    centres = np.stack([batch_report.scene_centre(s) for s in starts])
    cameras = np.stack([np.asarray(s.camera.target) for s in starts])
    infos = analyse_batch(layout, thetas, r, jac, models, [x.stop for x in prepared.rows],
                          length_scales(layout, thetas, centres, cameras), rows=prepared.rows)
    for i, (s, t, m) in enumerate(zip(starts, targets, masks)):
        sqrt_w = np.sqrt(np.repeat(m[..., None], 3, axis=-1))
        problem = build_problem([s], [t], make_layout(free, [s]), [sqrt_w])
        theta = jnp.asarray(thetas[i])
        want = analyse(problem, theta, r=None, jac=None) if i == 0 else \
            analyse(problem, theta, r=both(problem, theta)[0], jac=both(problem, theta)[1])
        got = infos[i]
        assert got["n_residuals"] == want["n_residuals"]
        np.testing.assert_array_equal(got["flagged"], want["flagged"])
        np.testing.assert_allclose(got["standard_errors"], want["standard_errors"], rtol=1e-9)
        np.testing.assert_allclose(got["covariance"], want["covariance"], rtol=1e-8, atol=1e-18)
        np.testing.assert_allclose(got["sigma"], want["sigma"], rtol=1e-12)
        np.testing.assert_allclose(got["jacobian"], want["jacobian"], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got["identifiability"]["singular_values"],
                                   want["identifiability"]["singular_values"], rtol=1e-9,
                                   atol=1e-12)
        assert got["identifiability"]["unidentifiable"] == want["identifiability"]["unidentifiable"]


@pytest.mark.slow  # compiles both solvers vmapped in float64: ~60 s
def test_lean_lm_takes_optimistix_steps(tmp_path, x64):
    """`solve.lm_solve` (the LM loop of `fitting.fit` and the batch, which carries J^T J
    instead of J) takes the steps of optimistix's LM (`solve.optimistix_solve`): in float64, under vmap over padded
    problems, the same iteration counts and solutions on noise-free targets, and the same
    solutions on noisy ones (where the last steps, decided at rounding level by the Cauchy
    test, may differ in number)."""
    import jax
    import jax.numpy as jnp

    from fitting import batch
    from fitting.solve import lm_solve, optimistix_solve

    config = batch._config("lm", 100, 1e-10, 1e-12, True)
    lean = jax.jit(jax.vmap(lambda p, t: lm_solve(p, t, config)))
    ref = jax.jit(jax.vmap(lambda p, t: optimistix_solve(p, t, config)))
    for noise in (0.0, 1e-3):
        starts, targets, masks = _mixed_problems(tmp_path / str(noise), noise=noise)
        prepared = batch.prepare_problems(starts, targets, "diffuse,specular,shininess",
                                          masks=masks)
        stacked = jax.tree_util.tree_map(jnp.asarray, prepared.problems)
        theta0 = jnp.asarray(prepared.theta0)
        got, want = lean(stacked, theta0), ref(stacked, theta0)
        np.testing.assert_array_equal(got[1]["result"], want[1]["result"])
        assert np.all(np.asarray(want[1]["steps"]) > 3)
        if noise == 0.0:
            np.testing.assert_array_equal(got[1]["steps"], want[1]["steps"])
        np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got[1]["cost"], want[1]["cost"], rtol=1e-9, atol=1e-24)
