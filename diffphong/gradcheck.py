"""Autodiff against central finite differences, per parameter and element, in float64.

`gradcheck(scene)` is the check that users of a differentiable renderer run when a fit
misbehaves: for every floating-point leaf of the Scene (or the ones named in `params`) it
compares `jax.grad` (reverse mode) and `jax.jvp` (forward mode) of a scalar loss of the image
with a central finite difference, and reports a table.

Discontinuities. A hard-mode image jumps where a pixel centre crosses an edge (and a soft image
where a face enters or leaves a pixel's candidate list). A finite difference across such a jump
measures the jump, not the derivative, so for every perturbation that can move geometry
(camera, vertices, sigma) the pixels whose selected faces change between `x - h` and `x + h`
are masked: the loss is evaluated on `where(mask, image(x), image(x0))`, both by autodiff and by
the finite difference, and the table says how many pixels were masked.

Precision. The check runs in float64 and refuses to run without it (`jax_enable_x64`):
enabling it here would change the precision of the caller's whole program behind its back.
Turn it on before creating arrays, e.g. `jax.config.update("jax_enable_x64", True)`; a scene
loaded earlier in float32 is cast to float64 (its values keep their float32 rounding).
The command line `diffphong gradcheck` enables float64 itself before loading the scene.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import DiffphongError
from .render import rasterize, render
from .scene import Scene
from .textures import Texture, VertexColors

#: leaves whose perturbation can change which faces a pixel selects (these get masks)
_GEOMETRIC = re.compile(r"^(camera\.|objects\[\d+\]\.mesh\.vertices$|raster\.sigma$)")


class PixelWeights(eqx.Module):
    """The default loss: sum(weights * image), a fixed random weighting (sums to about 1/2)."""
    weights: Float[Array, "H W 3"]

    def __call__(self, image: Array) -> Array:
        return jnp.sum(self.weights * image)


def default_loss(scene: Scene, seed: int = 0) -> PixelWeights:
    """Uniform [0, 1) weights per pixel and channel, seeded, divided by the number of values."""
    shape = (scene.height, scene.width, 3)
    w = jax.random.uniform(jax.random.key(seed), shape, dtype=jnp.float64)
    return PixelWeights(w / w.size)


@dataclass(frozen=True)
class Parameter:
    """A floating-point leaf of a Scene: its dotted name and how to reach it."""
    name: str
    get: Callable[[Scene], Array]


@dataclass(frozen=True)
class GradcheckRow:
    parameter: str
    element: tuple[int, ...]
    reverse: float | None  # jax.grad
    forward: float | None  # jax.jvp
    finite_difference: float
    abs_error: float
    rel_error: float
    masked_pixels: int
    ok: bool


@dataclass(frozen=True)
class GradcheckReport:
    rows: tuple[GradcheckRow, ...]
    eps: float
    rtol: float
    atol: float
    mode: str
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.rows)

    @property
    def failures(self) -> tuple[GradcheckRow, ...]:
        return tuple(r for r in self.rows if not r.ok)

    def table(self) -> str:
        head = ("parameter", "element", "autodiff (grad)", "autodiff (jvp)", "finite diff",
                "abs error", "rel error", "masked px", "ok")
        num = lambda x: "-" if x is None else f"{x: .9e}"
        body = [(r.parameter, ",".join(map(str, r.element)) or "-", num(r.reverse), num(r.forward),
                 num(r.finite_difference), f"{r.abs_error:.2e}", f"{r.rel_error:.2e}",
                 str(r.masked_pixels), "ok" if r.ok else "FAIL") for r in self.rows]
        widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
                  for i, h in enumerate(head)]
        line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()
        out = [line(head), line(["-" * w for w in widths])] + [line(b) for b in body]
        bad = len(self.failures)
        out.append(f"{len(self.rows) - bad} of {len(self.rows)} checks ok "
                   f"(eps {self.eps:g} relative, ok when abs error <= {self.atol:g} + "
                   f"{self.rtol:g} * max(|autodiff|, |fd|))")
        out.extend(self.notes)
        return "\n".join(out)

    def __str__(self) -> str:
        return self.table()


# ----------------------------------------------------------------------------- parameters


def scene_parameters(scene: Scene, *, all_leaves: bool = False) -> list[Parameter]:
    """The floating-point leaves of `scene` by name. Unless `all_leaves`, leaves the image
    cannot depend on are left out (fov in orthographic, ortho_height in perspective, sigma,
    gamma and the shadows' width in hard mode, the shadows' bias)."""
    persp = scene.camera.projection == "perspective"
    soft = scene.raster.mode == "soft"
    out = [Parameter("background", lambda s: s.background),
           Parameter("ambient_light", lambda s: s.ambient_light)]
    if scene.attenuation_k is not None:
        out.append(Parameter("attenuation_k", lambda s: s.attenuation_k))
    if scene.attenuation is not None:
        for name in ("constant", "linear", "quadratic"):
            out.append(Parameter(f"attenuation.{name}",
                                 lambda s, n=name: getattr(s.attenuation, n)))
    for name in ("eye", "target", "up", "fov_y_deg", "ortho_height", "near", "far"):
        if all_leaves or not ((name == "fov_y_deg" and not persp) or (name == "ortho_height" and persp)):
            out.append(Parameter(f"camera.{name}", lambda s, n=name: getattr(s.camera, n)))
    if all_leaves or soft:
        out += [Parameter("raster.sigma", lambda s: s.raster.sigma),
                Parameter("raster.gamma", lambda s: s.raster.gamma)]
    if scene.shadows is not None:  # the bias moves the image in jumps only (where a shadow
        # ray's window starts or ends at a triangle): no derivative to check
        if all_leaves:
            out.append(Parameter("shadows.bias", lambda s: s.shadows.bias))
        if all_leaves or soft:
            out.append(Parameter("shadows.width", lambda s: s.shadows.width))
    for i in range(len(scene.lights)):
        for name in ("position", "intensity"):
            out.append(Parameter(f"lights[{i}].{name}", lambda s, i=i, n=name: getattr(s.lights[i], n)))
    for i, obj in enumerate(scene.objects):
        for name in ("ambient", "diffuse", "specular", "shininess"):
            value = getattr(obj.material, name)
            if isinstance(value, VertexColors):  # the mesh's colours, below
                continue
            if isinstance(value, Texture):  # its texels (large: sampled like vertices)
                out.append(Parameter(f"objects[{i}].material.{name}.texels",
                                     lambda s, i=i, n=name: getattr(s.objects[i].material,
                                                                    n).texels))
                continue
            out.append(Parameter(f"objects[{i}].material.{name}",
                                 lambda s, i=i, n=name: getattr(s.objects[i].material, n)))
        if obj.mesh.colors is not None:
            out.append(Parameter(f"objects[{i}].mesh.colors", lambda s, i=i: s.objects[i].mesh.colors))
        out.append(Parameter(f"objects[{i}].mesh.vertices", lambda s, i=i: s.objects[i].mesh.vertices))
        if obj.mesh.normals is not None:
            out.append(Parameter(f"objects[{i}].mesh.normals", lambda s, i=i: s.objects[i].mesh.normals))
    return out


#: names of the fitter (SCENE_FORMAT.md) that are not a component of a leaf's name
_ALIASES = {"light_position": "position", "light_intensity": "intensity", "vertices": "vertices",
            "attenuation_constant": "attenuation.constant",
            "attenuation_linear": "attenuation.linear",
            "attenuation_quadratic": "attenuation.quadratic"}


def _matches(name: str, full: str) -> bool:
    parts = full.split(".")
    stripped = [re.sub(r"\[\d+\]$", "", p) for p in parts]
    name = _ALIASES.get(name, name)
    if name in ("position", "intensity") and not full.startswith("lights["):
        return False
    return name == full or full.startswith(name + ".") or name in parts or name in stripped


def select_parameters(scene: Scene, names: Sequence[str] | None) -> list[Parameter]:
    """Parameters named by `names`: full names (`objects[0].material.diffuse`), a last part
    (`diffuse`, `eye`, `vertices`), a group (`camera`, `lights[1]`) or the fitter's names
    (`light_position`, `light_intensity`). None: every leaf the image depends on."""
    if names is None:
        return scene_parameters(scene)
    every = scene_parameters(scene, all_leaves=True)
    chosen, seen = [], set()
    for name in names:
        hits = [p for p in every if _matches(name.strip(), p.name)]
        if not hits:
            raise DiffphongError(f"gradcheck: unknown parameter {name!r}; the scene has "
                                 + ", ".join(p.name for p in every))
        for p in hits:
            if p.name not in seen:
                seen.add(p.name)
                chosen.append(p)
    return chosen


# ----------------------------------------------------------------------------- autodiff


def _masked_objective(scene: Scene, mask: Array, image0: Array, loss) -> Array:
    image = jnp.where(mask[..., None], render(scene), jax.lax.stop_gradient(image0))
    return loss(image)


@eqx.filter_jit
def _grad(scene: Scene, mask: Array, image0: Array, loss) -> Scene:
    # allow_int: the face indices are integer leaves; they get no gradient (float0)
    return jax.grad(_masked_objective, allow_int=True)(scene, mask, image0, loss)


@eqx.filter_jit
def _jvp(scene: Scene, tangent: Scene, mask: Array, image0: Array, loss) -> Array:
    return jax.jvp(lambda s: _masked_objective(s, mask, image0, loss), (scene,), (tangent,))[1]


def _selection(scene: Scene) -> np.ndarray:
    """Per pixel, the sorted face ids of the selected candidates (-1 for none): (H, W, K), or
    with supersampling n, those of the pixel's n x n samples one after the other:
    (H, W, n n K), so that a pixel is masked where any of its samples changes."""
    frags = rasterize(scene)
    ids = np.sort(np.where(np.asarray(frags.valid), np.asarray(frags.face), -1), axis=-1)
    n, k = scene.raster.supersampling, ids.shape[-1]
    return ids.reshape(scene.height, n, scene.width, n, k).transpose(0, 2, 1, 3, 4).reshape(
        scene.height, scene.width, n * n * k)


def _zero_tangent(x):
    """A zero tangent for a leaf: float0 for an integer leaf (face indices), as JAX wants."""
    if eqx.is_inexact_array(x):
        return jnp.zeros_like(x)
    return np.zeros(np.shape(x), jax.dtypes.float0)


def _to_float64(scene: Scene) -> Scene:
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float64) if eqx.is_inexact_array(x) else x, scene)


def _elements(param: Parameter, scene: Scene, grad: Scene | None, max_elements: int,
              rng: np.random.Generator) -> list[tuple[int, ...]]:
    shape = np.shape(param.get(scene))
    every = list(np.ndindex(*shape)) if shape else [()]
    if len(every) <= max_elements:
        return every
    # large leaves (vertices): the elements with the largest gradients, and random others
    if grad is not None:
        g = np.abs(np.asarray(param.get(grad))).reshape(-1)
        order = [int(i) for i in np.argsort(-g, kind="stable")]
    else:
        order = list(range(len(every)))
    top = order[: max_elements - max_elements // 2]
    rest = [i for i in range(len(every)) if i not in set(top)]
    picks = top + [int(i) for i in rng.choice(rest, max_elements - len(top), replace=False)]
    return [every[i] for i in sorted(picks)]


def gradcheck(scene: Scene, *, loss: Callable[[Array], Array] | None = None,
              params: Sequence[str] | None = None, eps: float = 1e-6, mode: str = "both",
              rtol: float = 1e-4, atol: float = 1e-7, max_elements: int = 6,
              seed: int = 0) -> GradcheckReport:
    """Compares autodiff of `loss(render(scene))` with central finite differences.

    loss: scalar function of the (H, W, 3) image; default a seeded random weighting of the
        pixels (`default_loss`). A plain function is a static argument of the compiled
        gradient (keep one function object to avoid recompiling); an `eqx.Module` with array
        leaves is traced.
    params: names as in `select_parameters`; default every leaf the image depends on.
    eps: relative step; element x is perturbed by h = eps * max(1, |x|).
    mode: "both" (jax.grad and jax.jvp), "reverse" (jax.grad) or "forward" (jax.jvp).
    rtol, atol: an element is ok when |autodiff - fd| <= atol + rtol * max(|autodiff|, |fd|)
        for each autodiff mode computed.
    max_elements: larger leaves (vertices, normals) are checked on this many elements: half
        with the largest gradients, half drawn at random (seeded).
    """
    if not jax.config.read("jax_enable_x64"):
        raise DiffphongError("gradcheck runs in float64: call "
                             "jax.config.update('jax_enable_x64', True) first (the command line "
                             "`diffphong gradcheck` does this itself)")
    if mode not in ("both", "reverse", "forward"):
        raise DiffphongError(f"gradcheck: mode {mode!r} is not one of both, reverse, forward")
    if not (eps > 0 and math.isfinite(eps)):
        raise DiffphongError(f"gradcheck: eps {eps!r} must be a positive number")
    if max_elements < 1:
        raise DiffphongError(f"gradcheck: max_elements {max_elements!r} must be at least 1")
    scene = _to_float64(scene)
    loss = default_loss(scene, seed) if loss is None else loss
    chosen = select_parameters(scene, params)
    image0 = render(scene)  # concrete first: sizes the binning capacities for the traced calls
    full = jnp.ones((scene.height, scene.width), bool)
    grad = _grad(scene, full, image0, loss) if mode != "forward" or any(
        np.size(p.get(scene)) > max_elements for p in chosen) else None
    zero = jax.tree_util.tree_map(_zero_tangent, scene)
    select0 = None
    rng = np.random.default_rng(seed)
    value = lambda img, mask: float(loss(jnp.where(mask[..., None], img, image0)))
    rows = []
    for param in chosen:
        leaf = param.get(scene)
        geometric = bool(_GEOMETRIC.match(param.name))
        if geometric and select0 is None:
            select0 = _selection(scene)
        for idx in _elements(param, scene, grad, max_elements, rng):
            x = float(leaf[idx])
            h = eps * max(1.0, abs(x))
            plus = eqx.tree_at(param.get, scene, leaf.at[idx].add(h))
            minus = eqx.tree_at(param.get, scene, leaf.at[idx].add(-h))
            mask, masked = full, 0
            if geometric:
                same = np.all((_selection(plus) == select0) & (_selection(minus) == select0), -1)
                masked = int(same.size - same.sum())
                mask = jnp.asarray(same)
            fd = (value(render(plus), mask) - value(render(minus), mask)) / (2 * h)
            rev = fwd = None
            if mode != "forward":
                g = grad if masked == 0 else _grad(scene, mask, image0, loss)
                rev = float(param.get(g)[idx])
            if mode != "reverse":
                tangent = eqx.tree_at(param.get, zero, jnp.zeros_like(leaf).at[idx].set(1.0))
                fwd = float(_jvp(scene, tangent, mask, image0, loss))
            rows.append(_row(param.name, idx, rev, fwd, fd, masked, rtol, atol))
    notes = ("masked px: pixels whose selected faces change between x - h and x + h (an edge "
             "crosses the pixel centre); they are held at their unperturbed value in both the "
             "finite difference and autodiff",)
    return GradcheckReport(rows=tuple(rows), eps=eps, rtol=rtol, atol=atol, mode=mode, notes=notes)


def _row(name, idx, rev, fwd, fd, masked, rtol, atol) -> GradcheckRow:
    ads = [a for a in (rev, fwd) if a is not None]
    abs_err = max(abs(a - fd) for a in ads)
    scale = max([abs(fd)] + [abs(a) for a in ads])
    rel_err = abs_err / scale if scale > 0 else 0.0
    finite = all(math.isfinite(a) for a in ads) and math.isfinite(fd)
    ok = finite and all(abs(a - fd) <= atol + rtol * max(abs(a), abs(fd)) for a in ads)
    return GradcheckRow(parameter=name, element=tuple(int(i) for i in idx), reverse=rev,
                        forward=fwd, finite_difference=fd, abs_error=abs_err, rel_error=rel_err,
                        masked_pixels=masked, ok=ok)
