"""Unit tests of /pose input parsing: every malformed value is a typed 4xx error, never a crash."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image
from service_helpers import png_bytes, png_header_only, sample_image

from service.errors import ImageTooLarge, InvalidBBox, InvalidImage, InvalidInput, InvalidIntrinsics, InvalidMask
from service.usecases import inputs


def test_decode_png_and_jpeg_to_rgb_uint8():
    image = sample_image()
    assert np.array_equal(inputs.decode_image(png_bytes(image), max_pixels=10**8), image)
    buffer = io.BytesIO()
    Image.fromarray(image).convert("L").save(buffer, format="JPEG")
    decoded = inputs.decode_image(buffer.getvalue(), max_pixels=10**8)
    assert decoded.shape == (*image.shape[:2], 3) and decoded.dtype == np.uint8


def test_pixel_limit_checked_from_header_before_decoding():
    # The file holds no pixels at all: reaching the size error proves nothing was decoded first.
    with pytest.raises(ImageTooLarge):
        inputs.decode_image(png_header_only(20000, 20000), max_pixels=40_000_000)
    with pytest.raises(InvalidImage, match="truncated"):
        inputs.decode_image(png_header_only(64, 64), max_pixels=40_000_000)


@pytest.mark.parametrize("data", [b"", b"hello, not an image", b"GIF89a" + b"\0" * 40])
def test_not_an_image(data):
    with pytest.raises(InvalidImage):
        inputs.decode_image(data, max_pixels=10**8)


def test_truncated_png():
    data = png_bytes(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    with pytest.raises(InvalidImage, match="truncated"):
        inputs.decode_image(data[: len(data) // 2], max_pixels=10**8)


def _png(array: np.ndarray, **save) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG", **save)
    return buffer.getvalue()


def _pil_rgb(data: bytes) -> np.ndarray:
    image = Image.open(io.BytesIO(data))
    if image.mode in ("P", "LA", "PA"):
        image = image.convert("RGBA")
    return np.asarray(image.convert("RGB"))


def test_8bit_colour_pngs_decode_through_their_fast_decoders_to_the_pixels_pil_gives(monkeypatch):
    """RGB through ``png.decode_rgb8``, RGBA through libspng."""
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (37, 53, 4), dtype=np.uint8)
    calls = []
    real_decode = inputs.imagecodecs.spng_decode
    monkeypatch.setattr(inputs.imagecodecs, "spng_decode", lambda *a, **k: calls.append("spng") or real_decode(*a, **k))
    real_rgb8 = inputs.png.decode_rgb8
    monkeypatch.setattr(inputs.png, "decode_rgb8", lambda *a: (result := real_rgb8(*a)) is not None and
                        calls.append("rgb8") or result)
    for data in (_png(rgba[..., :3]), _png(rgba), _png(rgba[..., :3], optimize=True)):
        decoded = inputs.decode_image(data, max_pixels=10**8)
        assert decoded.dtype == np.uint8 and np.array_equal(decoded, _pil_rgb(data))
    assert calls == ["rgb8", "spng", "rgb8"]


def test_other_pngs_decode_through_pil_as_before(monkeypatch):
    monkeypatch.setattr(inputs.imagecodecs, "spng_decode", lambda *a, **k: pytest.fail("libspng for a PNG it should not"))
    real_rgb8 = inputs.png.decode_rgb8
    monkeypatch.setattr(inputs.png, "decode_rgb8", lambda *a: None if real_rgb8(*a) is None else pytest.fail("decoded as RGB"))
    rng = np.random.default_rng(2)
    grey = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    palette = Image.fromarray(rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)).quantize(16)
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG")
    grey16 = rng.integers(0, 65536, (20, 30), dtype=np.uint16)
    for data in (_png(grey), buffer.getvalue(), _png(grey16)):
        decoded = inputs.decode_image(data, max_pixels=10**8)
        assert decoded.shape == (20, 30, 3) and np.array_equal(decoded, _pil_rgb(data))


@pytest.mark.parametrize("start", [60, 5000, 12300])
def test_corrupt_8bit_png_is_a_4xx(start):
    # Zeroed bytes inside the image data (random pixels: zlib stores them, so only the checksums can tell).
    data = bytearray(_png(np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)))
    data[start:start + 100] = bytes(100)
    with pytest.raises(InvalidImage):
        inputs.decode_image(bytes(data), max_pixels=10**8)


@pytest.mark.parametrize("value, expected", [
    ("10,20,30,40", [10, 20, 30, 40]), ("10 20 30.5 40", [10, 20, 30.5, 40]),
    ("[10, 20, 30, 40]", [10, 20, 30, 40]), ([-5, -5, 20, 20], [-5, -5, 20, 20]),
    (" 10, 20 ,30\t40\n", [10, 20, 30, 40]), ("10,,20,30,40,", [10, 20, 30, 40]), ("+1e1 .5 3. 4E0", [10, 0.5, 3, 4]),
    ("[[10, 20], [30, 40]]", [10, 20, 30, 40]),
])
def test_bbox_forms(value, expected):
    assert inputs.parse_bbox(value, image_size=(100, 80)).tolist() == expected


@pytest.mark.parametrize("value", [
    "1,2,3", "a,b,c,d", "[1,2,3", [1, 2, "x", 4], "10,10,0,5", "10,10,-5,5", "nan,1,5,5", [1, 2, math.inf, 4],
    "100,10,5,5", "-50,10,20,20", "0,0,1000,10",
    # outside the documented text grammar (inputs.number_text_pattern), though float() would take them
    "1_0,10,5,5", "inf,1,5,5", "10;10;5;5", "10,10,5,5x", "\u00a010,10,5,5", "\u0661,10,5,5",
    # JSON that json.loads refuses or that nests past Python's recursion limit: a 4xx, not a crash
    "[" * 3000 + "]" * 3000, "[" + "1" * 5000 + ",1,5,5]", [10**400, 1, 5, 5],
])
def test_bad_bbox(value):
    with pytest.raises(InvalidBBox):
        inputs.parse_bbox(value, image_size=(100, 80))


def test_intrinsics_forms():
    flat = [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1]
    for value in (flat, [flat[:3], flat[3:6], flat[6:]], ",".join(map(str, flat)), str(flat)):
        assert inputs.parse_intrinsics(value).tolist() == [flat[:3], flat[3:6], flat[6:]]


@pytest.mark.parametrize("value", ["1,2,3", "-500,0,320,0,500,240,0,0,1", "500,0,320,0,500,240,0,1,1",
                                   "500,0,320,0,nan,240,0,0,1", "x",
                                   # nested, K is 3 rows of 3 (openapi.yaml), not any nesting of 9 numbers
                                   [[500, 0, 320, 0, 500, 240, 0, 0, 1]], "[[500, 0, 320], [0, 500, 240, 0, 0, 1]]",
                                   [[500, 0, 320], [0, 500, 240], [0, 0, 1], []]])
def test_bad_intrinsics(value):
    with pytest.raises(InvalidIntrinsics):
        inputs.parse_intrinsics(value)


def test_mask_alpha_or_gray_and_size_check():
    mask = np.zeros((96, 128), np.uint8)
    mask[10:50, 20:60] = 255
    assert inputs.decode_mask(png_bytes(mask), image_shape=(96, 128), max_pixels=10**8).sum() == 40 * 40
    rgba = np.zeros((96, 128, 4), np.uint8)
    rgba[..., :3] = 255  # white everywhere, but only the alpha says "object"
    rgba[0:10, 0:10, 3] = 255
    assert inputs.decode_mask(png_bytes(rgba), image_shape=(96, 128), max_pixels=10**8).sum() == 100
    with pytest.raises(InvalidMask, match="but the image"):
        inputs.decode_mask(png_bytes(mask), image_shape=(50, 50), max_pixels=10**8)
    with pytest.raises(InvalidMask, match="empty"):
        inputs.decode_mask(png_bytes(np.zeros((8, 8), np.uint8)), image_shape=(8, 8), max_pixels=10**8)


def test_object_ids_and_top_k():
    assert inputs.parse_object_ids(["a,b", "c", "a"]) == ["a", "b", "c"]
    assert inputs.parse_object_ids("x, y") == ["x", "y"]
    assert inputs.parse_object_ids([]) is None
    assert inputs.parse_top_k(None) == 1 and inputs.parse_top_k("3") == 3
    for bad in ("0", "101", "2.5", "two", True):
        with pytest.raises(InvalidInput):
            inputs.parse_top_k(bad)


def test_text_patterns_are_what_the_parser_accepts():
    """The patterns openapi.yaml gives bbox and K agree with the parser on a spread of texts."""
    import re

    texts = ["1,2,3,4", " 1 2 3 4 ", "1,2,3", "1,2,3,4,5", "a,b,c,d", "1_0,2,3,4", "[1,2,3,4]", "[[1,2],[3,4]]",
             "[1,2,3]", "1e3,2E-1,+3,-.4", "1.,2.,3.,4.", "1e,2,3,4", "--1,2,3,4", "1\t2\n3\r4", ",1,2,3,4,"]
    pattern = re.compile(inputs.number_text_pattern(4))
    for text in texts:
        try:
            inputs._numbers(text, "bbox", InvalidBBox)
            numbers = len(inputs._numbers(text, "bbox", InvalidBBox))
        except InvalidBBox:
            numbers = None
        # The pattern says 4 numbers for the plain form; the JSON form's count is checked after parsing.
        if text.lstrip().startswith("["):
            assert bool(pattern.search(text)) == (numbers is not None), text
        else:
            assert bool(pattern.search(text)) == (numbers == 4), text


def test_strict_base64():
    assert inputs.is_strict_base64("") and inputs.is_strict_base64("QUJD") and inputs.is_strict_base64("QUI=")
    for text in ("QUI", "QUJD=", "QUJD====", "QU=I", "QUJD\n", "QU-_"):
        assert not inputs.is_strict_base64(text), text
