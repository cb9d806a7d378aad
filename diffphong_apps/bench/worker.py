"""One benchmark case in a fresh process: `python -m diffphong_apps.bench.worker JSON`.

Prints one JSON line: first-call and steady times of the forward render (and of the
forward+backward when asked), and the process's peak resident memory. A fresh process is
what makes the first call a cold compile (or a persistent-cache hit when `cache_dir` is
given) and the peak memory that of this case alone.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(spec: dict) -> dict:
    if spec.get("family") == "sizes":  # four meshes of one class (bench/sizes.py)
        from .sizes import _one_process
        return _one_process(spec["quick"])
    if spec.get("cache_dir"):
        os.environ["DIFFPHONG_CACHE_DIR"] = spec["cache_dir"]
    if "program_cache" in spec:
        os.environ["DIFFPHONG_PROGRAM_CACHE"] = "1" if spec["program_cache"] else "0"
    import jax

    if spec.get("x64"):
        jax.config.update("jax_enable_x64", True)
    if spec.get("cache_dir"):
        from diffphong import enable_compile_cache
        enable_compile_cache()
    from diffphong.render import render
    from .common import block, loss_grad, sphere_scene, time_call

    scene = sphere_scene(spec["subdivisions"], spec["width"], spec["height"],
                         mode=spec.get("mode", "hard"), k=spec.get("k", 8))
    out = {"faces": scene.num_faces, "rss_before_mib": _rss_mib()}
    repeats = spec.get("repeats", 3)
    start, cpu = time.perf_counter(), time.process_time()
    block(render(scene))
    out["forward_first_s"] = time.perf_counter() - start
    out["forward_first_cpu_s"] = time.process_time() - cpu
    out["forward_s"] = time_call(lambda: render(scene), repeats, warmup=0)["median"]
    if spec.get("backward"):
        start, cpu = time.perf_counter(), time.process_time()
        grad = loss_grad(scene)
        block(jax.tree_util.tree_leaves(grad(scene)))
        out["backward_first_s"] = time.perf_counter() - start
        out["backward_first_cpu_s"] = time.process_time() - cpu
        out["forward_backward_s"] = time_call(
            lambda: jax.tree_util.tree_leaves(grad(scene)), repeats, warmup=0)["median"]
    out["peak_rss_mib"] = _rss_mib()
    return out


if __name__ == "__main__":
    print(json.dumps(main(json.loads(sys.argv[1]))))
