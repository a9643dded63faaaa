"""The 8-bit RGB PNG decoder: the pixels libspng and PIL give, for every filter type and the PNG layouts
encoders write; ``None`` (the general decoders then) for whatever it does not read or whose checksums fail."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import imagecodecs
import numpy as np
import pytest
from PIL import Image

from service.usecases import inputs, png


def _paeth_reference(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The PNG specification's predictor, as written there (ties: a, then b)."""
    a, b, c = (v.astype(np.int32) for v in (a, b, c))
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filtered_rows(pixels: np.ndarray, filters: list[int]) -> bytes:
    """Each row filtered by its type (the forward filters read the unfiltered neighbours), filter byte first."""
    height, width, channels = pixels.shape
    rows = pixels.reshape(height, width * channels).astype(np.int32)
    out = bytearray()
    for y, kind in enumerate(filters):
        x = rows[y]
        up = rows[y - 1] if y else np.zeros_like(x)
        left = np.concatenate([np.zeros(channels, np.int32), x[:-channels]])
        upper_left = np.concatenate([np.zeros(channels, np.int32), up[:-channels]])
        predictor = {0: 0, 1: left, 2: up, 3: (left + up) // 2, 4: _paeth_reference(left, up, upper_left)}[kind]
        out.append(kind)
        out += ((x - predictor) & 255).astype(np.uint8).tobytes()
    return bytes(out)


def _chunk(kind: bytes, data: bytes, crc_delta: int = 0) -> bytes:
    crc = (zlib.crc32(kind + data) + crc_delta) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def encode(pixels: np.ndarray, filters: list[int] | None = None, *, idat_size: int = 1 << 16,
           colour: int = 2, depth: int = 8, interlace: int = 0, before: list[bytes] = (), after: list[bytes] = (),
           stream: bytes | None = None) -> bytes:
    """A PNG written by hand: chosen filters, the image data split into IDATs of ``idat_size``, extra chunks
    ``before`` and ``after`` them; ``stream`` replaces the compressed data."""
    height, width, _ = pixels.shape
    filters = [4] * height if filters is None else filters
    stream = zlib.compress(_filtered_rows(pixels, filters)) if stream is None else stream
    header = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)
    idats = [_chunk(b"IDAT", stream[i:i + idat_size]) for i in range(0, len(stream), idat_size)]
    return b"".join([png.SIGNATURE, _chunk(b"IHDR", header), *before, *idats, *after, _chunk(b"IEND", b"")])


def _random(shape: tuple[int, int], seed: int, levels: int = 256) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, levels, (*shape, 3), dtype=np.uint8)


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (9, 1), (2, 2), (31, 17), (64, 80)])
@pytest.mark.parametrize("levels", [256, 3])  # 3 levels: neighbours tie often, so Paeth's tie rule matters
def test_every_filter_type_decodes_to_the_pixels(shape, levels):
    pixels = _random(shape, shape[0] * 100 + shape[1] + levels, levels)
    rng = np.random.default_rng(levels)
    for filters in ([kind] * shape[0] for kind in range(5)):
        assert np.array_equal(png.decode_rgb8(encode(pixels, filters)), pixels)
    mixed = encode(pixels, list(rng.integers(0, 5, shape[0])), idat_size=97)  # and many small IDATs
    assert np.array_equal(png.decode_rgb8(mixed), pixels)
    assert np.array_equal(imagecodecs.spng_decode(mixed), pixels)  # the hand-written file is a valid PNG


def test_what_encoders_write_decodes_as_libspng_and_pil_decode_it():
    smooth = cv2.GaussianBlur(_random((120, 160), 5).astype(np.float32), (0, 0), 4).astype(np.uint8)
    for pixels in (_random((48, 64), 4), smooth):
        buffer = io.BytesIO()
        Image.fromarray(pixels).save(buffer, format="PNG", optimize=True)
        written = [buffer.getvalue()]
        written += [cv2.imencode(".png", pixels[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes()
                    for level in (0, 1, 9)]
        for data in written:
            decoded = png.decode_rgb8(data)
            assert decoded is not None and decoded.dtype == np.uint8 and decoded.flags.c_contiguous
            assert np.array_equal(decoded, imagecodecs.spng_decode(data))
            assert np.array_equal(decoded, np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))


def test_ancillary_chunks_are_skipped():
    pixels = _random((20, 30), 6)
    text = _chunk(b"tEXt", b"Comment\x00hello")
    data = encode(pixels, before=[text, _chunk(b"pHYs", bytes(9))], after=[text], idat_size=100)
    assert np.array_equal(png.decode_rgb8(data), pixels)


def _broken_files() -> dict[str, bytes]:
    pixels = _random((20, 30), 7)
    rows = _filtered_rows(pixels, [4] * 20)
    good = encode(pixels)
    idat_data = good.index(b"IDAT") + 4
    flipped = bytearray(good)
    flipped[idat_data + 10] ^= 0x01
    return {
        "rgba": encode(np.dstack([pixels, pixels[..., :1]]), colour=6),
        "grey": encode(pixels, colour=0),
        "16-bit": encode(pixels, depth=16),
        "interlaced": encode(pixels, interlace=1),
        "a palette chunk": encode(pixels, before=[_chunk(b"PLTE", bytes(9))]),
        "an unknown critical chunk": encode(pixels, before=[_chunk(b"ABCD", b"x")]),
        "a bad CRC in an ancillary chunk": encode(pixels, before=[_chunk(b"tEXt", b"a\x00b", crc_delta=1)]),
        "a bad CRC in IHDR": good[:29] + bytes([good[29] ^ 1]) + good[30:],
        "a flipped bit in the image data": bytes(flipped),
        "IDATs apart": _split_idats(pixels),
        "no IEND": good[:-12],
        "cut in a chunk": good[: len(good) // 2],
        "too few rows": encode(pixels, stream=zlib.compress(rows[: len(rows) // 2])),
        "too many rows": encode(pixels, stream=zlib.compress(rows + rows[:31])),
        "filter byte 5": encode(pixels, stream=zlib.compress(b"\x05" + rows[1:])),
        "not a PNG": b"GIF89a" + good[6:],
        "empty": b"",
    }


def _split_idats(pixels: np.ndarray) -> bytes:
    """Two IDATs with a tEXt chunk between them (the standard wants them consecutive)."""
    data = encode(pixels, idat_size=200)
    second = data.index(b"IDAT", data.index(b"IDAT") + 4) - 4
    return data[:second] + _chunk(b"tEXt", b"a\x00b") + data[second:]


@pytest.mark.parametrize("case", list(_broken_files()))
def test_what_it_does_not_read_is_left_to_the_general_decoders(case):
    assert png.decode_rgb8(_broken_files()[case]) is None


def test_decode_image_uses_it_for_rgb_and_libspng_for_rgba(monkeypatch):
    rgb = _random((24, 40), 8)
    spng_calls = []
    real_spng = inputs.imagecodecs.spng_decode
    monkeypatch.setattr(inputs.imagecodecs, "spng_decode", lambda *a, **k: spng_calls.append(1) or real_spng(*a, **k))
    assert np.array_equal(inputs.decode_image(encode(rgb), max_pixels=10**8), rgb)
    assert spng_calls == []
    rgba = encode(np.dstack([rgb, rgb[..., :1]]), colour=6)
    assert np.array_equal(inputs.decode_image(rgba, max_pixels=10**8), rgb)
    assert spng_calls == [1]
