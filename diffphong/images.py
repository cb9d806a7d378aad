"""Reading and writing images, all through OpenImageIO.

EXR, HDR and TIFF hold linear values, read and written as they are (EXR and TIFF as 32-bit
float, so that values round-trip exactly; HDR is RGBE, about 1/128 relative precision).
PNG and JPEG hold 8-bit sRGB: on writing, values are clamped to [0, 1] and encoded with the
IEC 61966-2-1 curve; on reading, codes are decoded back to linear. Every image in memory is
a float32 array of shape (H, W, 3) in linear RGB, row 0 at the top.
"""

from __future__ import annotations

import os

import numpy as np
import OpenImageIO as oiio

from .atomic import atomic_path
from .errors import DiffphongError

__all__ = ["read_image", "srgb_decode", "srgb_encode", "to_8bit", "write_image"]

LINEAR_EXTENSIONS = (".exr", ".hdr", ".tif", ".tiff")
SRGB_EXTENSIONS = (".png", ".jpg", ".jpeg")
EXTENSIONS = LINEAR_EXTENSIONS + SRGB_EXTENSIONS


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] to sRGB-encoded values in [0, 1] (IEC 61966-2-1).

    Values outside [0, 1] are clamped first. Computed in float64.
    """
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear values in [0, 1] (IEC 61966-2-1)."""
    c = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, np.power((c + 0.055) / 1.055, 2.4))


def to_8bit(linear: np.ndarray) -> np.ndarray:
    """Linear values to 8-bit sRGB codes (uint8): clamp to [0, 1], encode, round."""
    return np.rint(srgb_encode(linear) * 255.0).astype(np.uint8)


def _extension(path: str | os.PathLike) -> str:
    extension = os.path.splitext(os.fspath(path))[1].lower()
    if extension not in EXTENSIONS:
        raise DiffphongError(
            f"{os.fspath(path)}: image format {extension or '(no extension)'!r} is not one of "
            f"{', '.join(EXTENSIONS)}"
        )
    return extension


def read_image(path: str | os.PathLike, decode_srgb: bool = True,
               dtype=np.float32) -> np.ndarray:
    """Read an image file as linear RGB, an array of shape (H, W, 3) (float32, or `dtype`:
    textures are read in float64, so that 8-bit codes decode exactly in float64 renders).

    `decode_srgb=False` returns PNG and JPEG values as stored (in [0, 1]), for maps that are
    not colours (a shininess texture). Grey images are expanded to three channels and an alpha channel is dropped.
    Raises ``DiffphongError`` naming the file if it is missing, unreadable, of an unknown
    format or has a channel layout other than grey, grey+alpha, RGB or RGBA.
    """
    name = os.fspath(path)
    extension = _extension(name)
    if not os.path.isfile(name):
        raise DiffphongError(f"{name}: image file does not exist")
    # PNG stores colour unassociated with alpha; by default OpenImageIO would multiply it
    # by alpha on reading, and the alpha is dropped here, so ask for the stored colour.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    image_input = oiio.ImageInput.open(name, config)
    if image_input is None:
        raise DiffphongError(f"{name}: cannot read image: {oiio.geterror()}")
    try:
        spec = image_input.spec()
        if spec.depth > 1 or spec.deep:
            raise DiffphongError(
                f"{name}: image is a volume or deep image; only flat 2D images are read"
            )
        if np.dtype(dtype) == np.float64:  # integer codes divided in float64, exactly
            pixels = image_input.read_image(0, 0, 0, spec.nchannels, oiio.UNKNOWN)
        else:
            pixels = image_input.read_image(format="float")
        if pixels is None:
            raise DiffphongError(f"{name}: cannot read image: {image_input.geterror()}")
        if np.issubdtype(pixels.dtype, np.integer):
            pixels = pixels / float(np.iinfo(pixels.dtype).max)
    finally:
        image_input.close()
    rgb = _to_rgb(name, np.asarray(pixels, dtype=dtype), spec.alpha_channel)
    if decode_srgb and extension in SRGB_EXTENSIONS:
        rgb = srgb_decode(rgb)
    return np.ascontiguousarray(rgb, dtype=dtype)


def _to_rgb(name: str, pixels: np.ndarray, alpha_channel: int) -> np.ndarray:
    """(H, W, C) with C in {1, 2, 3, 4} to (H, W, 3), dropping alpha."""
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    channels = pixels.shape[2]
    if channels in (2, 4):
        # OpenImageIO reports where alpha is; a 4-channel file without alpha (CMYK) or a
        # 2-channel one that is not grey+alpha has no meaning as an RGB image.
        if alpha_channel != channels - 1:
            raise DiffphongError(
                f"{name}: image has {channels} channels and none of them is a trailing alpha "
                "channel; allowed are grey, grey+alpha, RGB and RGBA"
            )
        pixels = pixels[:, :, : channels - 1]
        channels -= 1
    if channels == 1:
        return np.repeat(pixels, 3, axis=2)
    if channels == 3:
        return pixels
    raise DiffphongError(
        f"{name}: image has {channels} channels; allowed are grey (1), grey+alpha (2), "
        "RGB (3) and RGBA (4)"
    )


def write_image(path: str | os.PathLike, image) -> None:
    """Write a linear RGB image (numpy or JAX array, (H, W, 3) or grey (H, W)) to ``path``.

    The format follows the extension (see the module docstring). The file is written
    atomically: on any failure an existing file is left untouched. Raises
    ``DiffphongError`` naming the file for an unknown extension, a bad shape or dtype,
    NaN values (any format) and, for HDR, negative or infinite values, which RGBE cannot
    hold.
    """
    name = os.fspath(path)
    extension = _extension(name)
    rgb = _checked_rgb(name, image)
    if extension in SRGB_EXTENSIONS:
        pixels, pixel_format = to_8bit(rgb), "uint8"
    else:
        if extension == ".hdr":
            _check_hdr_range(name, rgb)
        pixels, pixel_format = rgb, "float"
    height, width = rgb.shape[:2]
    spec = oiio.ImageSpec(width, height, 3, pixel_format)
    if extension in SRGB_EXTENSIONS:
        spec.attribute("oiio:ColorSpace", "sRGB")
    if extension in (".jpg", ".jpeg"):
        # Best quality and no chroma subsampling: JPEG is still lossy, but as little as it can be.
        spec.attribute("Compression", "jpeg:100")
        spec.attribute("jpeg:subsampling", "4:4:4")
    with atomic_path(name) as temporary:
        _write_pixels(name, temporary, spec, pixels)


def _checked_rgb(name: str, image) -> np.ndarray:
    array = np.asarray(image)
    if not (np.issubdtype(array.dtype, np.floating)):
        raise DiffphongError(
            f"{name}: image dtype {array.dtype} is not a floating-point type; pass linear "
            "values as floats"
        )
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[0] == 0 or array.shape[1] == 0:
        raise DiffphongError(
            f"{name}: image shape {tuple(np.shape(image))} is not (H, W, 3), (H, W, 1) or (H, W) "
            "with H, W >= 1"
        )
    nan_pixels = int(np.isnan(array).any(axis=2).sum())
    if nan_pixels:
        raise DiffphongError(
            f"{name}: image has {nan_pixels} pixels with NaN values; only numbers can be written"
        )
    return np.ascontiguousarray(array, dtype=np.float32)


def _check_hdr_range(name: str, rgb: np.ndarray) -> None:
    bad = int((~(np.isfinite(rgb) & (rgb >= 0))).any(axis=2).sum())
    if bad:
        raise DiffphongError(
            f"{name}: image has {bad} pixels with negative or infinite values; HDR (RGBE) "
            "holds finite values >= 0 only (use EXR)"
        )


def _write_pixels(name: str, temporary: str, spec, pixels: np.ndarray) -> None:
    image_output = oiio.ImageOutput.create(temporary)
    if image_output is None:
        raise DiffphongError(f"{name}: cannot write image: {oiio.geterror()}")
    if not image_output.open(temporary, spec):
        raise DiffphongError(f"{name}: cannot write image: {image_output.geterror()}")
    written = image_output.write_image(pixels)
    error = image_output.geterror()
    closed = image_output.close()
    if not (written and closed):
        raise DiffphongError(f"{name}: cannot write image: {error or image_output.geterror()}")
