"""A decoder for the PNGs cameras and clients send most: 8-bit RGB, not interlaced.

The image data are inflated by libdeflate (``imagecodecs.deflate_decode``, which checks the zlib stream's
Adler-32) and unfiltered by a compiled loop; every chunk's CRC is checked as libspng checks it. libdeflate's
inflate is faster than zlib's (benchmarks/load_test.py times the decoding stage). Anything else — another colour type or depth, interlacing, a chunk out of place, a checksum that does not hold,
a filter byte over 4 — gives ``None``, and the caller decodes the image the general way, whose errors name the
fault.
"""

from __future__ import annotations

import struct
import zlib

import imagecodecs
import numpy as np

from service.engine.match.kernels import compiled

SIGNATURE = b"\x89PNG\r\n\x1a\n"
CHANNELS = 3  # colour type 2: RGB


def decode_rgb8(data: bytes) -> np.ndarray | None:
    """An 8-bit RGB, non-interlaced PNG → (H, W, 3) uint8; ``None`` for any other PNG or a PNG whose structure
    or checksums do not hold."""
    header = _ihdr(data)
    if header is None:
        return None
    width, height = header
    idat = _image_data(data)
    if idat is None:
        return None
    stride = width * CHANNELS
    expected = height * (stride + 1)  # a filter byte before each row
    try:
        # into a buffer of its own: np.frombuffer of it is writable, which the compiled loop's signature wants
        filtered = imagecodecs.deflate_decode(idat, out=bytearray(expected))
    except imagecodecs.DeflateError:  # bad data, a bad Adler-32, truncated, or more data than the rows hold
        return None
    if len(filtered) != expected:  # fewer rows than the header says
        return None
    pixels = np.empty((height, stride), np.uint8)
    if not unfilter_rgb8(np.frombuffer(filtered, np.uint8), height, stride, pixels):
        return None
    return pixels.reshape(height, width, CHANNELS)


def _ihdr(data: bytes) -> tuple[int, int] | None:
    """(width, height) from an IHDR that says 8-bit RGB, deflate, standard filters, no interlacing."""
    if len(data) < 33 or not data.startswith(SIGNATURE) or data[12:16] != b"IHDR":
        return None
    length, = struct.unpack(">I", data[8:12])
    if length != 13 or not _crc_holds(data, 8, 13):
        return None
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", data[16:29])
    if (depth, colour, compression, filtering, interlace) != (8, 2, 0, 0, 0) or width == 0 or height == 0:
        return None
    return width, height


def _crc_holds(data: bytes, start: int, length: int) -> bool:
    """The CRC of the chunk at ``start`` (its length field) covers its type and ``length`` bytes of data."""
    end = start + 8 + length
    if end + 4 > len(data):
        return False
    stored, = struct.unpack(">I", data[end:end + 4])
    return zlib.crc32(memoryview(data)[start + 4:end]) == stored


def _image_data(data: bytes) -> bytes | None:
    """The IDAT chunks' data joined, walking every chunk to IEND with its CRC checked; ``None`` where a
    chunk is cut short, its CRC fails, the IDATs are not consecutive, or a critical chunk is one this decoder
    does not read (PLTE has no place in an RGB image here)."""
    parts: list[memoryview] = []
    view = memoryview(data)
    position, seen_after_idat = 33, False  # after the signature and IHDR
    while position + 12 <= len(data):
        length, = struct.unpack(">I", data[position:position + 4])
        kind = data[position + 4:position + 8]
        if not _crc_holds(data, position, length):
            return None
        if kind == b"IDAT":
            if seen_after_idat:
                return None
            parts.append(view[position + 8:position + 8 + length])
        elif parts:
            seen_after_idat = True
        if kind == b"IEND":
            return b"".join(parts) if parts else None
        if kind[0] & 0x20 == 0 and kind != b"IDAT":  # critical chunks other than IDAT/IEND (PLTE, unknown)
            return None
        position += 12 + length
    return None


@compiled("boolean(uint8[::1], int64, int64, uint8[:, ::1])")
def unfilter_rgb8(filtered, height, stride, out):
    """Undo the PNG row filters of 3-byte pixels: ``filtered`` holds each row's filter byte, then its bytes.
    False for a filter byte over 4.

    Paeth, the filter most encoders pick for photographs, keeps its left pixel (a) and upper-left pixel (c) in
    registers, one variable per channel: re-reading them from the row just written costs half again as much.
    Its predictor is branch-free, the form stb_image uses: with t = 3c − (a + b), the nearest of a, b, c to
    a + b − c is max(a, b) if t ≤ min(a, b), else min(a, b) if max(a, b) ≤ t, else c (ties as the PNG
    specification breaks them)."""
    zero = np.zeros(stride, np.uint8)
    for y in range(height):
        start = y * (stride + 1)
        kind = filtered[start]
        src = filtered[start + 1:start + 1 + stride]
        row = out[y]
        up = out[y - 1] if y > 0 else zero
        if kind == 0:
            row[:] = src
        elif kind == 1:
            row[:3] = src[:3]
            for i in range(3, stride):
                row[i] = src[i] + row[i - 3]
        elif kind == 2:
            for i in range(stride):
                row[i] = src[i] + up[i]
        elif kind == 3:
            for i in range(3):
                row[i] = src[i] + (up[i] >> 1)
            for i in range(3, stride):
                row[i] = src[i] + np.uint8((np.int32(row[i - 3]) + np.int32(up[i])) >> 1)
        elif kind == 4:
            a0 = a1 = a2 = c0 = c1 = c2 = np.int32(0)
            for i in range(0, stride, 3):
                b0, b1, b2 = np.int32(up[i]), np.int32(up[i + 1]), np.int32(up[i + 2])
                t = 3 * c0 - (a0 + b0)
                low, high = min(a0, b0), max(a0, b0)
                a0 = (np.int32(src[i]) + (high if t <= low else (low if high <= t else c0))) & 255
                t = 3 * c1 - (a1 + b1)
                low, high = min(a1, b1), max(a1, b1)
                a1 = (np.int32(src[i + 1]) + (high if t <= low else (low if high <= t else c1))) & 255
                t = 3 * c2 - (a2 + b2)
                low, high = min(a2, b2), max(a2, b2)
                a2 = (np.int32(src[i + 2]) + (high if t <= low else (low if high <= t else c2))) & 255
                row[i], row[i + 1], row[i + 2] = a0, a1, a2
                c0, c1, c2 = b0, b1, b2
        else:
            return False
    return True
