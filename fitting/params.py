"""Which scene leaves are free, and the unconstrained vector the solver works in.

A *unit* is one free leaf of the scene pytree: `objects[1].diffuse` (a triple),
`attenuation_k` (a number), `lights[0].position` (a triple), ... The user names groups of
units: `diffuse` means the diffuse coefficient of every object, `light_position` the position
of every light; `objects[1].diffuse` or `lights[0].position` name one. When several scenes are
fitted together (views, lighting setups of one object), a unit with the same key is one
parameter shared by all of them; its start is taken from the first scene.

The solver sees one flat vector `theta`. Positive quantities (coefficients, shininess, k,
intensities, ambient light, field of view) are stored as their logarithm, so no step can
leave the valid range; positions are stored as they are.

Attenuation: `attenuation_constant`, `attenuation_linear`, `attenuation_quadratic` are the
coefficients of a scene's general `attenuation` section, and `attenuation_k` is the constant
term (SCENE_FORMAT.md, "Fit names"): the shorthand's k, or the general form's constant. A
coefficient of the general form that starts at 0 is refused: its logarithm could never leave
0 (the term is then absent from the model, with no gradient to bring it back).
"""

from __future__ import annotations

import re
from typing import Callable, NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from diffphong import DiffphongError, Scene, caches

MATERIAL_NAMES = ("ambient", "diffuse", "specular", "shininess")
LIGHT_NAMES = {"light_position": "position", "light_intensity": "intensity"}
SCENE_NAMES = ("attenuation_k", "ambient_light")
ATTENUATION_NAMES = ("attenuation_constant", "attenuation_linear", "attenuation_quadratic")
CAMERA_NAMES = ("eye", "target", "fov_y_deg")
GROUP_NAMES = MATERIAL_NAMES + tuple(LIGHT_NAMES) + SCENE_NAMES + ATTENUATION_NAMES
#: coefficients the image is linear in (for fixed exponent, k and lights)
LINEAR_FIELDS = ("ambient", "diffuse", "specular")
#: smallest start value of a positive parameter (its logarithm must be finite)
POSITIVE_FLOOR = 1e-8

_OBJECT = re.compile(r"^objects\[(\d+)\]\.(?:material\.)?(\w+)$")
_LIGHT = re.compile(r"^lights\[(\d+)\]\.(?:light_)?(\w+)$")
_CAMERA = re.compile(r"^camera\.(\w+)$")


class Unit(NamedTuple):
    """One free leaf. `key` is its canonical name (e.g. "objects[0].diffuse"), `group` the
    name the user gave (e.g. "diffuse"), `offset`/`size` its slice of theta, `log` whether
    theta holds its logarithm, `field` the kind of quantity ("diffuse", "position", ...)."""
    key: str
    group: str
    kind: str        # "object", "light", "scene", "attenuation" or "camera"
    index: int       # object or light index (-1 for scene and camera leaves)
    field: str
    shape: tuple
    offset: int
    log: bool

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


class Layout(NamedTuple):
    """The static description of theta: its units in order, and the user's group names."""
    units: tuple[Unit, ...]
    groups: tuple[str, ...]

    @property
    def size(self) -> int:
        return sum(u.size for u in self.units)

    def labels(self) -> list[str]:
        """One label per entry of theta, e.g. "objects[0].diffuse[1]"."""
        out = []
        for u in self.units:
            out += [u.key] if u.shape == () else [f"{u.key}[{i}]" for i in range(u.size)]
        return out


def accessor(unit: Unit) -> Callable[[Scene], object]:
    if unit.kind == "object":
        return lambda s: getattr(s.objects[unit.index].material, unit.field)
    if unit.kind == "light":
        return lambda s: getattr(s.lights[unit.index], unit.field)
    if unit.kind == "camera":
        return lambda s: getattr(s.camera, unit.field)
    if unit.kind == "attenuation":  # field "attenuation_linear" is Attenuation.linear
        return lambda s: getattr(s.attenuation, unit.field[len("attenuation_"):])
    return lambda s: getattr(s, unit.field)


def _attenuation_units(name: str, scene: Scene) -> list[tuple[str, int, str]]:
    """The leaf that an attenuation name means: the shorthand's k or a coefficient of the
    general form (SCENE_FORMAT.md: attenuation_k is the constant term)."""
    constant = name in ("attenuation_k", "attenuation_constant")
    if scene.attenuation is not None:
        return [("attenuation", -1, "attenuation_constant" if constant else name)]
    if scene.attenuation_k is None:
        raise DiffphongError(f"free parameters: {name}: the scene has no attenuation "
                             "(attenuation_k is null and there is no attenuation section); give "
                             "attenuation_k a number, or write \"attenuation\": {\"constant\": c, "
                             "\"linear\": l, \"quadratic\": q} with a positive start value for it")
    if constant:
        return [("scene", -1, "attenuation_k")]
    raise DiffphongError(f"free parameters: {name}: the scene's attenuation_k is shorthand for "
                         "{\"constant\": k, \"linear\": 1}, whose linear term is fixed at 1 and "
                         "which has no quadratic term; to fit it, write the general form "
                         "\"attenuation\": {\"constant\": k, \"linear\": 1, \"quadratic\": q} "
                         "with a positive start value for it, instead of attenuation_k")


def _split(free) -> list[str]:
    names = free.split(",") if isinstance(free, str) else list(free)
    names = [n.strip() for n in names if isinstance(n, str) and n.strip()]
    if not isinstance(free, str) and any(not isinstance(n, str) for n in free):
        raise DiffphongError(f"free parameters: expected names (strings), got {free!r}")
    if not names:
        raise DiffphongError("free parameters: nothing is free; name at least one of "
                             + ", ".join(GROUP_NAMES))
    return names


def _units_of(name: str, scene: Scene) -> list[tuple[str, int, str]]:
    """(kind, index, field) of each leaf that `name` means in `scene`."""
    n_obj, n_light = len(scene.objects), len(scene.lights)
    if name in MATERIAL_NAMES:
        return [("object", i, name) for i in range(n_obj)]
    if name in LIGHT_NAMES:
        if n_light == 0:
            raise DiffphongError(f"free parameters: {name}: the scene has no lights")
        return [("light", i, LIGHT_NAMES[name]) for i in range(n_light)]
    if name == "attenuation_k" or name in ATTENUATION_NAMES:
        return _attenuation_units(name, scene)
    if name in SCENE_NAMES:
        return [("scene", -1, name)]
    m = _OBJECT.match(name)
    if m:
        i, field = int(m.group(1)), m.group(2)
        if field not in MATERIAL_NAMES:
            raise DiffphongError(f"free parameters: {name}: {field!r} is not one of "
                                 + ", ".join(MATERIAL_NAMES))
        if i >= n_obj:
            raise DiffphongError(f"free parameters: {name}: the scene has {n_obj} object(s)")
        return [("object", i, field)]
    m = _LIGHT.match(name)
    if m:
        i, field = int(m.group(1)), m.group(2)
        if field not in ("position", "intensity"):
            raise DiffphongError(f"free parameters: {name}: {field!r} is not position or intensity")
        if i >= n_light:
            raise DiffphongError(f"free parameters: {name}: the scene has {n_light} light(s)")
        return [("light", i, field)]
    m = _CAMERA.match(name)
    if m:
        if m.group(1) not in CAMERA_NAMES:
            raise DiffphongError(f"free parameters: {name}: the camera's free fields are "
                                 + ", ".join("camera." + c for c in CAMERA_NAMES))
        if scene.raster.mode != "soft":
            raise DiffphongError(f"free parameters: {name}: the camera can only be fitted in "
                                 "soft raster mode (raster.mode \"soft\"); hard mode has no "
                                 "gradient at silhouettes")
        return [("camera", -1, m.group(1))]
    raise DiffphongError(f"free parameters: unknown name {name!r}; allowed: "
                         + ", ".join(GROUP_NAMES)
                         + ", objects[I].<ambient|diffuse|specular|shininess>, "
                           "lights[I].<position|intensity>, camera.<eye|target|fov_y_deg>")


def _key(kind: str, index: int, field: str) -> str:
    if kind == "object":
        return f"objects[{index}].{field}"
    if kind == "light":
        return f"lights[{index}].{field}"
    return f"camera.{field}" if kind == "camera" else field


def make_layout(free: str | Sequence[str], scenes: Sequence[Scene]) -> Layout:
    """Parses the free names against every scene (raising DiffphongError on an unknown name,
    an index out of range, k that is null, nothing free) and lays out theta."""
    names = _split(free)
    units, seen, offset = [], set(), 0
    for name in dict.fromkeys(names):
        per_scene = [_units_of(name, s) for s in scenes]
        if any(p != per_scene[0] for p in per_scene[1:]):
            raise DiffphongError(f"free parameters: {name} means different leaves in the given "
                                 "scenes (they differ in their numbers of objects or lights); "
                                 "name them one by one, e.g. objects[0].diffuse")
        for kind, index, field in per_scene[0]:
            key = _key(kind, index, field)
            if key in seen:
                raise DiffphongError(f"free parameters: {key} is named twice (via {name})")
            seen.add(key)
            leaf = np.asarray(accessor(Unit(key, name, kind, index, field, (), 0, False))(scenes[0]))
            if kind == "attenuation" and not np.all(leaf > 0):
                raise DiffphongError(
                    f"free parameters: {name}: {key} starts at {float(leaf):g} in the scene; it "
                    "is fitted as its logarithm (it must stay > 0), which cannot leave 0: give it "
                    "a positive start value in the scene's attenuation section (e.g. 0.01), or "
                    "leave it out of the free names to keep the term absent")
            unit = Unit(key, name, kind, index, field, tuple(leaf.shape), offset,
                        field not in ("position", "eye", "target"))
            units.append(unit)
            offset += unit.size
    return Layout(tuple(units), tuple(dict.fromkeys(names)))


def _xp(*arrays):
    """jax.numpy while tracing, NumPy for concrete values: the host-side calls (starts,
    reports) then run no eager JAX operation (each compiles on first use, and costs a
    dispatch)."""
    return jnp if any(isinstance(a, jax.core.Tracer) for a in arrays) else np


def to_theta(layout: Layout, scene: Scene):
    """The unconstrained vector holding `scene`'s values of the free leaves."""
    leaves = [accessor(u)(scene) for u in layout.units]
    xp = _xp(*leaves)
    parts = []
    for u, leaf in zip(layout.units, leaves):
        x = xp.ravel(xp.asarray(leaf))
        parts.append(xp.log(xp.maximum(x, POSITIVE_FLOOR)) if u.log else x)
    return xp.concatenate(parts)


def _log_mask(layout: Layout) -> np.ndarray:
    return np.concatenate([np.full(u.size, u.log) for u in layout.units] + [np.zeros(0, bool)])


def constrained(layout: Layout, theta):
    """theta mapped to the parameters' own values (exp of the log-stored ones)."""
    xp, log_mask = _xp(theta), _log_mask(layout)
    theta = xp.asarray(theta)
    return xp.where(log_mask, xp.exp(xp.where(log_mask, theta, 0.0)), theta)


def unconstrained(layout: Layout, x):
    xp, log_mask = _xp(x), _log_mask(layout)
    x = xp.asarray(x)
    return xp.where(log_mask, xp.log(xp.maximum(xp.where(log_mask, x, 1.0), POSITIVE_FLOOR)), x)


def dx_dtheta(layout: Layout, theta):
    """Derivative of each constrained value with respect to its theta entry (the delta method)."""
    xp = _xp(theta)
    return xp.where(_log_mask(layout), constrained(layout, theta), 1.0)


def apply(layout: Layout, theta, scene: Scene) -> Scene:
    """`scene` with its free leaves set from theta (differentiable in theta)."""
    x = constrained(layout, theta)
    traced = _xp(x) is jnp
    values = []
    for u in layout.units:
        leaf = accessor(u)(scene)
        v = x[u.offset:u.offset + u.size].reshape(u.shape).astype(leaf.dtype)
        values.append(v if traced else jnp.asarray(v))
    accessors = [accessor(u) for u in layout.units]
    return eqx.tree_at(lambda s: [a(s) for a in accessors], scene, values)


class _Marker:
    """A placeholder leaf (finds where a layout's units sit in a scene's flat leaves)."""
    def __init__(self, index: int):
        self.index = index


def applier(layout: Layout, scene: Scene):
    """`apply` for many concrete scenes of `scene`'s structure at once (`fitting.fit_batch`'s
    results), as a leaf substitution: the positions of the units among the flat leaves are
    found once per (layout, structure) and kept in `caches.LEAF_SLOTS`, and each unit's
    values cross to the device in one transfer for the whole batch. A scene of another
    structure or dtype falls back to `apply`."""
    treedef = jax.tree_util.tree_structure(scene)
    key = (layout, treedef)
    if key not in caches.LEAF_SLOTS:
        marked = eqx.tree_at(lambda s: [accessor(u)(s) for u in layout.units], scene,
                             [_Marker(k) for k in range(len(layout.units))])
        leaves = jax.tree_util.tree_leaves(marked, is_leaf=lambda x: isinstance(x, _Marker))
        caches.LEAF_SLOTS[key] = [(j, leaf.index) for j, leaf in enumerate(leaves) if isinstance(leaf, _Marker)]
    slots = caches.LEAF_SLOTS[key]

    def put(thetas: np.ndarray, xs: np.ndarray, scenes: Sequence[Scene]) -> list[Scene]:
        """The scenes with their free leaves set from the rows of thetas (xs: their
        constrained values)."""
        flat = [jax.tree_util.tree_flatten(s) for s in scenes]
        same = [own == treedef for _, own in flat]
        # one transfer per unit for the whole batch, split into rows by one operation
        columns = {}
        for j, k in slots:
            u = layout.units[k]
            dtype = np.asarray(flat[0][0][j]).dtype
            block = xs[:, u.offset:u.offset + u.size].reshape((len(scenes),) + u.shape)
            columns[j] = list(jax.device_put(block.astype(dtype)))
        out = []
        for i, (theta, s, (leaves, _)) in enumerate(zip(thetas, scenes, flat)):
            if not same[i] or any(np.asarray(leaves[j]).dtype != columns[j][i].dtype
                                  for j, _ in slots):
                out.append(apply(layout, theta, s))
                continue
            for j, _ in slots:
                leaves[j] = columns[j][i]
            out.append(jax.tree_util.tree_unflatten(treedef, leaves))
        return out
    return put


def grouped(layout: Layout, flat) -> dict[str, object]:
    """Per user name: the unit's slice of `flat` shaped like its parameter, or a list of those
    where the name covers several objects or lights (`diffuse` with two objects)."""
    flat = np.asarray(flat)
    out: dict[str, list] = {g: [] for g in layout.groups}
    for u in layout.units:
        out[u.group].append(flat[u.offset:u.offset + u.size].reshape(u.shape))
    return {g: (v[0] if len(v) == 1 else v) for g, v in out.items()}
