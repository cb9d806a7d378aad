"""What the binning stage of a concrete scene will need, counted on the host before tracing.

The rasterizer's capacities (candidate pairs, candidates per tile) are static shapes. A guess
that is too small costs a second compilation (the overflow retry), one that is too large
costs time in every frame (the sort and the prefix sums cost what the capacity is). So the
first call of a structure counts, in NumPy float64, the (tile, piece) pairs and the busiest
tile exactly as `raster._bin_pairs` will form them, with the pieces `clip.clip_faces` makes
where a face crosses the near or far plane, and sizes the capacities from that count
(`counted_capacities`, with the headroom of `raster.capacities_for`). Rounding differences
from the traced float32 values are covered by that headroom and, failing it, by the retry.

Frames: "view" is x along r, y along u and depth along the camera's forward axis.
"""

from __future__ import annotations

import math

import numpy as np

from .clip import clip_faces
from .raster import COVERAGE_LOGIT, MIN_AREA, Capacities, RasterStats, capacities_for, tile_for
from .scene import Scene

__all__ = ["binning_needs", "counted_capacities", "crossing_faces", "host_views"]


def host_views(scene: Scene):
    """Per object, its faces' corners in view space (F, 3, 3): x, y and depth along the
    camera's forward axis, in NumPy float64 from a concrete scene (camera.world_to_view on
    the host, for the decisions taken before tracing)."""
    cam = scene.camera
    eye, target, up = (np.asarray(x, np.float64) for x in (cam.eye, cam.target, cam.up))
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    u = np.cross(r, f)
    for obj in scene.objects:
        d = np.asarray(obj.mesh.vertices, np.float64) - eye
        yield np.stack([d @ r, d @ u, d @ f], -1)[np.asarray(obj.mesh.faces)]


def crossing_faces(views, near: float, far: float) -> int:
    """How many faces of the views (`host_views`) cross the near or far plane, or come within
    float32 rounding of the traced depths of crossing one."""
    slack = 1e-5 * max(1.0, abs(far))
    crossing = 0
    for view in views:
        d = view[..., 2]
        lo, hi = d.min(1), d.max(1)
        outside = (hi < near - slack) | (lo > far + slack)
        inside = (lo >= near + slack) & (hi <= far - slack)
        crossing += int(np.sum(~inside & ~outside))
    return crossing


def crosses_near_or_far(scene: Scene) -> bool:
    """Whether any face of the (concrete) scene crosses the near or far plane (NumPy, before
    tracing: a scene that needs no clipping compiles without it)."""
    return crossing_faces(host_views(scene), float(scene.camera.near), float(scene.camera.far)) > 0


def real_faces(scene: Scene) -> int:
    """Faces of a concrete scene that are not padding (`sizes`: indices (0, 0, 0))."""
    return sum(int(np.any(np.asarray(o.mesh.faces) != 0, axis=-1).sum()) for o in scene.objects)


def counted_capacities(scene: Scene, whole_class: bool = True,
                       needs: RasterStats | None = None) -> Capacities:
    """The binning capacities of a concrete scene, counted on the host (`binning_needs`,
    with `capacities_for`'s headroom; clipping on if a face crosses the near or far plane).
    With `whole_class`, the counts are first scaled by the faces of the scene's size
    classes over its real faces (`sizes`): the capacities are then sized for a mesh that
    fills its class, so that another mesh of the class (which shares the program) fits
    them. Otherwise from the count alone, not floored by a guess: the sort and the prefix
    sums cost what the capacity is (the 256x256 hard frame, 20,480 faces: 16,384 pairs
    instead of 32,768, 4-7% faster). The one place, with `binning_needs`, where a mode's
    tile is chosen for a scene. `needs`: `binning_needs(scene)`, where the caller has it."""
    from .sizes import MIN_FACES, size_class

    soft = scene.raster.mode == "soft"
    k = scene.raster.faces_per_pixel if soft else 1
    needs = binning_needs(scene) if needs is None else needs
    if whole_class:
        fill = sum(size_class(o.mesh.faces.shape[-2], MIN_FACES) for o in scene.objects)
        scale = fill / max(1, real_faces(scene))
        needs = needs._replace(pairs_needed=int(math.ceil(needs.pairs_needed * scale)),
                               per_tile_needed=int(math.ceil(needs.per_tile_needed * scale)))
    return capacities_for(needs, Capacities(1, 1, tile_for(soft), clip=False), k)


def binning_needs(scene: Scene) -> RasterStats:
    """What the selection pass will need, computed on the host (NumPy, float64) from a
    concrete scene: the (tile, piece) pairs and the busiest tile's count, as
    `raster._bin_pairs` forms them, and the faces that cross the near or far plane. Where a
    face crosses one, the pieces are those that `clip.clip_faces` makes (run here in NumPy),
    as the render will then clip. A first guess that is too small would cost a second
    compilation (the overflow retry: 19 s instead of 9 for a first soft render of a clipped
    floor, 2026-12-17), so the first call of a structure compiles once; rounding differences
    from the traced float32 values are covered by the headroom of `capacities_for` and,
    failing that, by the retry."""
    cam = scene.camera
    soft = scene.raster.mode == "soft"
    width, height, tile = scene.sample_width, scene.sample_height, tile_for(soft)
    ntx, nty = -(-width // tile), -(-height // tile)
    margin_px = (np.sqrt(float(scene.raster.sigma) * COVERAGE_LOGIT) if soft else 0.0) * height / 2
    aspect = width / height
    near, far = float(cam.near), float(cam.far)
    hist = np.zeros((nty + 1, ntx + 1), np.int64)
    pairs = 0
    views = list(host_views(scene))
    crossing = crossing_faces(views, near, far)
    for view in views:
        if crossing:  # the render clips every face: its pieces (an inside face is piece 0)
            pieces = clip_faces(view, near, far, xp=np)
            view, inside = pieces.view, pieces.valid
        else:
            depth = view[..., 2]
            inside = (depth.min(1) >= near) & (depth.max(1) <= far)
        depth = view[..., 2]
        if cam.projection == "perspective":
            scale = 1.0 / (np.where(depth > 0, depth, 1.0) * np.tan(np.deg2rad(float(cam.fov_y_deg)) / 2))
        else:
            scale = 2.0 / float(cam.ortho_height)
        sx, sy = view[..., 0] * scale, view[..., 1] * scale
        area = (sx[:, 1] - sx[:, 0]) * (sy[:, 2] - sy[:, 0]) - (sy[:, 1] - sy[:, 0]) * (sx[:, 2] - sx[:, 0])
        ok = inside & (np.abs(area) > MIN_AREA) & ((area > 0) if scene.cull_backfaces else True)
        col = (sx / aspect + 1.0) * width / 2.0 - 0.5
        row = (1.0 - sy) * height / 2.0 - 0.5
        top = float(max(width, height)) + 1
        c0 = np.maximum(np.ceil(np.clip(col.min(1) - margin_px, -1, top)), 0).astype(np.int64)
        r0 = np.maximum(np.ceil(np.clip(row.min(1) - margin_px, -1, top)), 0).astype(np.int64)
        c1 = np.minimum(np.floor(np.clip(col.max(1) + margin_px, -1, top)), width - 1).astype(np.int64)
        r1 = np.minimum(np.floor(np.clip(row.max(1) + margin_px, -1, top)), height - 1).astype(np.int64)
        drawn = ok & (c0 <= c1) & (r0 <= r1)
        tx0, tx1, ty0, ty1 = (x[drawn] // tile for x in (c0, c1, r0, r1))
        pairs += int(np.sum((tx1 - tx0 + 1) * (ty1 - ty0 + 1)))
        for ty, tx, sign in ((ty0, tx0, 1), (ty0, tx1 + 1, -1), (ty1 + 1, tx0, -1),
                             (ty1 + 1, tx1 + 1, 1)):  # rectangles as a 2-D difference array
            np.add.at(hist, (ty, tx), sign)
    per_tile = int(np.cumsum(np.cumsum(hist, 0), 1)[:nty, :ntx].max(initial=0))
    return RasterStats(pairs_needed=pairs, per_tile_needed=per_tile, crossing=crossing)
