"""Memory stays bounded: 512x512 soft mode with 100k faces, forward and backward (jax.grad of
the image sum with respect to the whole Scene), in a fresh subprocess whose peak resident set
size (resource.getrusage ru_maxrss) must stay under 4 GiB. Slow: compiling and running take
minutes on two cores."""

import json
import subprocess
import sys
import textwrap

import pytest

LIMIT_GIB = 4.0

SCRIPT = textwrap.dedent("""
    import json, os, resource, sys, time
    sys.path.insert(0, sys.argv[2])
    import jax, jax.numpy as jnp, numpy as np
    import diffphong
    from scenes import material, scene_dict, uv_sphere, write_scene

    folder = sys.argv[1]
    vertices, faces = uv_sphere(201, 250)  # 2 * 250 * 200 = 100,000 faces
    scene = scene_dict([("sphere.obj", material())], width=512, height=512,
                       raster={"mode": "soft", "sigma": 1e-5, "gamma": 1e-4,
                               "faces_per_pixel": 8})
    scene = diffphong.load_scene(write_scene(folder, scene, {"sphere.obj": (vertices, faces)}))
    start = time.perf_counter()
    image = jax.block_until_ready(diffphong.render(scene))
    forward = time.perf_counter() - start
    start = time.perf_counter()
    grad = jax.block_until_ready(jax.grad(lambda s: jnp.sum(diffphong.render(s)), allow_int=True)(scene))
    backward = time.perf_counter() - start
    finite = all(bool(np.all(np.isfinite(np.asarray(g)))) for g in jax.tree_util.tree_leaves(grad)
                 if g.dtype != jax.dtypes.float0)
    print(json.dumps({"faces": scene.num_faces, "peak_rss_gib": resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss / 2**20, "forward_s": forward, "backward_s": backward,
        "finite": finite, "drawn": float(np.mean(np.abs(np.asarray(image) -
                                                     np.asarray(scene.background)).max(-1) > 1e-3)),
        "vertex_grad_nonzero": int(np.sum(np.any(np.asarray(grad.objects[0].mesh.vertices) != 0, -1)))}))
""")


@pytest.mark.slow
def test_soft_512_100k_faces_forward_backward_memory(tmp_path):
    import os
    tests = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), tests],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    print(result)
    assert result["faces"] == 100_000
    assert result["finite"]
    assert result["drawn"] > 0.2 and result["vertex_grad_nonzero"] > 10_000  # real work done
    assert result["peak_rss_gib"] < LIMIT_GIB, result
