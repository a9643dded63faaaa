"""Parse and validate /pose inputs. Pure functions: bytes/strings in, numpy arrays out, typed errors on
anything wrong, so every bad-input class becomes a 4xx and nothing reaches the engine half-checked."""

from __future__ import annotations

import io
import json
import math
import re
import warnings
from collections.abc import Iterable

import imagecodecs
import numpy as np
from PIL import Image, UnidentifiedImageError

from service.engine.geometry.crop import validate_box
from service.engine.geometry.rotations import check_intrinsics
from service.errors import ImageTooLarge, InvalidBBox, InvalidImage, InvalidInput, InvalidIntrinsics, InvalidMask
from service.usecases import png

ACCEPTED_IMAGE_FORMATS = ("PNG", "JPEG")
MAX_TOP_K = 100
DEFAULT_DETECTIONS, MAX_DETECTIONS = 10, 100

# The text forms of bbox and K, as regular expressions in the subset that Python's re and ECMA-262 (JSON
# Schema) read alike. The parser refuses text that does not match, so the patterns in the OpenAPI document
# (``number_text_pattern``) say what the server accepts; what they cannot say (w, h >= 1, a box near the
# image, a pinhole K, how many numbers a JSON list holds) is checked after parsing (422).
_NUMBER = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_SEPARATOR = r"[ \t\r\n,]"  # commas and/or white space, in any mix
# A JSON list, possibly nested (e.g. K as [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]): its characters only;
# json.loads and the count of numbers decide the rest.
_JSON_LIST = r"[ \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*"
_NUMBERS_TEXT = re.compile(rf"{_SEPARATOR}*{_NUMBER}(?:{_SEPARATOR}+{_NUMBER})*{_SEPARATOR}*|{_JSON_LIST}")


def number_text_pattern(count: int, empty: bool = False) -> str:
    """The JSON Schema ``pattern`` of the text form of ``count`` numbers (bbox: 4, K: 9); with ``empty`` the
    empty text too (a multipart field sent empty counts as absent)."""
    plain = rf"{_SEPARATOR}*{_NUMBER}(?:{_SEPARATOR}+{_NUMBER}){{{count - 1}}}{_SEPARATOR}*"
    return rf"^(?:{plain}|{_JSON_LIST}{'|' if empty else ''})$"


# Base64 as /pose's JSON body takes it: the standard alphabet, padded to a multiple of 4, optionally behind a
# data URL's "data:...," (its comma among the first 100 characters). b64decode(validate=True) alone would
# also take "AAAA=" and "AAAA====".
BASE64_PATTERN = r"^(?:data:[^,]{0,94},)?(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$"
_BASE64_TEXT = re.compile(r"[A-Za-z0-9+/]*={0,2}")


def is_strict_base64(text: str) -> bool:
    """``text`` (data URL prefix already removed) is base64 as ``BASE64_PATTERN`` says."""
    return len(text) % 4 == 0 and _BASE64_TEXT.fullmatch(text) is not None

# Our own pixel check runs first and is the one that matters; PIL's bomb check (2× its limit → error)
# stays as a second line of defence for headers that lie.
Image.MAX_IMAGE_PIXELS = None


def _open_header(data: bytes, what: str, max_pixels: int, error: type[InvalidInput] = InvalidImage) -> Image.Image:
    """Open ``data``'s header; unreadable data raises ``error`` (the image's or the mask's code)."""
    if not data:
        raise error(f"{what} is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data), formats=ACCEPTED_IMAGE_FORMATS)  # reads the header only
    except UnidentifiedImageError:
        raise error(f"{what} is not a PNG or JPEG image") from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise error(f"{what} could not be read: {exc}") from None
    width, height = image.size
    if width <= 0 or height <= 0:
        raise error(f"{what} has zero size ({width}×{height})")
    if width * height > max_pixels:
        raise ImageTooLarge(f"{what} is {width}×{height} = {width * height} pixels; the limit is {max_pixels}")
    return image


def _load(image: Image.Image, what: str, error: type[InvalidInput] = InvalidImage) -> Image.Image:
    try:
        image.load()
    except (OSError, ValueError, SyntaxError, EOFError) as exc:  # truncated / corrupt data
        raise error(f"{what} is truncated or corrupt: {exc}") from None
    return image


def _is_8bit_colour_png(data: bytes) -> bool:
    """The PNG's header (IHDR, the first chunk) says 8 bits per sample, RGB or RGBA: colour type 2 or 6."""
    return data[12:16] == b"IHDR" and data[24] == 8 and data[25] in (2, 6)


def decode_image(data: bytes, *, max_pixels: int) -> np.ndarray:
    """PNG/JPEG bytes → (H, W, 3) RGB uint8. Size is checked from the header before any pixel is decoded.

    An 8-bit RGB PNG, what cameras and clients send most, is decoded by ``png.decode_rgb8``; an 8-bit RGBA one
    (or an RGB one that decoder leaves) by libspng (imagecodecs), in about half PIL's time; alpha is dropped as
    PIL's convert("RGB") drops it. Other PNGs, JPEGs and whatever libspng refuses (it checks every checksum)
    go through PIL, whose errors name the fault."""
    header = _open_header(data, "image", max_pixels)
    if header.format == "PNG" and (pixels := png.decode_rgb8(data)) is not None:
        return pixels
    if header.format == "PNG" and _is_8bit_colour_png(data):
        try:
            pixels = imagecodecs.spng_decode(data)
        except imagecodecs.SpngError:  # corrupt or truncated: PIL below says what is wrong
            pass
        else:
            return pixels if pixels.shape[2] == 3 else np.ascontiguousarray(pixels[..., :3])
    image = _load(header, "image")
    if image.mode != "RGB":
        image = image.convert("RGBA").convert("RGB") if image.mode in ("P", "LA", "PA") else image.convert("RGB")
    return np.asarray(image, dtype=np.uint8)


def decode_mask(data: bytes, *, image_shape: tuple[int, int], max_pixels: int) -> np.ndarray:
    """PNG bytes → (H, W) bool of the image's size. An alpha channel is the mask if present, else gray > 0."""
    image = _open_header(data, "mask", max_pixels, InvalidMask)
    if image.format != "PNG":
        raise InvalidMask("mask must be a PNG")
    if (image.height, image.width) != tuple(image_shape):
        raise InvalidMask(f"mask is {image.width}×{image.height} but the image is {image_shape[1]}×{image_shape[0]}")
    image = _load(image, "mask", InvalidMask)
    values = np.asarray(image.getchannel("A") if "A" in image.getbands() else image.convert("L"))
    mask = values > 0
    if not mask.any():
        raise InvalidMask("mask is empty (no foreground pixel)")
    return mask


def _numbers(value: object, what: str, error: type[InvalidInput], rows: int | None = None) -> list[float]:
    """Accept a JSON list, a JSON string of one, or a comma/space separated string. ``rows``: a nested list
    must be that many rows of that many numbers (K: 3×3); without it, nesting is flattened."""
    if isinstance(value, str):
        if not _NUMBERS_TEXT.fullmatch(value):
            raise error(f"{what} must be numbers separated by commas or spaces, or a JSON list; "
                        f"got {value[:80]!r}")
        text = value.strip()
        if text.startswith("["):
            try:
                value = json.loads(text)
            # ValueError: JSONDecodeError, or an integer over Python's 4,300-digit limit; RecursionError: nesting
            except (ValueError, RecursionError):
                raise error(f"{what} is not valid JSON: {text[:80]!r}") from None
        else:
            parts = [p for p in text.replace(",", " ").split() if p]
            try:
                return [float(p) for p in parts]
            except ValueError:
                raise error(f"{what} must be numbers, got {text[:80]!r}") from None
    if (rows is not None and isinstance(value, (list, tuple)) and any(isinstance(v, (list, tuple)) for v in value)
            and (len(value) != rows or not all(isinstance(row, (list, tuple)) and len(row) == rows
                                               and not any(isinstance(v, (list, tuple)) for v in row)
                                               for row in value))):
        raise error(f"{what} as nested lists must be {rows} rows of {rows} numbers")
    flat: list[float] = []
    stack = [value]  # depth-first, in order, without recursion (the nesting depth is the client's)
    while stack:
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(reversed(item))
        elif isinstance(item, (int, float)) and not isinstance(item, bool):
            try:
                flat.append(float(item))
            except OverflowError:  # an integer beyond float range: as infinite as it gets
                flat.append(math.inf if item > 0 else -math.inf)
        else:
            raise error(f"{what} must contain only numbers, got {item!r}")
    return flat


def parse_bbox(value: object, *, image_size: tuple[int, int]) -> np.ndarray:
    """``"x,y,w,h"`` or ``[x, y, w, h]`` → float64 (4,), held to ``validate_box``'s rules for the (width,
    height) image."""
    numbers = _numbers(value, "bbox", InvalidBBox)
    if len(numbers) != 4:
        raise InvalidBBox(f"bbox must be 4 numbers x,y,w,h; got {len(numbers)}")
    width, height = image_size
    return validate_box(np.array(numbers, dtype=np.float64), (height, width))


def parse_intrinsics(value: object) -> np.ndarray:
    """9 numbers row-major (flat, nested 3×3, JSON or comma string) → (3, 3) float64, held to
    ``check_intrinsics``'s rules."""
    numbers = _numbers(value, "K", InvalidIntrinsics, rows=3)
    if len(numbers) != 9:
        raise InvalidIntrinsics(f"K must be 9 numbers (3×3 row-major); got {len(numbers)}")
    return check_intrinsics(np.array(numbers, dtype=np.float64))


def parse_object_ids(values: Iterable[object] | str | None) -> list[str] | None:
    """Comma lists and repeated fields both work: ``["a,b", "c"]`` → ``["a", "b", "c"]``; empty → None."""
    if values is None:
        return None
    if isinstance(values, str):
        values = [values]
    ids: list[str] = []
    for value in values:
        if not isinstance(value, str):
            raise InvalidInput(f"object_ids must be strings, got {value!r}")
        ids.extend(part.strip() for part in value.split(",") if part.strip())
    return list(dict.fromkeys(ids)) or None


def parse_top_k(value: object) -> int:
    return parse_count(value, "top_k", 1, MAX_TOP_K)


def parse_max_detections(value: object) -> int:
    return parse_count(value, "max_detections", DEFAULT_DETECTIONS, MAX_DETECTIONS)


def parse_count(value: object, name: str, default: int, maximum: int) -> int:
    """A form's (or JSON's) whole number in 1..``maximum``; ``default`` when absent."""
    if value is None or value == "":
        return default
    try:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ValueError
        count = int(value) if not isinstance(value, float) or value.is_integer() else None
    except (TypeError, ValueError):
        count = None
    if count is None or not 1 <= count <= maximum:
        raise InvalidInput(f"{name} must be an integer in 1..{maximum}, got {value!r}")
    return count


MIN_CONFIDENCE_DESCRIPTION = ("answer only when the best candidate's confidence reaches this (0-1); below it the "
                              "answer fields are null and the candidates are still listed. Default: the server's "
                              "min_confidence setting. A model without a confidence calibration refuses a value "
                              "above 0 (422 invalid_input)")


DETECT_MIN_CONFIDENCE_DESCRIPTION = ("list only detections whose confidence reaches this (0-1). Default: the "
                                     "server's detect_min_confidence setting. A model without a detection "
                                     "calibration refuses a value above 0 (422 invalid_input)")


BOX_SEARCH_DESCRIPTION = ("true (default): when the first answer is unsure, also crop from the box scaled by the "
                          "server's search_scales and moved by its search_shifts, and keep the most confident answer "
                          "(more accurate with a detector's boxes, up to seven times the time); false: the box as "
                          "given only (exact boxes, tight latency)")


REFINE_DESCRIPTION = ("true: refine the answer's pose by render-and-compare against the object's mesh (needs K; "
                      "the answer's refinement says what happened); false: the coarse pose; absent: the server's "
                      "setting render_refine (off by default)")


def parse_box_search(value: object) -> bool:
    """The form's text: true/false (also 1/0, yes/no, on/off, any case); absent means true."""
    parsed = parse_flag(value, "box_search")
    return True if parsed is None else parsed


def parse_flag(value: object, name: str) -> bool | None:
    """A form's true/false text (also 1/0, yes/no, on/off, any case); None when absent."""
    if value is None or value == "":
        return None
    text = str(value).strip().lower() if isinstance(value, str) else None
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise InvalidInput(f"{name} must be true or false, got {value!r}")


def parse_min_confidence(value: object) -> float | None:
    """The form's text (or JSON's number) as a probability in [0, 1]; None when absent."""
    if value is None or value == "":
        return None
    try:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ValueError
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not 0.0 <= number <= 1.0:  # NaN fails too
        raise InvalidInput(f"min_confidence must be a number in 0..1, got {value!r}")
    return number
