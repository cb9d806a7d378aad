"""Procedural textures and texture coordinates for synthetic textured scenes.

- `checkers(size, squares, a, b)`: a checkerboard of `squares` x `squares` cells.
- `smooth_noise(size, seed, ...)`: a smooth random colour field (a sum of random sinusoids
  that tile around u, so the sphere's seam is invisible), in [low, high].
- `sphere_uv(vertices, faces)`: latitude-longitude texture coordinates per face corner of a
  sphere centred at the origin with its poles on the y axis (`meshes.uv_sphere`), the seam
  split so that no face spans it, each pole corner given its face's mean u.
"""

from __future__ import annotations

import numpy as np


def checkers(size: int, squares: int = 8, a=(0.8, 0.25, 0.1), b=(0.1, 0.35, 0.8)) -> np.ndarray:
    """(size, size, 3) linear texels, cells of size / squares texels alternating a and b."""
    cell = (np.arange(size) * squares) // size
    odd = (cell[:, None] + cell[None, :]) % 2 == 1
    return np.where(odd[..., None], np.asarray(a, np.float64), np.asarray(b, np.float64))


def smooth_noise(size: int, seed: int = 0, waves: int = 6, low: float = 0.1,
                 high: float = 0.9) -> np.ndarray:
    """(size, size, 3) linear texels: per channel a sum of `waves` random sinusoids of low
    frequency (whole periods around u), scaled to [low, high]."""
    rng = np.random.default_rng(seed)
    u = (np.arange(size) + 0.5) / size
    v = 1.0 - (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(u, v)
    out = np.zeros((size, size, 3))
    for c in range(3):
        for _ in range(waves):
            ku, kv = rng.integers(1, 4), rng.uniform(0.5, 3.0)
            phase = rng.uniform(0, 2 * np.pi, 2)
            out[..., c] += np.sin(2 * np.pi * ku * uu + phase[0]) * np.cos(np.pi * kv * vv + phase[1])
        span = out[..., c].max() - out[..., c].min()
        out[..., c] = low + (high - low) * (out[..., c] - out[..., c].min()) / max(span, 1e-12)
    return out


def sphere_uv(vertices, faces) -> np.ndarray:
    """(F, 3, 2) texture coordinates per face corner: u = longitude / (2 pi), v = 1 - polar
    angle / pi (v = 1 at the north pole, +y)."""
    vertices = np.asarray(vertices, np.float64)
    corners = vertices[np.asarray(faces)]                              # (F, 3, 3)
    radius = np.linalg.norm(corners, axis=-1)
    polar = np.arccos(np.clip(corners[..., 1] / radius, -1.0, 1.0))
    u = np.mod(np.arctan2(-corners[..., 2], corners[..., 0]), 2 * np.pi) / (2 * np.pi)
    pole = np.hypot(corners[..., 0], corners[..., 2]) <= 1e-9 * radius
    # the seam: a face whose corners span more than half a turn wraps around u = 1
    rest = np.where(pole, np.nan, u)
    wraps = (np.nanmax(rest, axis=1) - np.nanmin(rest, axis=1)) > 0.5
    u = np.where(wraps[:, None] & (u < 0.5) & ~pole, u + 1.0, u)
    mean_u = np.nanmean(np.where(pole, np.nan, u), axis=1)
    u = np.where(pole, mean_u[:, None], u)
    return np.stack([u, 1.0 - polar / np.pi], -1)


#: the textured ball's truth (`textured_ball`): light, specular, shininess
BALL_LIGHT = (2.0, 3.0, 2.5)
BALL_SPECULAR = 0.25
BALL_SHININESS = 30.0
#: and the start a fit begins from: the light 0.6 away (15% of its distance), the
#: specular coefficient and the exponent a third off, the texture uniform grey
BALL_START = {"light": (2.4, 2.6, 2.8), "specular": 0.15, "shininess": 20.0, "diffuse": 0.5}


def textured_ball(folder, *, size: int = 256, texture_size: int = 64, views: int = 4,
                  seed: int = 1, start: dict | None = None):
    """The texture fit's canonical problem (issue: 64 x 64 texels, specular, shininess and the
    light from 4 views at 256 x 256): a latitude-longitude ball with a smooth-noise diffuse
    texture, seen from `views` cameras around it, lit by one point light. Writes ball.obj,
    albedo.exr (the truth), start.exr, truth_<k>.json and start_<k>.json into `folder`;
    returns (truth scene dicts, start scene dicts, the truth texels)."""
    import json
    import os

    from diffphong.atomic import atomic_write_json
    from diffphong.images import write_image
    from diffphong.mesh import save_obj

    from .meshes import uv_sphere

    start = {**BALL_START, **(start or {})}
    vertices, faces = uv_sphere(48, 96)
    save_obj(os.path.join(folder, "ball.obj"), vertices, faces,
             normals=vertices / np.linalg.norm(vertices, axis=1, keepdims=True),
             uv=sphere_uv(vertices, faces))
    texels = smooth_noise(texture_size, seed=seed)
    write_image(os.path.join(folder, "albedo.exr"), texels)
    write_image(os.path.join(folder, "start.exr"), np.full_like(texels, start["diffuse"]))
    truths, starts = [], []
    for k in range(views):
        angle = 2 * np.pi * k / views
        scene = {
            "image": {"width": size, "height": size},
            "camera": {"eye": [3.2 * np.sin(angle), 0.8, 3.2 * np.cos(angle)],
                       "target": [0.0, 0.0, 0.0], "fov_y_deg": 40.0},
            "ambient_light": 0.05, "attenuation_k": 1.0,
            "lights": [{"position": list(BALL_LIGHT), "intensity": 12.0}],
            "objects": [{"mesh": "ball.obj", "material": {
                "ambient": 0.2, "diffuse": {"texture": "albedo.exr"},
                "specular": BALL_SPECULAR, "shininess": BALL_SHININESS}}]}
        begin = json.loads(json.dumps(scene))
        begin["lights"][0]["position"] = list(start["light"])
        begin["objects"][0]["material"].update({"diffuse": {"texture": "start.exr"},
                                                "specular": start["specular"],
                                                "shininess": start["shininess"]})
        for name, data, out in (("truth", scene, truths), ("start", begin, starts)):
            atomic_write_json(os.path.join(folder, f"{name}_{k}.json"), data)
            out.append(data)
    return truths, starts, texels
