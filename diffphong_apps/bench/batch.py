"""Fits per second of `fit_batch` against batch size, and of `fitting.fit` in a loop.

`batch_benchmark(sizes, quick)` fits `max(sizes)` small problems (a 32x24 image of a
320-face sphere; diffuse, specular and shininess free: 7 numbers; noise-free targets of
random materials, starts 30-40% away). For each size B it times one `fit_batch` call over
the first B problems after a warm-up call of the same shapes (so compilation is excluded;
preparation, i.e. rasterizing and padding, and the report are included; the median of
`repeats` calls), and it times
`fitting.fit` one problem after another over the first 64 problems (after its own warm-up),
once before and once after the batches; the speedup is against the faster of the two loop
runs. Run it as ``python -m diffphong_apps.bench.batch [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

FREE = "diffuse,specular,shininess"


def _problems(count: int, folder: str, width: int = 32, height: int = 24):
    import equinox as eqx
    import jax.numpy as jnp

    from data_synth.catalogue import batch_bench_scene, load_with_mesh, sphere_mesh
    from diffphong import render

    base = load_with_mesh(batch_bench_scene(width, height), *sphere_mesh(2)[:2], folder)
    rng = np.random.default_rng(0)
    where = lambda s: (s.objects[0].material.diffuse, s.objects[0].material.specular,
                       s.objects[0].material.shininess)
    starts, targets = [], []
    for _ in range(count):
        d, sp, sh = rng.uniform(0.2, 0.9, 3), rng.uniform(0.1, 0.6, 3), rng.uniform(5.0, 50.0)
        truth = eqx.tree_at(where, base, tuple(jnp.asarray(v, base.background.dtype)
                                               for v in (d, sp, sh)))
        targets.append(np.asarray(render(truth)))
        f = rng.choice([0.65, 1.35], 7) * rng.uniform(0.95, 1.05, 7)
        starts.append(eqx.tree_at(where, base, tuple(jnp.asarray(v, base.background.dtype) for v in
                                                     (d * f[:3], sp * f[3:6], sh * f[6]))))
    return starts, targets


def _loop_rate(starts, targets, count: int) -> tuple[float, int]:
    from fitting.fitter import fit

    fit(starts[0], targets[0], FREE)  # warm-up: compiles
    begin = time.perf_counter()
    ok = sum(fit(s, t, FREE).success for s, t in zip(starts[:count], targets[:count]))
    return count / (time.perf_counter() - begin), ok


def batch_benchmark(sizes=(1, 4, 16, 64, 256), quick: bool = False, repeats: int = 3) -> list[dict]:
    """One dict per batch size: fits_per_second (fit_batch), loop_fits_per_second
    (fitting.fit one by one: the faster of the runs before and after the batches, which are
    loop_before and loop_after), speedup, seconds (prepare + solve + finish), their parts,
    compile_seconds, successful, devices."""
    import jax

    from fitting import batch

    sizes = (1, 4, 16) if quick else tuple(sizes)
    loop_count = 4 if quick else 64
    with tempfile.TemporaryDirectory() as folder:
        starts, targets = _problems(max(max(sizes), loop_count), folder)
        loop_before, loop_ok = _loop_rate(starts, targets, loop_count)
        rows = []
        for size in sizes:
            warm = batch.fit_batch(starts[:size], targets[:size], FREE)
            # the same steps as fit_batch, timed one by one; the repeat of median total kept
            config, mesh = batch._config("lm", 100, 1e-10, 1e-12, True), batch.problem_mesh()
            runs = []
            for _ in range(repeats):
                begin = time.perf_counter()
                prepared = batch.prepare_problems(starts[:size], targets[:size], FREE)
                solve_begin = time.perf_counter()
                out, _ = batch.solve_prepared(prepared, config, mesh)
                solve_end = time.perf_counter()
                results = batch.finish(prepared, out, config, 0.0, 0.0)
                end = time.perf_counter()
                runs.append((end - begin, begin, solve_begin, solve_end, end, out, results))
            seconds, begin, solve_begin, solve_end, end, out, results = sorted(
                runs, key=lambda run: run[0])[len(runs) // 2]
            rows.append({"batch_size": size, "fits_per_second": size / seconds,
                         "prepare_seconds": solve_begin - begin,
                         "solve_seconds": solve_end - solve_begin, "finish_seconds": end - solve_end,
                         "solve_fits_per_second": size / (solve_end - solve_begin),
                         "max_iterations": int(out["steps"].max()),
                         "seconds": seconds,
                         "compile_seconds": warm[0].compile_seconds,
                         "successful": sum(r.success for r in results),
                         "loop_successful": f"{loop_ok}/{loop_count}",
                         "devices": len(jax.devices())})
        loop_after, _ = _loop_rate(starts, targets, loop_count)
    loop_rate = max(loop_before, loop_after)
    for row in rows:
        row.update(loop_fits_per_second=loop_rate, loop_before=loop_before, loop_after=loop_after,
                   speedup=row["fits_per_second"] / loop_rate)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    rows = batch_benchmark(quick=args.quick)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{time.strftime('%Y-%m-%d %H:%M')}; fitting.fit in a loop ({rows[0]['loop_successful']} successful): "
          f"{rows[0]['loop_before']:.1f} fits/s before the batches, {rows[0]['loop_after']:.1f} "
          "after (the faster is used)")
    print("| batch | fits/s batch | fits/s loop | speedup | batch s (prepare + solve + report) "
          "| fits/s of the solve alone | compile s | ok |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['batch_size']} | {r['fits_per_second']:.1f} | {r['loop_fits_per_second']:.1f} "
              f"| {r['speedup']:.1f}x | {r['seconds']:.2f} ({r['prepare_seconds']:.2f} + "
              f"{r['solve_seconds']:.2f} + {r['finish_seconds']:.2f}) "
              f"| {r['solve_fits_per_second']:.0f} | {r['compile_seconds']:.1f} "
              f"| {r['successful']}/{r['batch_size']} |")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
