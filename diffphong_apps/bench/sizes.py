"""Meshes are data (`diffphong.sizes`): what padding to a size class costs, and what sharing
one program per class saves.

- padding cost: a frame whose mesh lies just above a class boundary (a UV sphere of 16,512
  faces and 8,258 vertices, padded to 18,432 and 9,216: 11.6% more of each), and the peers'
  icosphere (20,480 faces, a class of its own; 10,242 vertices padded to 11,264), rendered by `render` (padded, capacities sized for the whole
  class) against the same stages jitted on the unpadded arrays with the capacities the
  mesh itself needs; hard forward and soft forward+backward, side by side
  (`time_interleaved`: the ratios are per round).
- new meshes in one process: four meshes of different connectivity in one class, rendered
  one after another in a fresh process: the wall time of each first render and the programs
  XLA compiled for it (jax.monitoring's backend-compile events).
- a new user's `diffphong render` of a mesh never seen before, in a fresh process whose
  persistent cache holds the class (another mesh rendered by an earlier process): wall
  time of the whole command.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from .common import Table, clock, round_ratios, time_interleaved

#: the mesh just above a class boundary: 2 * 129 * 64 = 16,512 faces (0.8% above the class
#: of 16,384, so padded to the next one, 18,432)
ABOVE = (65, 129)
#: four meshes of different connectivity in one class (768 vertices, 1536 faces)
ONE_CLASS = (("torus 40x18", ("torus", 1.0, 0.4, 40, 18)), ("UV sphere 20x40", ("uv_sphere", 20, 40)),
             ("torus 32x23", ("torus", 1.0, 0.4, 32, 23)), ("UV sphere 17x46", ("uv_sphere", 17, 46)))


def _mesh(spec):
    from data_synth import meshes

    return getattr(meshes, spec[0])(*spec[1:])


def _scene(mesh, side: int, mode: str):
    from data_synth.catalogue import peer_sphere

    v, f = mesh
    v = np.asarray(v, np.float64) / np.max(np.linalg.norm(v, axis=1))
    return peer_sphere(0, side, side, mode=mode, k=8, mesh=(v, f))


def _padding_rows(table: Table, quick: bool) -> None:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import diffphong
    from diffphong import caches
    from data_synth import meshes

    side = 64 if quick else 256
    repeats = 3 if quick else 11
    cases = [("UV sphere just above a class", meshes.uv_sphere(*((9, 30) if quick else ABOVE))),
             ("icosphere (the peers' sphere)", meshes.icosphere(3 if quick else 5))]
    for label, mesh in cases:
        for mode in ("hard", "soft"):
            scene = diffphong.canonicalize(_scene(mesh, side, mode))
            diffphong.render(scene)  # sizes the class's capacities, as a user's first call
            padded = diffphong.canonicalize(diffphong.pad_scene(scene))
            own = diffphong.counted_capacities(scene, whole_class=False)
            cls = caches.CAPACITIES[diffphong.capacity_key(scene)]
            image = lambda s, c: diffphong.render_with_capacities(s, c)[0]
            if mode == "hard":
                run = eqx.filter_jit(image)
            else:
                run = eqx.filter_jit(eqx.filter_grad(lambda s, c: jnp.sum(image(s, c))))
            entry = (lambda: diffphong.render(scene)) if mode == "hard" else \
                (lambda g=eqx.filter_jit(eqx.filter_grad(lambda s: jnp.sum(diffphong.render(s)))):
                 jax.tree_util.tree_leaves(g(scene)))
            leaves = jax.tree_util.tree_leaves
            fns = {"unpadded": lambda: leaves(run(scene, own)),
                   "padded": lambda: leaves(run(padded, cls)), "entry": entry}
            t = time_interleaved(fns, repeats)
            q = round_ratios(t["padded"], t["unpadded"])
            (v_class, f_class), = diffphong.mesh_classes(scene)
            table.add(label, scene.num_faces, f_class, scene.objects[0].mesh.vertices.shape[0],
                      v_class, "hard forward" if mode == "hard" else "soft forward+backward",
                      1e3 * t["unpadded"]["median"], 1e3 * t["padded"]["median"], q[1],
                      f"{q[0]:.3f}-{q[2]:.3f}", 1e3 * t["entry"]["median"])


def _one_process(quick: bool) -> dict:
    """Child process: four meshes of one class, each one's first render timed."""
    import jax

    import diffphong
    from diffphong import caches

    caches.listen_for_compiles()
    side = 64 if quick else 128
    rows = []
    for label, spec in ONE_CLASS:
        scene = _scene(_mesh(spec), side, "hard")
        t0, start = time.time(), clock()
        jax.block_until_ready(diffphong.render(scene))
        wall = clock() - start
        compiled, loaded = caches.backend_compiles_since(t0)
        rows.append([label, scene.num_faces, str(diffphong.mesh_classes(scene)[0]), wall,
                     compiled, caches.compile_seconds_since(t0)])
    return {"rows": rows, "side": side}


def _write_scene(folder: str, name: str, mesh) -> str:
    v, f = mesh
    v = np.asarray(v) / np.max(np.linalg.norm(v, axis=1))
    with open(os.path.join(folder, f"{name}.obj"), "w") as out:
        out.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in v)
        out.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    scene = {"image": {"width": 128, "height": 128},
             "camera": {"eye": [0, 0, 3], "target": [0, 0, 0]},
             "lights": [{"position": [2, 2, 3], "intensity": 1}], "attenuation_k": 1.0,
             "objects": [{"mesh": f"{name}.obj", "material": {"diffuse": [0.7, 0.5, 0.3],
                                                             "specular": 0.4,
                                                             "shininess": 20}}]}
    path = os.path.join(folder, f"{name}.json")
    with open(path, "w") as out:
        json.dump(scene, out)
    return path


def _command_rows(table: Table) -> None:
    with tempfile.TemporaryDirectory() as folder:
        env = dict(os.environ, DIFFPHONG_CACHE_DIR=os.path.join(folder, "cache"),
                   DIFFPHONG_PROGRAM_CACHE="1")
        runs = [("first mesh, empty cache", "torus", _mesh(ONE_CLASS[0][1])),
                ("never-seen mesh, same class", "uv_sphere", _mesh(ONE_CLASS[1][1])),
                ("never-seen mesh, same class", "torus2", _mesh(ONE_CLASS[2][1]))]
        for label, name, mesh in runs:
            path = _write_scene(folder, name, mesh)
            start = clock()
            done = subprocess.run([sys.executable, "-m", "diffphong_apps", "render", path, "-o",
                                   os.path.join(folder, f"{name}.exr")], env=env,
                                  capture_output=True, text=True, timeout=600)
            wall = clock() - start
            if done.returncode != 0:
                raise RuntimeError(done.stderr)
            report = done.stderr.strip().splitlines()[-1]
            table.add(label, name, int(mesh[1].shape[0]), wall,
                      report.split(" raster in ", 1)[-1].split(" -> ")[0])


def run(quick: bool) -> list[Table]:
    from .common import run_worker

    padding = Table("sizes_padding", "The cost of padding to a size class (side by side)",
                    ["mesh", "faces", "face class", "vertices", "vertex class", "work",
                     "unpadded ms", "padded ms", "padded / unpadded median",
                     "ratio quartiles", "render() ms"])
    _padding_rows(padding, quick)
    padding.notes.append("unpadded: the stages (`render_with_capacities`, jitted) on the mesh's "
                         "own arrays with the capacities it alone needs; padded: the same on "
                         "the mesh padded to its class with the class's capacities (the "
                         "program `render` runs for every mesh of the class); render(): the "
                         "entry point itself (padding cached, capacities looked up, overflow "
                         "checked), for the same mesh; medians of interleaved rounds")
    within = Table("sizes_process", "Four meshes of one class in one fresh process (hard, "
                   "first render of each)",
                   ["mesh", "faces", "class (vertices, faces)", "first render s",
                    "programs compiled", "compile s"])
    out = run_worker({"family": "sizes", "quick": quick})
    for row in out["rows"]:
        within.add(*row)
    within.notes.append(f"{out['side']}x{out['side']}; programs compiled: XLA compiles "
                        "reported by jax.monitoring during that render")
    command = Table("sizes_command", "`diffphong render` of a never-seen mesh (fresh process, "
                    "128x128 hard)", ["run", "mesh", "faces", "wall s", "render report"])
    _command_rows(command)
    command.notes.append("each row a new process sharing one persistent cache folder; wall: "
                         "the whole command, Python start and JAX import included")
    return [padding, within, command]
