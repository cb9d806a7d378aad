"""Random scenes from an explicit seed, with ranges a user can set.

`sample_scene(seed, ranges)` draws one scene: a procedural mesh at the origin, a Phong
material, one or more point lights on the camera's side of the object, a look-at camera on a
sphere around the object and the attenuation constant k. The result is the scene file's JSON
(SCENE_FORMAT.md) plus the mesh arrays; the JSON *is* the ground truth (rendering it gives the
target) and carries a ``"synth"`` section with the seed that reproduces it.

`perturb_scene(scene, names, rng)` moves named parameters of a `Scene` by a relative amount,
for fitting starts; `parameter_values(scene, names)` reads them back in the shape of the
fitter's standard errors (a triple or a number per object / light, a list where several).
"""

from __future__ import annotations

import os

import dataclasses
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from diffphong.errors import DiffphongError
from diffphong.scene import FREE_NAMES, Scene

from . import meshes

__all__ = ["MESH_KINDS", "SampledScene", "SceneRanges", "mesh_for", "parameter_values",
           "perturb_scene", "rng_from_seed", "sample_scene"]

#: the mesh kinds a sampler can draw (``data_synth.meshes``), at the detail used by `mesh_for`
MESH_KINDS = ("icosphere", "uv_sphere", "blob", "torus", "cube", "plane")


@dataclasses.dataclass(frozen=True)
class SceneRanges:
    """Ranges of the random scenes; every pair is (low, high), drawn uniformly unless noted.

    Reflectances are per channel (``grey_materials`` draws one value for all three);
    shininess is drawn log-uniformly. Meshes are scaled to a bounding radius of 1, so the
    default camera distances (in those units) show the whole object. Lights sit at ``light_distance`` from the origin in a
    direction within ``light_spread_deg`` of the camera's, so the lit side (and, on round
    meshes, the highlight) faces the camera. ``attenuation_k=None`` writes scenes without
    distance attenuation.
    """
    ambient: tuple[float, float] = (0.05, 0.2)
    diffuse: tuple[float, float] = (0.2, 0.9)
    specular: tuple[float, float] = (0.2, 0.6)
    shininess: tuple[float, float] = (8.0, 60.0)
    grey_materials: bool = False
    ambient_light: tuple[float, float] = (0.1, 0.3)
    lights: tuple[int, int] = (1, 1)
    light_distance: tuple[float, float] = (2.5, 4.0)
    light_spread_deg: float = 50.0
    light_intensity: tuple[float, float] = (2.0, 5.0)
    attenuation_k: tuple[float, float] | None = (0.5, 2.0)
    camera_distance: tuple[float, float] = (3.2, 4.5)
    camera_elevation_deg: tuple[float, float] = (-20.0, 40.0)
    camera_azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    fov_y_deg: float = 40.0
    mesh_kinds: tuple[str, ...] = ("icosphere", "blob", "torus")
    mesh_detail: int = 3

    def __post_init__(self):
        pairs = {"ambient": 0.0, "diffuse": 0.0, "specular": 0.0, "shininess": 1e-12,
                 "ambient_light": 0.0, "light_distance": 1e-12, "light_intensity": 0.0,
                 "camera_distance": 1e-12, "camera_elevation_deg": -89.0,
                 "camera_azimuth_deg": -math.inf}
        for name, lowest in pairs.items():
            _check_pair(name, getattr(self, name), lowest)
        if self.camera_elevation_deg[1] > 89.0:
            _bad("camera_elevation_deg", self.camera_elevation_deg, "within [-89, 89]")
        if self.attenuation_k is not None:
            _check_pair("attenuation_k", self.attenuation_k, 0.0)
        lo, hi = self.lights
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            _bad("lights", self.lights, "two integers 1 <= low <= high")
        if not 0.0 <= self.light_spread_deg < 90.0:
            _bad("light_spread_deg", self.light_spread_deg, "0 <= spread < 90")
        if not 0.0 < self.fov_y_deg < 180.0:
            _bad("fov_y_deg", self.fov_y_deg, "0 < fov < 180")
        if not self.mesh_kinds or any(k not in MESH_KINDS for k in self.mesh_kinds):
            _bad("mesh_kinds", self.mesh_kinds, f"a non-empty tuple of {', '.join(MESH_KINDS)}")
        if not (isinstance(self.mesh_detail, int) and 0 <= self.mesh_detail <= 6):
            _bad("mesh_detail", self.mesh_detail, "an integer 0..6")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _jsonable(value):
    return list(value) if isinstance(value, tuple) else value


def _bad(field: str, value, allowed: str):
    raise DiffphongError(f"SceneRanges.{field}: {value!r} is not allowed; {allowed} is needed")


def _check_pair(field: str, pair, lowest: float) -> None:
    ok = (isinstance(pair, (tuple, list)) and len(pair) == 2
          and all(isinstance(x, (int, float)) and math.isfinite(x) for x in pair)
          and lowest <= pair[0] <= pair[1])
    if not ok:
        _bad(field, pair, f"a pair (low, high) with {lowest:g} <= low <= high")


class SampledScene(NamedTuple):
    """One random scene: `scene` is the scene file's JSON (its mesh is `mesh_file`, to be
    written next to it), `vertices` (V, 3) and `faces` (F, 3) the mesh in world space."""
    scene: dict[str, Any]
    vertices: np.ndarray
    faces: np.ndarray
    mesh_kind: str


def rng_from_seed(seed) -> np.random.Generator:
    """A NumPy Generator from an int, a `np.random.SeedSequence`, a Generator (used as it is)
    or a `jax.random` key (its key data seeds the Generator)."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, np.random.SeedSequence):
        return np.random.default_rng(seed)
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise DiffphongError(f"seed: {seed} is not allowed; an integer >= 0 is needed")
        return np.random.default_rng(int(seed))
    if isinstance(seed, jax.Array):
        data = jax.random.key_data(seed) if jnp.issubdtype(seed.dtype, jax.dtypes.prng_key) \
            else seed
        return np.random.default_rng(np.asarray(data, dtype=np.uint32).ravel().tolist())
    raise DiffphongError(f"seed: {seed!r} is not allowed; an integer >= 0, a numpy Generator "
                         "or SeedSequence, or a jax.random key is needed")


def mesh_for(kind: str, detail: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The procedural mesh of `kind` (MESH_KINDS) at a detail level (icosphere subdivisions;
    the other kinds are sized to a similar face count), centred on the origin and scaled so
    that its farthest vertex is at distance 1. `seed` shapes the blob."""
    vertices, faces = _raw_mesh(kind, detail, seed)
    return vertices / np.max(np.linalg.norm(vertices, axis=1)), faces


def _raw_mesh(kind: str, detail: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    if kind not in MESH_KINDS:
        raise DiffphongError(f"mesh kind: {kind!r} is not one of {', '.join(MESH_KINDS)}")
    n = 2 ** (detail + 1)  # 4, 8, 16, 32 ... segments
    if kind == "icosphere":
        return meshes.icosphere(detail)
    if kind == "uv_sphere":
        return meshes.uv_sphere(max(2, n), max(3, 2 * n))
    if kind == "blob":
        return meshes.blob(detail, amplitude=0.15, frequency=3, seed=seed)
    if kind == "torus":
        return meshes.torus(1.0, 0.4, max(3, 3 * n), max(3, 3 * n // 2))
    if kind == "cube":
        return meshes.cube(1.6)
    return meshes.plane(2.0, max(1, n // 2))


def _uniform(rng, pair, size=None):
    return rng.uniform(pair[0], pair[1], size)


def _direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])


def _tilted(axis: np.ndarray, max_deg: float, rng) -> np.ndarray:
    """A unit vector at an angle of at most `max_deg` from `axis`, uniform over that cap."""
    cos_max = math.cos(math.radians(max_deg))
    cos_t = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0.0, 2 * math.pi)
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    return cos_t * axis + sin_t * (math.cos(phi) * u + math.sin(phi) * w)


def _colour(rng, pair, grey: bool) -> list[float]:
    return [float(_uniform(rng, pair))] * 3 if grey else [float(x) for x in _uniform(rng, pair, 3)]


def sample_scene(seed, ranges: SceneRanges | None = None, *, width: int = 64, height: int = 48,
                 mesh_kind: str | None = None, mesh_file: str = "mesh.obj",
                 seed_record: Any = None) -> SampledScene:
    """Draws one random scene from `seed` (see `rng_from_seed`) within `ranges`.

    `mesh_kind` fixes the mesh (default: drawn from `ranges.mesh_kinds`). `seed_record` is
    what the scene's ``"synth"`` section records as its seed (default: `seed` itself when
    it is an int); the same seed and ranges always give the same scene.
    """
    ranges = SceneRanges() if ranges is None else ranges
    if not (isinstance(width, int) and isinstance(height, int) and width >= 1 and height >= 1):
        raise DiffphongError(f"image size: {width}x{height} is not allowed; "
                             "positive integers are needed")
    rng = rng_from_seed(seed)
    kind = mesh_kind if mesh_kind is not None else ranges.mesh_kinds[
        int(rng.integers(len(ranges.mesh_kinds)))]
    vertices, faces = mesh_for(kind, ranges.mesh_detail, seed=int(rng.integers(2**31)))

    view_dir = _direction(_uniform(rng, ranges.camera_elevation_deg),
                          _uniform(rng, ranges.camera_azimuth_deg))
    eye = view_dir * _uniform(rng, ranges.camera_distance)
    if kind == "plane":  # a plane faces +z: keep the camera (and the lights) in front of it
        view_dir = np.array([view_dir[0], view_dir[1], abs(view_dir[2]) + 0.5])
        view_dir /= np.linalg.norm(view_dir)
        eye = view_dir * np.linalg.norm(eye)
    lights = []
    for _ in range(int(rng.integers(ranges.lights[0], ranges.lights[1] + 1))):
        position = _tilted(view_dir, ranges.light_spread_deg, rng) * _uniform(
            rng, ranges.light_distance)
        lights.append({"position": [float(x) for x in position],
                       "intensity": _colour(rng, ranges.light_intensity, True)})
    grey = ranges.grey_materials
    material = {"ambient": _colour(rng, ranges.ambient, grey),
                "diffuse": _colour(rng, ranges.diffuse, grey),
                "specular": _colour(rng, ranges.specular, grey),
                "shininess": float(math.exp(_uniform(rng, np.log(ranges.shininess))))}
    k = None if ranges.attenuation_k is None else float(_uniform(rng, ranges.attenuation_k))
    radius = float(np.max(np.linalg.norm(vertices, axis=1)))
    distance = float(np.linalg.norm(eye))
    scene = {
        "image": {"width": width, "height": height, "background": [0.0, 0.0, 0.0]},
        "camera": {"eye": [float(x) for x in eye], "target": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "projection": "perspective",
                   "fov_y_deg": ranges.fov_y_deg,
                   "near": max(1e-3, 0.5 * (distance - radius)), "far": 2.0 * (distance + radius)},
        "ambient_light": _colour(rng, ranges.ambient_light, True),
        "lights": lights,
        "attenuation_k": k,
        "shading": "phong",
        "cull_backfaces": True,
        "raster": {"mode": "hard"},
        "objects": [{"mesh": mesh_file, "material": material}],
        "synth": {"seed": seed if seed_record is None and isinstance(seed, int) else seed_record,
                  "mesh_kind": kind, "mesh_detail": ranges.mesh_detail,
                  "ranges": ranges.to_dict()},
    }
    return SampledScene(scene, vertices, faces, kind)


# ------------------------------------------------------------------ named parameters


def _leaf_getters(scene: Scene, name: str):
    """Functions scene -> leaf for every leaf that the fitting name `name` stands for."""
    if name not in FREE_NAMES:
        raise DiffphongError(f"parameter {name!r} is not one of {', '.join(FREE_NAMES)}")
    if name in ("ambient", "diffuse", "specular", "shininess"):
        return [lambda s, i=i: getattr(s.objects[i].material, name)
                for i in range(len(scene.objects))]
    if name in ("light_position", "light_intensity"):
        field = name.split("_", 1)[1]
        return [lambda s, i=i: getattr(s.lights[i], field) for i in range(len(scene.lights))]
    if name == "attenuation_k":
        if scene.attenuation_k is None:
            raise DiffphongError("attenuation_k: the scene has no attenuation (null); "
                                 "it cannot be read or perturbed")
        return [lambda s: s.attenuation_k]
    return [lambda s: s.ambient_light]


def _plain(x):
    from diffphong import Texture

    if isinstance(x, Texture):  # a texture's truth is its file (written beside the scene)
        return {"texture": os.path.basename(x.path)}
    value = np.asarray(x, dtype=np.float64)
    return float(value) if value.ndim == 0 else [float(v) for v in value]


def parameter_values(scene: Scene, names) -> dict[str, Any]:
    """The values of the named parameters, shaped as the fitter reports them: a triple or a
    number where one object / light has the parameter, a list of those where several do."""
    out = {}
    for name in names:
        values = [_plain(get(scene)) for get in _leaf_getters(scene, name)]
        out[name] = values[0] if len(values) == 1 else values
    return out


def perturb_scene(scene: Scene, names, rng, low: float = 0.3, high: float = 0.5) -> Scene:
    """`scene` with every named parameter moved by a relative amount in [low, high].

    Positive quantities (reflectances, shininess, k, intensities, ambient light) are scaled
    per element by 1 + r or 1 / (1 + r) (the sign drawn at random), so they stay positive.
    A light position moves by r |p| in a random direction. `rng` is as for `rng_from_seed`.
    """
    if not 0.0 <= low <= high:
        raise DiffphongError(f"perturbation: [{low}, {high}] is not allowed; "
                             "0 <= low <= high is needed")
    from diffphong import Texture

    rng = rng_from_seed(rng)
    for name in names:
        for get in _leaf_getters(scene, name):
            if isinstance(get(scene), Texture):  # a uniform start: the mean, perturbed
                texels = get(scene).texels
                mean = np.mean(np.asarray(texels, np.float64), axis=(0, 1))
                r = rng.uniform(low, high, mean.shape)
                mean = np.where(rng.random(mean.shape) < 0.5, mean * (1 + r), mean / (1 + r))
                new = np.broadcast_to(mean, texels.shape)
                scene = eqx.tree_at(lambda s: get(s).texels, scene,
                                    jnp.asarray(new, dtype=texels.dtype))
                continue
            value = np.asarray(get(scene), dtype=np.float64)
            r = rng.uniform(low, high, value.shape)
            if name == "light_position":
                direction = rng.normal(size=3)
                direction /= np.linalg.norm(direction)
                new = value + rng.uniform(low, high) * np.linalg.norm(value) * direction
            else:
                new = np.where(rng.random(value.shape) < 0.5, value * (1 + r), value / (1 + r))
            old = get(scene)
            scene = eqx.tree_at(get, scene, jnp.asarray(new, dtype=old.dtype))
    return scene
