"""Writing a dataset of random scenes with their ground truth (`diffphong synth`).

Layout of OUTDIR (every file written atomically; ``index.json`` and ``index.csv`` last, so an
index never lists a file that is not complete; the whole dataset is built in a hidden folder
beside OUTDIR and moved in only when complete, so an interrupted run leaves nothing)::

    index.json, index.csv          the list of scenes (below)
    scene_0000/scene.json          the ground truth: rendering it gives target.exr exactly;
                                   its "synth" section records the seed, the mesh kind and
                                   the ranges, its "ground_truth" section the values of the
                                   fittable parameters (shaped as `diffphong fit` reports them)
    scene_0000/start.json          the same scene with the `free` parameters perturbed: a
                                   starting point for `diffphong fit start.json target.exr`
                                   (its "synth" section records `free` and the perturbation)
    scene_0000/mesh.obj            the mesh (world space)
    scene_0000/target.exr          the rendered image (linear)
    scene_0000/preview.png         the same image, 8-bit sRGB

With a texture kind (`diffphong synth --textured`), the mesh carries spherical texture
coordinates (`data_synth.textures.sphere_uv` about the mesh's centre), the diffuse
reflectance is a procedural texture (checkers or smooth noise), written beside each scene
file as linear EXR (``scene.objects0.diffuse.exr``; ``start.json``'s is uniform, the truth's
mean perturbed), and ``albedo.png`` previews the truth.

Scene i is drawn from ``np.random.SeedSequence(seed).spawn(count)[i]``: one seed gives the
whole dataset, and each scene is reproducible on its own from (seed, i).
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import tempfile
from typing import Any

import numpy as np

from diffphong.atomic import atomic_write_json, atomic_write_text
from diffphong.errors import DiffphongError
from diffphong.scene import FREE_NAMES

from .sampler import SceneRanges, parameter_values, perturb_scene, sample_scene

__all__ = ["DEFAULT_FREE", "INDEX_FORMAT", "TEXTURE_KINDS", "scene_seed", "write_dataset",
           "write_scene"]

INDEX_FORMAT = "diffphong-synth/1"
#: the parameters one image of a scene determines (ambient light and light intensity are
#: fixed: with them free, ambient/ambient_light and diffuse/intensity trade off exactly)
DEFAULT_FREE = ("ambient", "diffuse", "specular", "shininess", "attenuation_k", "light_position")
CSV_COLUMNS = ("name", "scene", "start", "target", "preview", "mesh", "mesh_kind", "seed",
               "index", "faces", "width", "height")


def scene_seed(seed: int, index: int, count: int) -> np.random.SeedSequence:
    """The seed sequence of scene `index` of a dataset of `count` scenes drawn from `seed`."""
    return np.random.SeedSequence(seed).spawn(count)[index]


def write_scene(folder: str | os.PathLike, scene: dict[str, Any], meshes: dict[str, Any],
                name: str = "scene.json") -> str:
    """Writes each mesh ({file name: (vertices, faces) or (vertices, faces, per-corner uv)})
    and the scene JSON into `folder` (created if missing; atomically) and returns the scene
    file's path, for `load_scene`."""
    from diffphong.mesh import save_obj

    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    for file_name, (vertices, faces, *uv) in meshes.items():
        save_obj(os.path.join(folder, file_name), vertices, faces, uv=uv[0] if uv else None)
    path = os.path.join(folder, name)
    atomic_write_json(path, scene)
    return path


def _ground_truth(scene, free) -> dict[str, Any]:
    names = [n for n in FREE_NAMES if n != "attenuation_k" or scene.attenuation_k is not None]
    return {"free": ",".join(free), "values": parameter_values(scene, names)}


def write_dataset(outdir: str | os.PathLike, count: int, seed: int,
                  ranges: SceneRanges | None = None, *, width: int = 64, height: int = 48,
                  mesh_kind: str | None = None, free=DEFAULT_FREE,
                  perturbation: tuple[float, float] = (0.1, 0.3),
                  progress: bool = True, textured: str | None = None,
                  texture_size: int = 64) -> dict[str, Any]:
    """Writes `count` random scenes drawn from `seed` into `outdir` (see the module docstring)
    and returns the index. `free` names the parameters that `start.json` perturbs by a
    relative amount in `perturbation`. A progress bar goes to stderr when `progress`.
    `textured`: None, or a texture kind of TEXTURE_KINDS for every object's diffuse
    reflectance (`texture_size` texels square)."""
    ranges = SceneRanges() if ranges is None else ranges
    if not (isinstance(count, int) and count >= 1):
        raise DiffphongError(f"--count: {count!r} is not allowed; an integer >= 1 is needed")
    if not (isinstance(seed, int) and seed >= 0):
        raise DiffphongError(f"--seed: {seed!r} is not allowed; an integer >= 0 is needed")
    if textured is not None and textured not in TEXTURE_KINDS:
        raise DiffphongError(f"--textured: {textured!r} is not one of {', '.join(TEXTURE_KINDS)}")
    if not (isinstance(texture_size, int) and 2 <= texture_size <= 4096):
        raise DiffphongError(f"--texture-size: {texture_size!r} is not allowed; an integer from "
                             "2 to 4096 is needed")
    free = tuple(free)
    outdir = os.fspath(outdir)
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise DiffphongError(f"{outdir}: exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(outdir))
    if not os.path.isdir(parent):
        raise DiffphongError(f"{outdir}: parent folder {parent} does not exist")
    # Everything is written into a hidden folder beside `outdir` and moved into place only
    # when the whole dataset is there: an interrupted or failed run leaves no partial scene
    # and leaves an existing dataset in `outdir` as it was.
    name = os.path.basename(os.path.abspath(outdir))
    final, outdir = outdir, tempfile.mkdtemp(dir=parent, prefix=f".{name}.", suffix=".partial")
    try:
        index = _write_scenes(outdir, count, seed, ranges, width, height, mesh_kind, free,
                              perturbation, progress, (textured, texture_size))
        _move_into(outdir, final)
    finally:
        shutil.rmtree(outdir, ignore_errors=True)
    return index


def _move_into(work: str, final: str) -> None:
    """Moves each entry of `work` into `final` (created if needed), replacing entries of the
    same name; the index goes last, so a dataset's index never points at missing scenes."""
    from diffphong.atomic import check_stop

    check_stop()  # an interrupt that Python dropped in a finalizer still stops the run here
    if not os.path.isdir(final):
        os.rename(work, final)
        return
    names = sorted(os.listdir(work), key=lambda n: n.startswith("index."))
    trash = tempfile.mkdtemp(dir=os.path.dirname(os.path.abspath(final)), prefix=".old.")
    try:
        for name in names:
            target = os.path.join(final, name)
            if os.path.lexists(target):
                os.rename(target, os.path.join(trash, name))
            os.rename(os.path.join(work, name), target)
    finally:
        shutil.rmtree(trash, ignore_errors=True)


#: procedural textures of `diffphong synth --textured`
TEXTURE_KINDS = ("noise", "checkers")


def _texture(kind: str, size: int, rng) -> np.ndarray:
    from .textures import checkers, smooth_noise

    if kind == "checkers":
        a, b = rng.uniform(0.1, 0.9, 3), rng.uniform(0.1, 0.9, 3)
        return checkers(size, 8, a, b)
    return smooth_noise(size, seed=int(rng.integers(2**31)))


def _textured(folder: str, sample, kind: str, size: int, rng):
    """The sample's mesh with spherical texture coordinates, and its scene dict with the
    diffuse reflectance a procedural texture (written as albedo.exr, previewed as albedo.png)."""
    from diffphong.images import write_image

    from .textures import sphere_uv

    vertices = np.asarray(sample.vertices, np.float64)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    uv = sphere_uv(vertices - centre, sample.faces)
    texels = _texture(kind, size, rng)
    write_image(os.path.join(folder, "albedo.exr"), texels)
    write_image(os.path.join(folder, "albedo.png"), texels)
    scene = dict(sample.scene)
    scene["objects"] = [{**o, "material": {**o["material"], "diffuse": {"texture": "albedo.exr"}}}
                        for o in scene["objects"]]
    return scene, (sample.vertices, sample.faces, uv)


def _write_scenes(outdir, count, seed, ranges, width, height, mesh_kind, free, perturbation,
                  progress, texture=(None, 64)):
    import jax

    from diffphong.images import write_image
    from diffphong.render import render
    from diffphong.scene import load_scene, save_scene

    seeds = np.random.SeedSequence(seed).spawn(count)
    entries = []
    bar = _progress(count, progress)
    try:
        for i, sequence in enumerate(seeds):
            name = f"scene_{i:04d}"
            folder = os.path.join(outdir, name)
            os.makedirs(folder, exist_ok=True)
            rng = np.random.default_rng(sequence)
            sample = sample_scene(rng, ranges, width=width, height=height, mesh_kind=mesh_kind,
                                  seed_record={"seed": seed, "index": i, "count": count})
            scene_dict, mesh = sample.scene, (sample.vertices, sample.faces)
            if texture[0] is not None:
                scene_dict, mesh = _textured(folder, sample, texture[0], texture[1], rng)
            scene_path = write_scene(folder, scene_dict, {"mesh.obj": mesh})
            scene = load_scene(scene_path)
            if texture[0] is not None:  # save_scene writes it again beside the scene
                os.remove(os.path.join(folder, "albedo.exr"))
            truth = _ground_truth(scene, [n for n in free
                                          if n != "attenuation_k" or scene.attenuation_k is not None])
            if texture[0] is not None:  # the truth's texture: the file save_scene writes
                truth["values"]["diffuse"] = {"texture": "scene.objects0.diffuse.exr"}
            image = np.asarray(jax.block_until_ready(render(_without_paths(scene))))
            write_image(os.path.join(folder, "target.exr"), image)
            write_image(os.path.join(folder, "preview.png"), image)
            save_scene(scene, scene_path, extra={"synth": sample.scene["synth"],
                                                 "ground_truth": truth})
            start = perturb_scene(scene, truth["free"].split(","), rng, *perturbation)
            save_scene(start, os.path.join(folder, "start.json"),
                       extra={"synth": {**sample.scene["synth"], "start": {
                           "free": truth["free"], "perturbation": list(perturbation)}}})
            entries.append({"name": name, "scene": f"{name}/scene.json",
                            "start": f"{name}/start.json", "target": f"{name}/target.exr",
                            "preview": f"{name}/preview.png", "mesh": f"{name}/mesh.obj",
                            "mesh_kind": sample.mesh_kind, "seed": seed, "index": i,
                            "faces": int(sample.faces.shape[0]), "width": width,
                            "height": height, "free": truth["free"],
                            **({"texture": texture[0]} if texture[0] else {})})
            bar.update(1)
    finally:
        bar.close()
    index = {"format": INDEX_FORMAT, "seed": seed, "count": count, "width": width,
             "height": height, "mesh_kind": mesh_kind, "free": ",".join(free),
             "perturbation": list(perturbation), "ranges": ranges.to_dict(),
             **({"textured": texture[0], "texture_size": texture[1]} if texture[0] else {}),
             "scenes": entries}
    table = io.StringIO()
    writer = csv.DictWriter(table, CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(entries)
    atomic_write_text(os.path.join(outdir, "index.csv"), table.getvalue())
    atomic_write_json(os.path.join(outdir, "index.json"), index)
    return index


def _without_paths(scene):
    """`scene` with its (static) mesh paths blanked, so that scenes of one mesh kind share a
    compiled renderer instead of compiling once per mesh file."""
    import dataclasses

    objects = tuple(dataclasses.replace(o, mesh=dataclasses.replace(o.mesh, path=""))
                    for o in scene.objects)
    return dataclasses.replace(scene, objects=objects)


def _progress(count: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=count, desc="synth", unit="scene", disable=not enabled, leave=False)
