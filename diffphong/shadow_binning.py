"""The light's view of the shadow rays (diffphong/shadows.py): a cube map of GRID x GRID
tiles a face around each point light, every triangle boxed into the tiles it can shadow
(`face_boxes`, `bin_faces`, with the camera's sort-based binning), and the host-side count
of what the binning needs (`host_needs`). The points' side is diffphong/shadow_points.py;
which triangles of closed meshes a light needs, diffphong/closed_meshes.py."""

from __future__ import annotations

import itertools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .closed_meshes import convex_ranges, shadow_faces
from .raster import _sort_pairs


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a):
    sq = _dot(a, a)
    ok = sq > 0
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return tuple(x * inv for x in a)

#: tiles per side of each of the six cube faces around a light: 96 (55,296 tiles, 16 bits)
#: keeps a tile and a triangle of a mesh of up to 65,536 faces in one 32-bit sort key
#: (`_sort_tile_pairs`); finer tiles than 64 halve the ray tests of a 20k-face mesh's shadow
GRID = 96
#: the tiles per side for meshes of up to 32,768 faces (98,304 tiles, 17 bits: the key still
#: fits), whose shadow rays test a quarter fewer triangles than at 96
FINE_GRID = 128
#: the tiles per side of the soft binning of the full margin, whose boxes are wide already:
#: coarser tiles sort fewer pairs, for more tests of the far occluders (the ball on the
#: ground at 256x256, in `light_frame`: 250k pairs at 64, against 169k at 48, for a 4%
#: faster visibility forward+backward)
SOFT_GRID = 64
#: levels of the distance bounds that order each tile's triangles
BOUND_LEVELS = (1 << 15) - 1
#: the frusta of the cube faces are widened by this much (face units), and every box too, so
#: that a direction on a face's border, or rounded across it, finds its triangles
SLACK = 1e-3
#: points tested together in one step of the shadow loop
CHUNK = 4096
#: coverage below which a triangle takes no part in soft visibility (as in soft blending)
COVERAGE_MIN = 1e-4
COVERAGE_LOGIT = math.log(1.0 / COVERAGE_MIN - 1.0)
#: largest soft-shadow width accepted: the binning margin assumes small angles (the chordal
#: margin sqrt(width * logit) stays below 0.1 rad)
MAX_WIDTH = 1e-3
#: the soft pass's kept (point, triangle) pairs, over all points, when nothing has been
#: counted yet: at least DEFAULT_SLOTS, and SLOTS_PER_POINT per fragment of the frame (the
#: ball on the ground needs 1.4 a fragment at 64x64 and 1,282 faces, 3.2 at 256x256 and
#: 20,482), so that a first render compiles once; `render` then keeps the capacity its
#: need calls for where that is at most 3/4 of the guess
DEFAULT_SLOTS = 1 << 14
SLOTS_PER_POINT = 8
#: triangles boxed into more than BIG_TILES tiles (a ground plane under the light) are not
#: binned: up to BIG_SLOTS of the largest are tested by every point instead (any others are
#: binned as usual, so nothing overflows)
BIG_TILES = 512
BIG_SLOTS = 8


#: the soft search's binnings, by the distance from the light of a point's candidates: those
#: at least `fraction` times the point's (all their points are) shade it with a sharpening of
#: at least fraction / (1 - fraction), which narrows the margin by as much, so each level
#: bins with that margin (the first, from 0, the full one) in tiles of its own (finer where
#: the margin is narrow): a receiver's own neighbours, near it, come from the last level,
#: of few triangles a tile
SOFT_FRACTIONS = (0.0, 0.8, 0.95)
#: meshes of up to FEW_FACES (padded) faces take two soft binnings, SOFT_FRACTIONS_FEW in
#: tiles of SOFT_GRID and NEAR_GRID: a third one's sort costs them more than it saves (the
#: ball on the ground's visibility forward+backward, 1,282 faces: 17.2 against 19.9 ms at
#: 64x64, 187 against 189 ms at 256x256; 20,482 faces at 64x64: 99 against 107 ms, but 518
#: against 488 ms at 256x256, where its finer tiles pay)
FEW_FACES = 1 << 13
SOFT_FRACTIONS_FEW = (0.0, 0.9)
NEAR_GRID = 64
#: the share of the wide triangles' capacity that each soft binning has, as divisors; each
#: level's need is reported times its divisor, so that the one capacity fits every level (a
#: narrower margin leaves fewer triangles across cube faces: the ball on the ground at
#: 256x256 in the world's axes, 7,640, 2,244 and 841). The pairs, whose tiles are finer at
#: the nearer levels, are not always fewer there (473,689, 207,888 and 106,363 on that ball,
#: then; 42,800, 92,318 and 244,523 among the large triangles of
#: tests/test_soft_shadow_search.py): the first level has the `pairs` capacity, the nearer
#: ones share their own (`near`)
SOFT_SHARES = (1, 4, 8)


def soft_levels(num_faces: int) -> tuple[tuple[float, float, int], ...]:
    """(fraction, margin scale, grid) of each binning of the soft search, for a (padded)
    mesh of `num_faces` faces."""
    if num_faces <= FEW_FACES:
        fractions, grids = SOFT_FRACTIONS_FEW, (SOFT_GRID, NEAR_GRID)
    else:
        fractions = SOFT_FRACTIONS
        grids = (SOFT_GRID, GRID, FINE_GRID if num_faces <= 1 << 15 else GRID)
    return tuple((f, (1.0 - f) / f if f else 1.0, grid) for f, grid in zip(fractions, grids))


def level_capacities(caps) -> tuple[tuple[int, int], ...]:
    """The (pairs, wide) capacities of each soft binning, from `caps` = (pairs, wide,
    near): the first level's pairs, then the nearer levels' (`near`; 0: `pairs`)."""
    near = caps[2] or caps[0]
    return tuple((caps[0] if i == 0 else near, max(1, caps[1] // w))
                 for i, w in enumerate(SOFT_SHARES))


def grid_for(num_faces: int, soft: bool) -> int:
    """The tiles per cube-face side for the shadow rays of a (padded) mesh of `num_faces`
    faces: finer for hard shadows where the sort key allows; SOFT_GRID for the soft
    binning of the full margin (the soft search's nearer levels: `soft_levels`)."""
    if soft:
        return SOFT_GRID
    return FINE_GRID if num_faces <= 1 << 15 else GRID


def default_bias(vertices: np.ndarray) -> float:
    """1e-4 times the diagonal of the bounding box of all vertices (SCENE_FORMAT.md)."""
    if vertices.size == 0:
        return 0.0
    return 1e-4 * float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


# ----------------------------------------------------------------------------- binning


#: per cube face (+x, -x, +y, -y, +z, -z): which axes are its x, y and z, and z's sign
_FRAME_AXES = np.array([[(a + 1) % 3, (a + 2) % 3, a] for a in (0, 0, 1, 1, 2, 2)], np.int32)
_FRAME_SIGNS = np.array([[1.0, 1.0, 1.0 - 2.0 * (f % 2)] for f in range(6)])


#: the frustum's four planes a x + b y - k z = 0, (a, b), and its four corner rays
#: (+-k, +-k, 1), as (sign x, sign y)
_PLANES = np.array([(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)])
_CORNER_RAYS = np.array([(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)])


def _corner_ray_hits(x, y, z, k, xp):
    """Whether the four corner rays (+-k, +-k, 1) of each face's frustum meet each triangle
    (corners x, y, z: (6, F, 3) in the faces' frames), either side, beyond the light: (6, F, 4)
    (the rays on a last axis: one copy of the test, not four, to compile)."""
    o = [(x[..., i, None], y[..., i, None], z[..., i, None]) for i in range(3)]
    e1 = tuple(o[1][i] - o[0][i] for i in range(3))
    e2 = tuple(o[2][i] - o[0][i] for i in range(3))
    s = tuple(-o[0][i] for i in range(3))
    q = _cross(s, e1)
    rays = xp.asarray(_CORNER_RAYS, x.dtype)
    d = (rays[:, 0] * k, rays[:, 1] * k, 1.0)
    p = _cross(d, e2)
    det = _dot(e1, p)
    ok = det != 0
    inv = 1.0 / xp.where(ok, det, 1.0)
    b1 = _dot(s, p) * inv
    b2 = _dot(d, q) * inv
    t = _dot(e2, q) * inv
    return ok & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)


def soft_pad(u0, u1, v0, v1, margin, k, xp):
    """The padding (face units) of a box [u0, u1] x [v0, v1] of directions within which lie
    the directions at an angle below `margin` from it (soft visibility): a face coordinate
    moves by at most 1 + u^2 + v^2 per radian, and no farther than 4 * margin (which holds
    where that rate stays below 4, as on the frustum widened by 4 * margin), so the rate is
    taken at the box's largest |u|, |v| plus 4 * margin (at most k, the frustum's)."""
    reach = lambda lo, hi: xp.minimum(xp.maximum(xp.abs(lo), xp.abs(hi)) + 4.0 * margin, k)
    rate = 1.0 + reach(u0, u1) ** 2 + reach(v0, v1) ** 2
    return SLACK + margin * xp.minimum(rate * (1.0 + 1e-3), 4.0)


def face_boxes(dirs, margin, xp=jnp, grid=GRID, soft=False):
    """Per cube face (6) and triangle (F): the tile box [tx0, tx1] x [ty0, ty1] of the
    triangle's directions (corners `dirs` (F, 3, 3), light at the origin) widened by `margin`
    (radians; by `soft_pad` where `soft`), and whether it is on that face at all. NumPy (host
    counts) or JAX."""
    k = 1.0 + SLACK + 4.0 * margin
    pad = SLACK + 4.0 * margin
    x, y, z = (xp.stack([sign[i] * dirs[:, :, axes[i]] for axes, sign in
                         zip(_FRAME_AXES.tolist(), _FRAME_SIGNS.tolist())])
               for i in range(3))  # (6, F, 3): each face's frame, per corner
    # the clipped polygon's possible corners: the triangle's corners, its edges' crossings
    # of the frustum's planes a x + b y - k z = 0, and the frustum's corner rays
    xn, yn, zn = (xp.roll(w, -1, axis=-1) for w in (x, y, z))  # each edge's other end
    # the planes on a new axis after the corners' (one copy of the crossings to compile)
    plane = xp.asarray(_PLANES, x.dtype)
    a, b = plane[:, 0], plane[:, 1]
    ex, ey, ez, exn, eyn, ezn = (w[..., None] for w in (x, y, z, xn, yn, zn))
    gi, gj = a * ex + b * ey - k * ez, a * exn + b * eyn - k * ezn  # (6, F, 3, 4)
    cross = (gi * gj <= 0) & (gi != gj)
    t = gi / xp.where(cross, gi - gj, 1.0)
    flat = lambda w: w.reshape(w.shape[:-2] + (w.shape[-2] * w.shape[-1],))  # noqa: E731
    px, py, pz = (xp.concatenate([w, flat(ew + t * (ewn - ew))], -1)
                  for w, ew, ewn in ((x, ex, exn), (y, ey, eyn), (z, ez, ezn)))
    pok = xp.concatenate([xp.ones(x.shape, bool), flat(cross)], -1)  # (6, F, 15)
    tol = k * (1 + 1e-6)
    pok = pok & (pz > 0) & (xp.abs(px) <= tol * pz) & (xp.abs(py) <= tol * pz)
    safe = xp.where(pok, pz, 1.0)
    u, v = xp.clip(px / safe, -k, k), xp.clip(py / safe, -k, k)
    hits = _corner_ray_hits(x, y, z, k, xp)  # (6, F, 4)
    cu = xp.broadcast_to(xp.asarray([-1.0, -1.0, 1.0, 1.0]) * k, hits.shape)
    cv = xp.broadcast_to(xp.asarray([-1.0, 1.0, -1.0, 1.0]) * k, hits.shape)
    u, v, ok = (xp.concatenate(w, -1) for w in ((u, cu), (v, cv), (pok, hits)))
    any_ok = xp.any(ok, -1)
    tile = lambda w: xp.clip(xp.floor((xp.where(any_ok, w, 0.0) + 1.0) * (grid / 2.0)),
                             0, grid - 1).astype(np.int32)
    u0, u1 = xp.min(xp.where(ok, u, np.inf), -1), xp.max(xp.where(ok, u, -np.inf), -1)
    v0, v1 = xp.min(xp.where(ok, v, np.inf), -1), xp.max(xp.where(ok, v, -np.inf), -1)
    if soft:
        pad = soft_pad(*(xp.where(any_ok, w, 0.0) for w in (u0, u1, v0, v1)), margin, k, xp)
    return (tile(u0 - pad), tile(u1 + pad), tile(v0 - pad), tile(v1 + pad),
            any_ok)  # each (6, F)


def light_frame(dirs, xp=jnp):
    """The orientation (3, 3) of a light's cube map, for triangles with corners `dirs` (F, 3,
    3) from the light: the rotation that turns the mean of the unit directions to their
    centroids (triangles of no area left out) onto the nearer of the +z and -z axes, so that
    a compact scene lies around one cube face's centre. There few triangles cross a face's
    border, where they take the general path (`face_boxes`, whose boxes are wider), and the
    projection's tiles are widest: the ball on the ground at 256x256, seen from (2, 2, 3),
    needs 169k pairs and 16 wide triangles for the full soft margin at 48 tiles a side,
    against 474k and 7,640 in the world's axes. The identity where that mean is short (triangles all around the
    light). Any orientation bins exactly (points and triangles are turned alike); only the
    cost depends on it. NumPy (host counts) or JAX; no gradient is needed of it."""
    a, b, c = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    normal = xp.cross(b - a, c - a)
    centroid = a + b + c
    length = xp.sqrt(xp.sum(centroid * centroid, -1, keepdims=True))
    use = (xp.sum(normal * normal, -1, keepdims=True) > 0) & (length > 0)
    mean = xp.sum(xp.where(use, centroid / xp.where(use, length, 1.0), 0.0), 0)
    size = xp.sqrt(xp.sum(mean * mean))
    ok = size > 1e-3 * xp.maximum(xp.sum(use), 1)
    m = mean / xp.where(ok, size, 1.0)
    # Rodrigues' rotation of m onto t = (0, 0, +-1): I + K + K^2 / (1 + m.t), K the cross
    # product by m x t; m.t = |m_z| >= 0 keeps the division away from 0
    sign = xp.where(m[2] >= 0, 1.0, -1.0)
    vx, vy, zero = m[1] * sign, -m[0] * sign, 0.0 * m[0]  # m x t = (vx, vy, 0)
    k = xp.stack([xp.stack([zero, zero, vy]), xp.stack([zero, zero, -vx]),
                  xp.stack([-vy, vx, zero])])
    frame = xp.eye(3, dtype=dirs.dtype) + k + (k @ k) / (1.0 + xp.abs(m[2]))
    return xp.where(ok, frame, xp.eye(3, dtype=dirs.dtype))


def in_frame(x, frame):
    """Directions x (..., 3) in the light's cube-map frame (`light_frame`): x @ frame.T, as
    products and sums (XLA's CPU dot of a (N, 3) by a (3, 3) took 3 times as long)."""
    return (x[..., None, 0] * frame[:, 0] + x[..., None, 1] * frame[:, 1]
            + x[..., None, 2] * frame[:, 2])


def _tile(w, ok, xp, grid=GRID):
    return xp.clip(xp.floor((xp.where(ok, w, 0.0) + 1.0) * (grid / 2.0)), 0,
                   grid - 1).astype(np.int32)


def _major_face(q, xp):
    """The cube face of directions q (..., 3): the largest axis (the lower axis on a tie),
    its sign (+ first on a tie, the face 2 axis + (negative))."""
    a = xp.abs(q)
    on_x = (a[..., 0] >= a[..., 1]) & (a[..., 0] >= a[..., 2])
    on_y = ~on_x & (a[..., 1] >= a[..., 2])
    major = xp.where(on_x, q[..., 0], xp.where(on_y, q[..., 1], q[..., 2]))
    return (xp.where(on_x, 0, xp.where(on_y, 2, 4)) + (major < 0)).astype(np.int32)


def _in_face_frame(q, face, xp):
    """Directions q (..., 3) in the frames of cube faces `face` (broadcast against q's
    leading axes): x, y, z (`_FRAME_AXES`, z > 0 inside the face), chosen by selects (XLA's
    CPU gather of the same components, take_along_axis, costs several times as much)."""
    axis = face // 2
    pick = lambda a, b, c: xp.where(axis == 0, q[..., a], xp.where(axis == 1, q[..., b],  # noqa: E731
                                                                   q[..., c]))
    z = pick(0, 1, 2)
    return pick(1, 2, 0), pick(2, 0, 1), xp.where(face % 2 == 1, -z, z)


def _fast_boxes(dirs, margin, xp, grid=GRID, soft=False):
    """Triangles whose corners all lie well inside one cube face's frustum (the common
    case): that face, the tile box of the corners' projections (the frustum is a convex cone,
    so the whole triangle projects inside it; widened as `face_boxes` does) and whether the
    triangle is such a one."""
    shrink = 1.0 - SLACK - 4.0 * margin
    pad = SLACK + 4.0 * margin
    face = _major_face(dirs[:, 0], xp)  # (F,)
    # corner by corner, as (F,) arrays (XLA's CPU reductions over a last axis of 3 took 1.4
    # times as long as these elementwise minima)
    corners = [_in_face_frame(dirs[:, k], face, xp) for k in range(3)]  # (x, y, z) each
    fast = True
    for x, y, z in corners:
        fast = fast & (z > 0) & (xp.abs(x) <= shrink * z) & (xp.abs(y) <= shrink * z)
    u = [x / xp.where(fast, z, 1.0) for x, _, z in corners]
    v = [y / xp.where(fast, z, 1.0) for _, y, z in corners]
    low = lambda w: xp.minimum(xp.minimum(w[0], w[1]), w[2])  # noqa: E731
    high = lambda w: xp.maximum(xp.maximum(w[0], w[1]), w[2])  # noqa: E731
    u0, u1, v0, v1 = low(u), high(u), low(v), high(v)
    if soft:
        pad = soft_pad(u0, u1, v0, v1, margin, 1.0 + SLACK + 4.0 * margin, xp)
    box = (_tile(u0 - pad, fast, xp, grid), _tile(u1 + pad, fast, xp, grid),
           _tile(v0 - pad, fast, xp, grid), _tile(v1 + pad, fast, xp, grid))
    return face, box, fast


def distance_bounds(dirs, xp=jnp):
    """A lower bound of the distance from the light to each triangle's points (corners
    `dirs` from the light): a triangle farther than d - bias cannot shade a point at
    distance d, hard (its hit) or soft (its point seen nearest to the point's direction)."""
    a, b, c = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    normal = xp.cross(b - a, c - a)
    length = xp.sqrt(xp.sum(normal * normal, -1))
    plane = xp.abs(xp.sum(normal * a, -1)) / xp.where(length > 0, length, 1.0)
    corner = xp.min(xp.sqrt(xp.sum(dirs * dirs, -1)), -1)
    edge = xp.sqrt(xp.max(xp.stack([xp.sum((b - a) ** 2, -1), xp.sum((c - b) ** 2, -1),
                                    xp.sum((a - c) ** 2, -1)], -1), -1))
    return xp.maximum(plane, corner - edge)


def pair_count(tx0, tx1, ty0, ty1, ok, xp=jnp):
    return xp.where(ok, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), 0)


def soft_margin(width):
    """The angular margin (radians, >= the chord) within which a coverage exceeds 1e-4."""
    chord = (width * COVERAGE_LOGIT) ** 0.5
    return 2.0 * np.arcsin(np.minimum(chord / 2.0, 1.0)) if isinstance(chord, float) else \
        2.0 * jnp.arcsin(jnp.minimum(chord / 2.0, 1.0))


def host_needs(scene, vertices: np.ndarray, faces: np.ndarray,
               closed_ranges: tuple = ()) -> tuple[int, int, int]:
    """The (tile, triangle) pairs, the wide triangles (not inside one cube face) and the
    pairs of the soft search's nearer binnings (0 for hard shadows) that the lights of a
    concrete scene need, the largest over its lights (NumPy float64); hard shadows skip the
    triangles `shadow_faces` drops (`closed_ranges`)."""
    soft = scene.raster.mode == "soft"
    margin = soft_margin(float(scene.shadows.width)) if soft else 0.0
    binnings = [(margin * scale, grid, (i, share)) for i, ((_, scale, grid), share) in
                enumerate(zip(soft_levels(faces.shape[0]), SOFT_SHARES))] \
        if soft else [(0.0, grid_for(faces.shape[0], False), (0, 1))]
    pairs = wide = near = 0
    convex = convex_ranges(scene) if closed_ranges and not soft else ()
    for light, (margin, grid, (nearer, share)) in itertools.product(scene.lights, binnings):
        position = np.asarray(light.position, np.float64)
        dirs = vertices[faces] - position
        if soft:  # the soft search's cube map (`points_setup`)
            dirs = in_frame(dirs, light_frame(dirs, np))
        keep = None if soft else shadow_faces(vertices[faces], position, closed_ranges, np,
                                              convex_ranges=convex)
        keep = np.ones(faces.shape[0], bool) if keep is None else keep
        _, box, fast = _fast_boxes(dirs, margin, np, grid, soft)
        wide_faces = ~fast & keep
        general = face_boxes(dirs[wide_faces], margin, np, grid, soft)
        per_face = pair_count(*box, fast & keep, xp=np).astype(np.int64)
        per_face[wide_faces] += pair_count(*general, xp=np).sum(0)
        # the big list takes the first BIG_SLOTS in the device's order: those inside one cube
        # face, then the others, each nearest first (soft) or in the mesh's order (hard)
        if soft:
            bound = distance_bounds(dirs, np)
            level = np.floor(bound / max(bound.max(initial=0.0), 1e-30) * BOUND_LEVELS)
            near_first = np.argsort(level, kind="stable")
        else:
            near_first = np.arange(faces.shape[0])
        ranked = np.concatenate([per_face[near_first][fast[near_first]],
                                 per_face[near_first][wide_faces[near_first]]])
        big = ranked[ranked > BIG_TILES][:BIG_SLOTS]
        total = int(per_face.sum()) - int(big.sum())
        if nearer:  # the second binning or a later one
            near = max(near, total)
        else:
            pairs = max(pairs, total)
        wide = max(wide, int(np.sum(wide_faces)) * share)
    return pairs, wide, near


def _sort_tile_pairs(tile: Array, rank: Array, tile_max: int, rank_max: int):
    """Sorts (tile, rank) pairs: packed into one uint32 key where both fit in 32 bits (XLA's
    CPU sort of one operand is several times faster than of two), else a two-key sort."""
    rank_bits = max(1, int(rank_max).bit_length())
    if int(tile_max).bit_length() + rank_bits > 32:
        return _sort_pairs(tile, rank, tile_max, rank_max)
    key = jnp.sort((tile.astype(jnp.uint32) << rank_bits) | rank.astype(jnp.uint32))
    return ((key >> rank_bits).astype(jnp.int32),
            (key & ((1 << rank_bits) - 1)).astype(jnp.int32))


class Bins(eqx.Module):
    """Triangles binned around one light: per tile its run in the sorted pairs (nearest
    first for soft shadows, in the mesh's order for hard ones): the `face` of each pair and,
    for soft shadows, its `bound` (ascending in each run)."""
    start: Array  # (tiles + 1,)
    count: Array  # (tiles + 1,)
    face: Array  # (pairs,)
    bound: Array | None  # (pairs,) a lower bound of the distance from the light to the
    # face (soft shadows; None for hard ones)
    needed: Array  # () pairs needed
    wide_needed: Array  # () triangles of the general path
    big_face: Array  # (BIG_SLOTS,) the triangles tested by every point, not binned
    big_bound: Array  # (BIG_SLOTS,) their distance bounds
    big_used: Array  # (BIG_SLOTS,) which of the slots hold one
    group_counts: Array | None = None  # (tiles + 1, columns): per tile and group (`bin_faces`),
    # the pairs before the group's (where it does not start at face 0) and the group's own


def bin_faces(dirs: Array, margin: Array, capacity: int, wide_capacity: int,
              soft: bool, grid: int | None = None, keep: Array | None = None,
              groups: tuple = ()) -> Bins:
    """Sorted (tile, triangle) pairs of the triangles (corners `dirs` from the light), in
    tiles of `grid` per cube-face side (default `grid_for`); where `keep` (F,) is given,
    of those it keeps only. For hard shadows, whose tiles list their triangles in the
    mesh's order, `groups` ((start, end) ranges of triangles) are counted in every tile
    (`Bins.group_counts`): each one's triangles are a run there, after the pairs before it."""
    num_faces = dirs.shape[0]
    if soft:
        bound = distance_bounds(dirs)
        # nearest first (the soft search takes a point's nearer triangles by levels), by a
        # bound rounded down to 1 / 2^16 of the largest (still a lower bound, and ascending
        # in rank): one sort of packed int32 keys, not an argsort of floats
        top = jnp.maximum(jnp.max(bound), 1e-30)
        level = jnp.clip(jnp.floor(bound / top * BOUND_LEVELS), 0,
                         BOUND_LEVELS).astype(jnp.int32)
        level, order = _sort_pairs(level, jnp.arange(num_faces, dtype=jnp.int32),
                                   BOUND_LEVELS, num_faces - 1)
        dirs, bound = dirs[order], level.astype(dirs.dtype) * (top / BOUND_LEVELS)
    else:
        # hard shadows test all of a tile's triangles, in the mesh's order (closed meshes'
        # far sides are not binned, so few lie beyond a point: the order would cost more than
        # the tests it saves, 2.3 of 14.7 ms on the bench's ball on the ground)
        order = None
    face_of = (lambda rank: rank) if order is None else (lambda rank: order[rank])  # noqa: E731
    grid = grid or grid_for(num_faces, soft)
    cube, box, fast = _fast_boxes(dirs, margin, jnp, grid, soft)
    wide_mask = ~fast
    if keep is not None:
        keep = keep if order is None else keep[order]
        fast, wide_mask = fast & keep, wide_mask & keep
    wide_needed = jnp.sum(wide_mask)
    (wide,) = jnp.nonzero(wide_mask, size=wide_capacity, fill_value=0)
    general = face_boxes(dirs[wide], margin, jnp, grid, soft)  # (6, wide_capacity) each
    in_use = jnp.arange(wide_capacity) < wide_needed
    tx0, tx1, ty0, ty1 = (jnp.concatenate([f, g.reshape(-1)]) for f, g in zip(box, general))
    ok = jnp.concatenate([fast, (general[4] & in_use[None]).reshape(-1)])
    item_cube = jnp.concatenate([cube, jnp.repeat(jnp.arange(6, dtype=jnp.int32),
                                                  wide_capacity)])
    item_rank = jnp.concatenate([jnp.arange(num_faces, dtype=jnp.int32),
                                 jnp.tile(wide.astype(jnp.int32), 6)])
    span = tx1 - tx0 + 1
    count = pair_count(tx0, tx1, ty0, ty1, ok)
    # the first BIG_SLOTS triangles of more than BIG_TILES tiles go to the big list, their
    # pairs out of the binning (the others are binned as usual)
    general_total = count[num_faces:].reshape(6, wide_capacity).sum(0)
    flags = jnp.concatenate([count[:num_faces] > BIG_TILES, general_total > BIG_TILES])
    chosen = flags & (jnp.cumsum(flags) <= BIG_SLOTS)
    (slot,) = jnp.nonzero(chosen, size=BIG_SLOTS, fill_value=0)
    big_used = jnp.arange(BIG_SLOTS) < jnp.sum(chosen)
    big = jnp.where(slot < num_faces, slot, wide[jnp.maximum(slot - num_faces, 0)])
    drop = jnp.concatenate([chosen[:num_faces], jnp.tile(chosen[num_faces:], 6)])
    ok = ok & ~drop
    count = jnp.where(drop, 0, count)
    ends = jnp.cumsum(count)
    total = ends[-1]
    num_tiles = 6 * grid * grid
    q = jnp.arange(capacity, dtype=jnp.int32)
    # the item of each pair slot: searchsorted(ends, q, "right") as a cumulative histogram
    hist = jnp.zeros(capacity + 1, jnp.int32).at[jnp.minimum(ends, capacity)].add(1)
    item = jnp.minimum(jnp.cumsum(hist[:-1]), ends.shape[0] - 1).astype(jnp.int32)
    local = q - (ends[item] - count[item])
    tile = ((item_cube[item] * grid + ty0[item] + local // span[item]) * grid
            + tx0[item] + local % span[item])
    tile = jnp.where(q < total, tile, num_tiles).astype(jnp.int32)
    # a tile is on one cube face and a triangle is there once: (tile, rank) pairs are unique
    tile, rank = _sort_tile_pairs(tile, item_rank[item], num_tiles, num_faces - 1)
    # pairs per tile: a histogram of the sorted pairs' tiles (the padding's tile, past the
    # last, counts none)
    needed = jnp.zeros(num_tiles + 1, jnp.int32).at[tile].add(1, indices_are_sorted=True)
    needed = needed.at[num_tiles].set(0)
    start = (jnp.cumsum(needed) - needed).astype(jnp.int32)
    group_counts = None
    if groups and not soft:
        # per group, the pairs before it (none before the first face) and its own
        flags = [f for lo, hi in groups
                 for f in ((rank < lo,) if lo else ()) + ((rank >= lo) & (rank < hi),)]
        group_counts = jnp.zeros((num_tiles + 1, len(flags)), jnp.int32).at[tile].add(
            jnp.stack(flags, 1).astype(jnp.int32), indices_are_sorted=True)
    # hard shadows need the bounds of the big triangles only (the tiles' runs are not
    # searched by distance)
    return Bins(start=start, count=needed, face=face_of(rank),
                bound=bound[rank] if soft else None, needed=total, wide_needed=wide_needed,
                big_face=face_of(big), big_used=big_used,
                big_bound=bound[big] if soft else distance_bounds(dirs[big]),
                group_counts=group_counts)
