"""Validation at the boundary: scene fields, camera geometry, images, command-line options.

Everything here runs on plain Python and NumPy values before anything is traced. A failure
raises `DiffphongError` with a message that names the file, the field (dotted, with list
indices: ``objects[1].material.shininess``), the bad value and what is allowed. Unknown keys
are warned about, not refused: the format may be extended.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np

from .errors import DiffphongError

#: Largest image side accepted (pixels). A guard against typos that would exhaust memory.
MAX_IMAGE_SIDE = 16384
#: Largest `raster.faces_per_pixel` accepted: memory grows with it per pixel.
MAX_FACES_PER_PIXEL = 128
#: Largest `raster.supersampling` accepted: memory and time grow with its square.
MAX_SUPERSAMPLING = 16
#: Largest magnitude of any number of a scene. Beyond it squares and cross products of
#: positions overflow float32 (3.4e38), so a render could not stay finite.
MAX_MAGNITUDE = 1e15

#: Keys of SCENE_FORMAT.md, per section; anything else is warned about.
SCENE_KEYS = ("image", "camera", "ambient_light", "lights", "attenuation_k", "attenuation",
              "shading", "cull_backfaces", "raster", "objects", "shadows")
#: Top-level sections that tools of this project add (`save_scene(..., extra=...)`).
EXTENSION_SECTIONS = ("fit", "synth", "ground_truth", "metadata", "comment", "description")
IMAGE_KEYS = ("width", "height", "background")
CAMERA_KEYS = ("eye", "target", "up", "projection", "fov_y_deg", "ortho_height", "near", "far")
LIGHT_KEYS = ("position", "intensity")
RASTER_KEYS = ("mode", "sigma", "gamma", "faces_per_pixel", "supersampling")
OBJECT_KEYS = ("mesh", "material", "name")
MATERIAL_KEYS = ("ambient", "diffuse", "specular", "shininess", "specular_model")
ATTENUATION_KEYS = ("constant", "linear", "quadratic")
SHADOW_KEYS = ("bias", "width")


def short(value) -> str:
    """A value as it reads in the file, cut to 60 characters."""
    if isinstance(value, str):
        text = repr(value)
    else:
        try:
            text = json.dumps(value, allow_nan=True)
        except (TypeError, ValueError):
            text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _interval(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"{'<' if hi_open else '<='} {hi:g}"


class Fields:
    """Reads typed values out of parsed JSON, naming the file and the dotted field on error."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, field: str, message: str):
        raise DiffphongError(f"{self.path}: {field}: {message}")

    def warn(self, field: str, message: str) -> None:
        warnings.warn(f"{self.path}: {field}: {message}", UserWarning, stacklevel=3)

    def obj(self, data, field):
        if not isinstance(data, dict):
            self.fail(field, f"expected an object ({{...}}), got {short(data)}")
        return data

    def known_keys(self, data: dict, field: str, allowed, extra=()) -> None:
        """Warns (once per key) about keys that SCENE_FORMAT.md does not define."""
        for key in data:
            if key not in allowed and key not in extra:
                where = f"{field}.{key}" if field else str(key)
                self.warn(where, f"unknown key, ignored (known: {', '.join(allowed)})")

    def number(self, value, field, *, lo=None, hi=None, lo_open=False, hi_open=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"expected a number, got {short(value)}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond the float range
            self.fail(field, f"{short(value)} is out of range; numbers must lie within "
                      f"+-{MAX_MAGNITUDE:g} (float32 arithmetic of the renderer)")
        if not math.isfinite(v):
            self.fail(field, f"{short(value)} is not a finite number")
        if abs(v) > MAX_MAGNITUDE:
            self.fail(field, f"{v:g} is out of range; numbers must lie within "
                      f"+-{MAX_MAGNITUDE:g} (float32 arithmetic of the renderer)")
        below = lo is not None and (v < lo or (lo_open and v == lo))
        above = hi is not None and (v > hi or (hi_open and v == hi))
        if below or above:
            self.fail(field, f"{v:g} is not allowed; it must be {_interval(lo, hi, lo_open, hi_open)}")
        return v

    def triple(self, value, field, *, lo=None):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * 3
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            self.fail(field, f"expected 3 numbers (or one number for a grey triple), "
                      f"got {short(value)}")
        return [self.number(v, f"{field}[{i}]", lo=lo) for i, v in enumerate(value)]

    def integer(self, value, field, *, lo, hi=None):
        allowed = f">= {lo}" if hi is None else f"from {lo} to {hi}"
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f"expected an integer {allowed}, got {short(value)}")
        if value < lo or (hi is not None and value > hi):
            self.fail(field, f"{short(value)} is not allowed; it must be an integer {allowed}")
        return value

    def choice(self, value, field, allowed):
        if not isinstance(value, str) or value not in allowed:
            self.fail(field, f"{short(value)} is not one of {', '.join(repr(a) for a in allowed)}")
        return value

    def boolean(self, value, field):
        if not isinstance(value, bool):
            self.fail(field, f"expected true or false, got {short(value)}")
        return value


def check_camera_geometry(f: Fields, eye, target, up) -> None:
    """Refuses cameras that define no view: eye at the target, an up vector that is zero or
    parallel to the view direction (world space)."""
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    forward = target - eye
    norm = np.linalg.norm(forward)
    scale = max(1.0, float(np.linalg.norm(eye)), float(np.linalg.norm(target)))
    # float32 rounding of eye and target must not make them equal either.
    if norm <= 1e-6 * scale:
        f.fail("camera.target", f"{target.tolist()} equals camera.eye {eye.tolist()} (to float32 "
               "precision): there is no view direction; eye and target must differ")
    up_norm = np.linalg.norm(up)
    if up_norm == 0.0:
        f.fail("camera.up", f"{up.tolist()} is the zero vector; it must be a direction that is "
               "not parallel to target - eye")
    sine = np.linalg.norm(np.cross(forward / norm, up / up_norm))
    if sine < 1e-3:
        f.fail("camera.up", f"{up.tolist()} is parallel to the view direction "
               f"{(forward / norm).round(6).tolist()} (target - eye); it must not be "
               "(an angle of at least 0.06 degrees between them)")


def check_image_size(width, height, source: str) -> None:
    """Command-line or API image sizes: integers from 1 to MAX_IMAGE_SIDE."""
    for name, value in (("width", width), ("height", height)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not (
                1 <= value <= MAX_IMAGE_SIDE):
            raise DiffphongError(f"{source}{name}: {value!r} is not allowed; it must be an "
                                 f"integer from 1 to {MAX_IMAGE_SIDE}")


def check_image(image, path: str, *, width: int | None = None, height: int | None = None,
                what: str = "image", scene: str | None = None) -> np.ndarray:
    """An image read from `path` as a float32 (H, W, 3) array with only finite pixels within
    +-MAX_MAGNITUDE, of size width x height where given (the size `scene` renders). Raises
    `DiffphongError` naming the file otherwise."""
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise DiffphongError(f"{path}: {what} has shape {array.shape}; (height, width, 3) is "
                             "needed")
    h, w = array.shape[:2]
    if (width is not None and w != width) or (height is not None and h != height):
        raise DiffphongError(f"{path}: {what} is {w}x{h} pixels; the scene "
                             f"{(scene + ' ') if scene else ''}renders {width}x{height} "
                             "(width x height), and they must match")
    bad = ~np.isfinite(array).all(axis=2)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise DiffphongError(f"{path}: {what} has {int(bad.sum())} pixels with non-finite "
                             f"values, NaN or infinite (first at row {row}, column {col}: "
                             f"{array[row, col].tolist()}); all must be finite")
    huge = np.abs(array).max(axis=2) > MAX_MAGNITUDE
    if huge.any():
        row, col = (int(i) for i in np.argwhere(huge)[0])
        raise DiffphongError(f"{path}: {what} has {int(huge.sum())} pixels beyond "
                             f"+-{MAX_MAGNITUDE:g} (first at row {row}, column {col}: "
                             f"{array[row, col].tolist()}); values must lie within it")
    return np.ascontiguousarray(array, dtype=np.float32)
