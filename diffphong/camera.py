"""The window with an arbitrary orientation: look-at basis, view transform, projection, viewport.

Frames: *world* (the scene file's), *view* (x along r, y along u, the camera looks along -z;
we carry `depth = -z` instead of z), *screen* (NDC with x multiplied by the aspect ratio, so a
pixel measures 2/height both ways; this is where soft rasterization measures distances) and
*pixel* (column j, row i, row 0 at the top, pixel centres at integers).
All functions carry gradients with respect to the camera and the points.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .numerics import safe_normalize
from .scene import Camera


def camera_basis(camera: Camera) -> tuple[Array, Array, Array]:
    """(r, u, f): right, up and forward unit vectors in world space."""
    f = safe_normalize(camera.target - camera.eye)
    r = safe_normalize(jnp.cross(f, camera.up))
    u = jnp.cross(r, f)
    return r, u, f


def world_to_view(camera: Camera, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """World points to view space as (x, y, depth) with depth = -z_view (positive in front)."""
    r, u, f = camera_basis(camera)
    d = points - camera.eye
    # products and sums, not `d @ r`: a matrix-vector product is not fused, and would make
    # the basis and each product kernels of their own
    return jnp.stack([jnp.sum(d * r, -1), jnp.sum(d * u, -1), jnp.sum(d * f, -1)], axis=-1)


def tan_half_fov(camera: Camera) -> Array:
    return jnp.tan(jnp.deg2rad(camera.fov_y_deg) / 2)


def view_to_screen(camera: Camera, view: Float[Array, "... 3"]) -> Float[Array, "... 2"]:
    """View (x, y, depth) to screen space (x_ndc * aspect, y_ndc). Perspective needs depth > 0,
    which clipping against the near plane guarantees; the division is guarded all the same
    (double `where`: a clamp to a tiny depth would overflow the derivative 1 / depth^2)."""
    x, y, depth = view[..., 0], view[..., 1], view[..., 2]
    if camera.projection == "perspective":
        positive = depth > 0
        scale = jnp.where(positive, 1.0 / (jnp.where(positive, depth, 1.0) * tan_half_fov(camera)),
                          0.0)
    else:
        scale = 2.0 / camera.ortho_height
    return jnp.stack([x * scale, y * scale], axis=-1)


def pixel_centres_screen(width: int, height: int, dtype) -> tuple[Array, Array]:
    """Screen-space coordinates of pixel centres: x for every column, y for every row."""
    aspect = width / height
    cols = jnp.arange(width, dtype=dtype)
    rows = jnp.arange(height, dtype=dtype)
    x = (2.0 * (cols + 0.5) / width - 1.0) * aspect
    y = 1.0 - 2.0 * (rows + 0.5) / height
    return x, y


def screen_to_pixel(screen: Float[Array, "... 2"], width: int, height: int) -> Float[Array, "... 2"]:
    """Screen space to continuous pixel coordinates (column, row) with pixel centres at integers."""
    aspect = width / height
    col = (screen[..., 0] / aspect + 1.0) * width / 2.0 - 0.5
    row = (1.0 - screen[..., 1]) * height / 2.0 - 0.5
    return jnp.stack([col, row], axis=-1)


def view_direction(camera: Camera, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """V: unit vector from surface points to the eye (perspective) or -f (orthographic)."""
    if camera.projection == "perspective":
        return safe_normalize(camera.eye - points)
    _, _, f = camera_basis(camera)
    return jnp.broadcast_to(-f, points.shape)
