"""diffphong.images: linear float formats round-trip, 8-bit formats are sRGB."""

import os

import numpy as np
import OpenImageIO as oiio
import pytest

from diffphong.errors import DiffphongError
from diffphong.images import read_image, srgb_decode, srgb_encode, to_8bit, write_image


def _raw(path, fmt="uint8"):
    """The stored pixel values, read without any of diffphong's conversions."""
    image_input = oiio.ImageInput.open(str(path))
    pixels = image_input.read_image(format=fmt)
    nchannels = image_input.spec().nchannels
    image_input.close()
    return pixels, nchannels


def _write_raw(path, pixels, fmt, channelnames=None, alpha=-1):
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    if channelnames:
        spec.channelnames = channelnames
    spec.alpha_channel = alpha
    spec.attribute("oiio:UnassociatedAlpha", 1)  # store the colour as given, not divided by alpha
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(pixels)
    out.close()


# ------------------------------------------------------------------------- sRGB curve


def test_srgb_encode_hand_values():
    # IEC 61966-2-1: 12.92 x below 0.0031308, 1.055 x^(1/2.4) - 0.055 above.
    x = np.array([0.0, 0.001, 0.0031308, 0.18, 0.5, 1.0])
    expected = np.array([0.0, 0.01292, 0.04044994, 0.46135612, 0.73535698, 1.0])
    np.testing.assert_allclose(srgb_encode(x), expected, atol=2e-8)
    # 0.5 linear is the familiar 188 / 255, 0.18 (mid grey) is 118
    assert to_8bit(np.array([0.5, 0.18, 0.0, 1.0])).tolist() == [188, 118, 0, 255]


def test_srgb_decode_hand_values():
    codes = np.array([0, 10, 128, 188, 255]) / 255.0
    # 10/255 is on the linear segment: 10 / 255 / 12.92
    expected = np.array([0.0, 10 / 255 / 12.92, 0.21586050, 0.50288646, 1.0])
    np.testing.assert_allclose(srgb_decode(codes), expected, atol=1e-7)


def test_srgb_curve_is_continuous_at_the_threshold():
    # both branches meet (to 1e-7) where they switch
    assert abs(12.92 * 0.0031308 - (1.055 * 0.0031308 ** (1 / 2.4) - 0.055)) < 1e-7
    below, above = np.nextafter(0.0031308, 0), np.nextafter(0.0031308, 1)
    assert abs(srgb_encode(above) - srgb_encode(below)) < 1e-7


def test_every_8bit_code_survives_decode_then_encode():
    codes = np.arange(256)
    assert np.array_equal(to_8bit(srgb_decode(codes / 255.0)), codes)


def test_encode_clamps():
    assert to_8bit(np.array([-1.0, -np.inf, 2.0, np.inf])).tolist() == [0, 0, 255, 255]


# --------------------------------------------------------------------- float formats


def _linear_test_image():
    rng = np.random.default_rng(1)
    image = rng.uniform(0, 4, size=(5, 7, 3)).astype(np.float32)
    image[0, 0] = [0.0, 1e-20, 1e6]
    return image


@pytest.mark.parametrize("extension", [".exr", ".tif", ".tiff"])
def test_float_formats_round_trip_exactly(tmp_path, extension):
    image = _linear_test_image()
    image[1, 1] = [-0.5, -3.0, np.inf]  # linear formats hold anything but NaN
    path = tmp_path / f"x{extension}"
    write_image(path, image)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == (5, 7, 3)
    assert np.array_equal(back, image)
    assert _raw(path, "float")[1] == 3


def test_hdr_round_trip_to_rgbe_precision(tmp_path):
    image = _linear_test_image()
    path = tmp_path / "x.hdr"
    write_image(path, image)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == image.shape
    # RGBE: an 8-bit mantissa per channel sharing the exponent of the pixel's largest
    # channel, so each channel is within 2^e / 256 <= max / 128 of the truth.
    tolerance = image.max(axis=2, keepdims=True) / 128
    assert np.all(np.abs(back - image) <= tolerance)
    assert not np.array_equal(back, image)  # it is lossy, so the test above means something


def test_hdr_refuses_negative_values(tmp_path):
    image = np.full((2, 2, 3), 0.5, np.float32)
    image[0, 1, 2] = -0.1
    with pytest.raises(DiffphongError, match=r"x\.hdr: image has 1 pixels with negative"):
        write_image(tmp_path / "x.hdr", image)
    assert os.listdir(tmp_path) == []


def test_jax_arrays_are_accepted(tmp_path):
    jnp = pytest.importorskip("jax.numpy")
    image = jnp.linspace(0.0, 1.0, 24, dtype=jnp.float32).reshape(2, 4, 3)
    write_image(tmp_path / "j.exr", image)
    assert np.array_equal(read_image(tmp_path / "j.exr"), np.asarray(image))


# ----------------------------------------------------------------------- 8-bit formats


def test_png_stores_clamped_srgb_codes(tmp_path):
    image = np.array([[[0.5, 0.18, 0.0], [1.0, -1.0, 7.0], [np.inf, 0.001, 0.0031308]]],
                     dtype=np.float32)
    path = tmp_path / "x.png"
    write_image(path, image)
    codes, nchannels = _raw(path)
    assert nchannels == 3
    assert codes.tolist() == [[[188, 118, 0], [255, 0, 255], [255, 3, 10]]]
    back = read_image(path)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, srgb_decode(codes / 255.0), atol=1e-7)


def test_png_read_write_within_8bit_quantization(tmp_path):
    linear = np.random.default_rng(2).uniform(0, 1, size=(16, 16, 3)).astype(np.float32)
    write_image(tmp_path / "q.png", linear)
    back = read_image(tmp_path / "q.png")
    # half an 8-bit step in the encoded domain, mapped back through the curve's slope
    encoded_error = np.abs(srgb_encode(back) - srgb_encode(linear))
    assert encoded_error.max() <= 0.5 / 255 + 1e-6
    assert np.abs(back - linear).max() > 0  # 8-bit is lossy


@pytest.mark.parametrize("extension", [".jpg", ".jpeg"])
def test_jpeg_flat_colour_is_within_one_code(tmp_path, extension):
    image = np.empty((16, 16, 3), np.float32)
    image[...] = [0.5, 0.18, 0.9]
    path = tmp_path / f"x{extension}"
    write_image(path, image)
    codes, _ = _raw(path)
    expected = np.array([188, 118, 243])  # 0.9 -> 1.055 * 0.9^(1/2.4) - 0.055 = 0.9547
    assert np.abs(codes.astype(int) - expected).max() <= 1


# ---------------------------------------------------------------- channels and shapes


def test_grey_array_is_written_as_three_equal_channels(tmp_path):
    grey = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_image(tmp_path / "g.exr", grey)
    back = read_image(tmp_path / "g.exr")
    assert back.shape == (2, 3, 3)
    for c in range(3):
        assert np.array_equal(back[:, :, c], grey)
    write_image(tmp_path / "g1.exr", grey[:, :, None])
    assert np.array_equal(read_image(tmp_path / "g1.exr"), back)


def test_grey_file_is_expanded(tmp_path):
    _write_raw(tmp_path / "g.png", np.array([[[0], [188], [255]]], np.uint8), "uint8")
    back = read_image(tmp_path / "g.png")
    assert back.shape == (1, 3, 3)
    np.testing.assert_allclose(back[0, :, 0], [0.0, 0.50288646, 1.0], atol=1e-6)
    assert np.array_equal(back[:, :, 0], back[:, :, 2])


def test_rgba_file_drops_alpha(tmp_path):
    pixels = np.array([[[0.25, 0.5, 2.0, 0.125]]], np.float32)
    _write_raw(tmp_path / "a.exr", pixels, "float", ("R", "G", "B", "A"), alpha=3)
    assert np.array_equal(read_image(tmp_path / "a.exr"), pixels[:, :, :3])


def test_grey_alpha_png_drops_alpha(tmp_path):
    pixels = np.array([[[188, 7], [255, 255]]], np.uint8)
    _write_raw(tmp_path / "ga.png", pixels, "uint8", ("Y", "A"), alpha=1)
    back = read_image(tmp_path / "ga.png")
    np.testing.assert_allclose(back[0, :, 1], [0.50288646, 1.0], atol=1e-6)


def test_other_channel_counts_are_refused(tmp_path):
    _write_raw(tmp_path / "five.exr", np.zeros((2, 2, 5), np.float32), "float",
               ("R", "G", "B", "A", "Z"), alpha=3)
    with pytest.raises(DiffphongError, match=r"five\.exr: image has 5 channels"):
        read_image(tmp_path / "five.exr")
    # four channels without an alpha channel (e.g. CMYK) are not RGBA
    _write_raw(tmp_path / "four.tif", np.zeros((2, 2, 4), np.float32), "float",
               ("C", "M", "Y", "K"))
    with pytest.raises(DiffphongError, match=r"four\.tif: image has 4 channels"):
        read_image(tmp_path / "four.tif")


@pytest.mark.parametrize("shape", [(4, 4, 2), (4, 4, 4), (4,), (0, 4, 3), (2, 3, 4, 3)])
def test_bad_shapes_are_refused(tmp_path, shape):
    with pytest.raises(DiffphongError, match=r"s\.exr: image shape"):
        write_image(tmp_path / "s.exr", np.zeros(shape, np.float32))
    assert os.listdir(tmp_path) == []


def test_integer_images_are_refused(tmp_path):
    with pytest.raises(DiffphongError, match=r"i\.png: image dtype uint8"):
        write_image(tmp_path / "i.png", np.zeros((2, 2, 3), np.uint8))


# -------------------------------------------------------------------------- bad files


def test_corrupt_file(tmp_path):
    path = tmp_path / "broken.exr"
    path.write_bytes(b"this is not an OpenEXR file" * 10)
    with pytest.raises(DiffphongError, match=r"broken\.exr: cannot read image"):
        read_image(path)


def test_truncated_png(tmp_path):
    write_image(tmp_path / "t.png", np.full((64, 64, 3), 0.3, np.float32))
    data = (tmp_path / "t.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DiffphongError, match=r"t\.png: cannot read image"):
        read_image(tmp_path / "t.png")


def test_missing_file(tmp_path):
    with pytest.raises(DiffphongError, match=r"nothere\.exr: image file does not exist"):
        read_image(tmp_path / "nothere.exr")


@pytest.mark.parametrize("name", ["x.bmp", "x", "x.exr.bak"])
def test_unknown_extension(tmp_path, name):
    (tmp_path / name).write_bytes(b"whatever")
    with pytest.raises(DiffphongError, match="is not one of .exr, .hdr"):
        read_image(tmp_path / name)
    with pytest.raises(DiffphongError, match="is not one of"):
        write_image(tmp_path / ("out_" + name), np.zeros((1, 1, 3), np.float32))


def test_missing_output_folder(tmp_path):
    target = tmp_path / "missing" / "out.exr"
    with pytest.raises(DiffphongError, match="output folder .*missing does not exist"):
        write_image(target, np.zeros((1, 1, 3), np.float32))


@pytest.mark.parametrize("extension", [".exr", ".tif", ".hdr", ".png", ".jpg"])
def test_nan_is_refused_and_the_existing_file_kept(tmp_path, extension):
    path = tmp_path / f"keep{extension}"
    write_image(path, np.full((3, 3, 3), 0.25, np.float32))
    before = path.read_bytes()
    image = np.full((3, 3, 3), 0.5, np.float32)
    image[0, 0, 0] = np.nan
    image[2, 1, :] = np.nan  # one pixel, three NaN channels
    with pytest.raises(DiffphongError, match=rf"keep\{extension}: image has 2 pixels with NaN"):
        write_image(path, image)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == [path.name]
