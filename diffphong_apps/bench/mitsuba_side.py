"""Side by side with Mitsuba 3 (variant llvm_ad_rgb) on the same mesh and camera, in one run:
its `direct` integrator at 1 spp against our hard forward render, and its `direct_projective`
forward+backward (gradient to the vertex positions) against our soft forward+backward
(gradient to every leaf of the scene, vertices included).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from diffphong.mitsuba import import_mitsuba

from .common import (Table, loss_grad, round_ratios, sphere_mesh, sphere_scene,
                     time_interleaved)

#: calls of each renderer in a row per round: the first after the other renderer, then warm
RUN = 3


def _look_at(mi):
    t = mi.ScalarTransform4f
    try:
        return t().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
    except TypeError:
        return t.look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])


def mitsuba_scene(mi, ply_path: str, side: int, integrator: str, spp: int = 1):
    """The peers' sphere scene in Mitsuba: camera at distance 3, 45 degree fov, one point
    light at (2, 2, 3), a diffuse BSDF of reflectance (0.7, 0.5, 0.3), `spp` samples a pixel."""
    return mi.load_dict({
        "type": "scene", "integrator": {"type": integrator},
        "sensor": {"type": "perspective", "fov": 45.0, "fov_axis": "y",
                   "to_world": _look_at(mi),
                   "film": {"type": "hdrfilm", "width": side, "height": side,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "light": {"type": "point", "position": [2.0, 2.0, 3.0],
                  "intensity": {"type": "rgb", "value": [10.0, 10.0, 10.0]}},
        "mesh": {"type": "ply", "filename": ply_path,
                 "bsdf": {"type": "diffuse",
                          "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}}},
    })


def _mitsuba_calls(mi, dr, ply, side):
    """Mitsuba's forward (`direct`, 1 spp, a new seed each call) and forward+backward
    (`direct_projective`, gradient of the image mean to the vertex positions), as callables."""
    fwd_scene = mitsuba_scene(mi, ply, side, "direct")
    state = {"seed": 0}

    def forward():
        state["seed"] += 1
        img = mi.render(fwd_scene, spp=1, seed=state["seed"])
        return np.array(img)

    bwd_scene = mitsuba_scene(mi, ply, side, "direct_projective")
    params = mi.traverse(bwd_scene)
    key = "mesh.vertex_positions"

    def forward_backward():
        state["seed"] += 1
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(bwd_scene, params, spp=1, seed=state["seed"])
        dr.backward(dr.mean(img))
        grad = dr.grad(params[key])
        out = np.array(grad)
        dr.disable_grad(params[key])
        return out

    return forward, forward_backward


def run(quick: bool) -> list[Table]:
    import jax

    from diffphong.render import render

    table = Table("mitsuba", "Side by side with Mitsuba 3 (llvm_ad_rgb), same mesh and camera",
                  ["faces", "pixels", "ours hard forward ms", "Mitsuba direct 1spp ms",
                   "ratio hard / direct", "hard / direct, rounds 25-75%",
                   "warm: ours hard ms", "warm: Mitsuba direct ms", "warm: ratio hard / direct",
                   "warm: hard / direct, rounds 25-75%",
                   "ours soft K=8 fwd+bwd ms", "Mitsuba direct_projective fwd+bwd ms",
                   "ratio soft / projective", "soft / projective, rounds 25-75%",
                   "warm: ours soft ms", "warm: Mitsuba projective ms",
                   "warm: ratio soft / projective", "warm: soft / projective, rounds 25-75%"])
    try:
        mi, dr = import_mitsuba()
    except RuntimeError as exc:
        table.notes.append(f"not run: {exc}")
        return [table]
    import trimesh

    cases = [(3, 64)] if quick else [(3, 256), (4, 256), (5, 256)]
    repeats = 3 if quick else 15
    spread = lambda q: f"{q[0]:.3g}-{q[2]:.3g}"
    with tempfile.TemporaryDirectory() as folder:
        for sub, side in cases:
            v, f = sphere_mesh(sub)
            ply = os.path.join(folder, f"sphere{sub}.ply")
            trimesh.Trimesh(v, f, process=False).export(ply)
            try:
                m_fwd, m_bwd = _mitsuba_calls(mi, dr, ply, side)
                m_fwd(), m_bwd()  # Mitsuba's kernels compile on the first call
            except Exception as exc:  # noqa: BLE001
                table.notes.append(f"Mitsuba failed on {len(f)} faces: {type(exc).__name__}: {exc}")
                continue
            hard = sphere_scene(sub, side, side)
            soft = sphere_scene(sub, side, side, mode="soft", k=8)
            g = loss_grad(soft)
            t = time_interleaved({"hard": lambda hard=hard: render(hard), "direct": m_fwd,
                                  "soft": lambda g=g, soft=soft: jax.tree_util.tree_leaves(g(soft)),
                                  "projective": m_bwd}, repeats, warmup=2, run=RUN)
            cells = []
            for ours, theirs in (("hard", "direct"), ("soft", "projective")):
                for key, median in (("times", "median"), ("warm_times", "warm_median")):
                    a, b = t[ours][median], t[theirs][median]
                    cells += [1e3 * a, 1e3 * b, a / b, spread(round_ratios(t[ours], t[theirs], key))]
            table.add(len(f), f"{side}x{side}", *cells)
    table.notes.append("targets: hard / direct <= 1.0 and soft / projective <= 2.0 at 256x256, "
                       f"~20k faces; medians of {repeats} rounds after warm-up, the four calls "
                       f"interleaved in one process (each round calls each {RUN} times in a "
                       "row, the order rotating), so that a slow spell of the machine falls "
                       "on both renderers; the plain columns time each run's first call (right "
                       "after the other renderer, with the caches it left), the 'warm' ones "
                       f"the median of the other {RUN - 1} (as in a loop of one renderer); "
                       "'rounds 25-75%': quartiles of the per-round ratios")
    table.notes.append("Mitsuba's gradient is to the vertex positions only; ours is to every "
                       "leaf (vertices, normals none, material, light, camera)")
    return [table, gradient_table(mi, dr, quick)]


def _mse_gradients(mi, dr, ply, side, target):
    """Mitsuba's forward+backward of the mean squared error against `target` (`direct_projective`,
    1 spp, a new seed each call), to the BSDF's reflectance and to the vertex positions. Each
    has a scene of its own: with one shared scene, the vertex gradient's update of the vertex
    parameter made the next reflectance call rebuild the BVH (261.7 ms against 60 ms alone,
    on machine C, 2026-12-18)."""
    state = {"seed": 100}
    reference = mi.TensorXf(np.asarray(target, np.float32))

    def gradient(key):
        scene = mitsuba_scene(mi, ply, side, "direct_projective")
        params = mi.traverse(scene)

        def call():
            state["seed"] += 1
            dr.enable_grad(params[key])
            params.update()
            image = mi.render(scene, params, spp=1, seed=state["seed"])
            dr.backward(dr.mean(dr.square(image - reference)))
            out = np.array(dr.grad(params[key]))
            dr.disable_grad(params[key])
            return out
        return call
    return gradient("mesh.bsdf.reflectance.value"), gradient("mesh.vertex_positions")


def gradient_table(mi, dr, quick: bool) -> Table:
    """The gradient pairs: our hard `jax.grad` of the mean squared error over the whole scene
    against Mitsuba's gradient of it to the reflectance, and our soft forward+backward against
    Mitsuba's to the vertex positions; and our hard gradient against our hard forward."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import trimesh

    from diffphong import render

    table = Table("mitsuba_gradients", "Gradients of the mean squared error, side by side with "
                  "Mitsuba 3 (llvm_ad_rgb, direct_projective, 1 spp)",
                  ["faces", "pixels", "ours hard forward ms", "ours hard grad ms",
                   "hard grad / forward", "Mitsuba grad to reflectance ms",
                   "hard grad / reflectance grad", "ours soft fwd+bwd ms",
                   "Mitsuba grad to vertices ms", "soft / vertex grad"])
    sub, side = (3, 64) if quick else (5, 256)
    repeats = 3 if quick else 15
    with tempfile.TemporaryDirectory() as folder:
        v, f = sphere_mesh(sub)
        ply = os.path.join(folder, f"sphere{sub}.ply")
        trimesh.Trimesh(v, f, process=False).export(ply)
        target = np.array(mi.render(mitsuba_scene(mi, ply, side, "direct", spp=16)))
        try:
            m_refl, m_vert = _mse_gradients(mi, dr, ply, side, target)
            m_refl(), m_vert()  # Mitsuba's kernels compile on the first call
        except Exception as exc:  # noqa: BLE001
            table.notes.append(f"Mitsuba failed: {type(exc).__name__}: {exc}")
            return table
        ours_target = jnp.asarray(target)

        def mse_grad(scene):
            render(scene)  # sizes the capacities outside the transformation
            return eqx.filter_jit(eqx.filter_grad(
                lambda s: jnp.mean((render(s) - ours_target) ** 2)))

        hard = sphere_scene(sub, side, side)
        soft = sphere_scene(sub, side, side, mode="soft", k=8)
        g_hard, g_soft = mse_grad(hard), mse_grad(soft)
        leaves = lambda g, s: jax.tree_util.tree_leaves(g(s))  # noqa: E731
        t = time_interleaved({"hard": lambda: render(hard), "hard_grad": lambda: leaves(g_hard, hard),
                              "reflectance": m_refl, "soft": lambda: leaves(g_soft, soft),
                              "vertices": m_vert}, repeats, warmup=2, run=RUN)
        ms = {name: 1e3 * t[name]["warm_median"] for name in t}
        table.add(len(f), f"{side}x{side}", ms["hard"], ms["hard_grad"],
                  ms["hard_grad"] / ms["hard"], ms["reflectance"],
                  ms["hard_grad"] / ms["reflectance"], ms["soft"], ms["vertices"],
                  ms["soft"] / ms["vertices"])
    table.notes.append("targets (issue 'Meshes are data'): hard grad <= 3x hard forward and "
                       "<= 1.0x Mitsuba's reflectance gradient; soft fwd+bwd <= 1.0x Mitsuba's "
                       f"vertex gradient. Warm medians of {repeats} interleaved rounds; the "
                       "target image is Mitsuba's direct render at 16 spp; ours differentiates "
                       "every leaf of the scene, Mitsuba one parameter")
    return table
