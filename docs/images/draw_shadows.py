"""Draws docs/images/shadows.png: a ball and a torus above a floor under two lights, rendered
by diffphong without shadows, with hard shadows (exact shadow rays) and, in soft mode, with
soft shadows of width 1e-3.

Run from the checkout: `python docs/images/draw_shadows.py`.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile

import numpy as np

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "shadows.png")


def main() -> None:
    import diffphong
    from data_synth import write_scene
    from data_synth.meshes import icosphere, plane, torus
    from diffphong.images import srgb_encode

    floor = plane(6.0)  # in z = 0 facing +z: turned to face +y
    floor = (floor[0][:, [0, 2, 1]] * [1.0, 1.0, -1.0] + [0.0, -0.8, 0.0], floor[1])
    ring = torus(0.55, 0.16, 32, 12)
    ring = (ring[0] @ np.array([[1, 0, 0], [0, 0.5, -0.866], [0, 0.866, 0.5]]).T
            + [0.9, -0.2, -0.3], ring[1])
    ball = icosphere(3)
    ball = (ball[0] * 0.55 + [-0.6, -0.25, 0.2], ball[1])
    scene = {
        "image": {"width": 192, "height": 144, "background": [0.02, 0.02, 0.03]},
        "camera": {"eye": [0.0, 2.0, 4.2], "target": [0.0, -0.4, 0.0], "fov_y_deg": 40.0,
                   "near": 0.5, "far": 20.0},
        "ambient_light": 0.12,
        "lights": [{"position": [2.2, 3.0, 1.8], "intensity": [7.0, 6.4, 5.6]},
                   {"position": [-3.0, 2.0, 0.5], "intensity": [1.2, 1.6, 2.4]}],
        "attenuation_k": 1.0,
        "shadows": {"width": 1e-3},
        "objects": [
            {"mesh": "ball.obj", "material": {"ambient": 0.3, "diffuse": [0.75, 0.45, 0.25],
                                              "specular": 0.4, "shininess": 30.0}},
            {"mesh": "ring.obj", "material": {"ambient": 0.3, "diffuse": [0.25, 0.55, 0.35],
                                              "specular": 0.5, "shininess": 50.0}},
            {"mesh": "floor.obj", "material": {"ambient": 0.3, "diffuse": 0.6,
                                               "specular": 0.0, "shininess": 1.0}}],
    }
    with tempfile.TemporaryDirectory() as folder:
        path = write_scene(folder, scene, {"ball.obj": ball, "ring.obj": ring,
                                           "floor.obj": floor}, "scene.json")
        shadowed = diffphong.load_scene(path)
        plain = dataclasses.replace(shadowed, shadows=None)
        soft = dataclasses.replace(shadowed, raster=dataclasses.replace(
            shadowed.raster, mode="soft", faces_per_pixel=2))
        images = [np.asarray(diffphong.render(s)) for s in (plain, shadowed, soft)]
    gap = np.ones((144, 4, 3))
    row = np.concatenate([images[0], gap, images[1], gap, images[2]], 1)
    diffphong.write_image(OUT, row)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
