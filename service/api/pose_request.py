"""Read a /pose request body — multipart form or JSON — into one ``PoseRequest`` (the use-case's input).

Reading is done here, not by FastAPI parameters, because one route accepts two content types; the
OpenAPI description of both is ``POSE_REQUEST_BODY``. Only the HTTP shape is checked here (fields present,
base64 valid, sizes); the values are parsed once, by ``service.usecases.inputs``, in the pose use-case.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile
from starlette.requests import Request

from service.api.errors import UnsupportedMediaType
from service.config import Settings
from service.engine.geometry.crop import MAX_BBOX_SCALE
from service.errors import InvalidImage, InvalidInput, InvalidMask, PayloadTooLarge
from service.schemas import PoseJsonRequest
from service.usecases import inputs
from service.usecases.pose import PoseRequest

JsonBody = TypeVar("JsonBody", bound=BaseModel)


def _check_size(data: bytes, what: str, settings: Settings) -> bytes:
    if len(data) > settings.max_upload_bytes:
        raise PayloadTooLarge(f"{what} is {len(data)} bytes; the limit is {settings.max_upload_bytes}")
    return data


async def file_bytes(value: object, what: str, settings: Settings, error: type[InvalidInput]) -> bytes:
    if not isinstance(value, UploadFile):
        raise error(f"{what} must be sent as a file part (multipart/form-data)")
    data = await value.read(settings.max_upload_bytes + 1)
    return _check_size(data, what, settings)


def base64_bytes(text: str, what: str, settings: Settings, error: type[InvalidInput]) -> bytes:
    """Strict base64 (standard alphabet, padded), optionally behind a ``data:...,`` prefix: what
    ``inputs.BASE64_PATTERN`` says."""
    if "," in text[:100] and text.startswith("data:"):  # tolerate data: URLs
        text = text.split(",", 1)[1]
    if len(text) > settings.max_upload_bytes * 4 // 3 + 4:
        raise PayloadTooLarge(f"{what} is over the {settings.max_upload_bytes}-byte limit")
    if not inputs.is_strict_base64(text):
        raise error(f"{what} is not valid base64")
    try:
        return _check_size(base64.b64decode(text, validate=True), what, settings)
    except binascii.Error:
        raise error(f"{what} is not valid base64") from None


def form_value(form, key: str) -> object | None:
    values = form.getlist(key)
    if len(values) > 1:
        raise InvalidInput(f"{key} given {len(values)} times; send it once")
    if not values or values[0] == "":
        return None
    return values[0]


def body_kind(request: Request) -> str:
    """"form" (multipart or urlencoded) or "json" by the Content-Type; 415 for anything else. A urlencoded form
    cannot carry the image, but parsing it gives the clearer "image must be a file" error."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type in ("multipart/form-data", "application/x-www-form-urlencoded"):
        return "form"
    if content_type == "application/json" or content_type.endswith("+json"):
        return "json"
    raise UnsupportedMediaType(
        f"Content-Type must be multipart/form-data or application/json, got {content_type or '(none)'!r}")


async def form_image(form, fields: Sequence[str], settings: Settings) -> bytes:
    """The form's image bytes, after refusing fields other than ``fields``."""
    unknown = set(form.keys()) - set(fields)
    if unknown:
        raise InvalidInput(f"unknown form field(s): {', '.join(sorted(unknown))}")
    image = form_value(form, "image")
    if image is None:
        raise InvalidImage("missing form field 'image' (PNG or JPEG file)")
    return await file_bytes(image, "image", settings, InvalidImage)


async def read_json(request: Request, model: type[JsonBody]) -> JsonBody:
    """The body parsed as JSON and validated by ``model``; 422 with a readable message otherwise."""
    raw = await request.body()
    try:
        document = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"request body is not valid JSON: {exc.msg} at {exc.pos}") from None
    except (ValueError, RecursionError) as exc:  # not UTF-8/16/32, an integer over 4,300 digits, deep nesting
        raise InvalidInput(f"request body is not valid JSON: {str(exc)[:200]}") from None
    try:
        return model.model_validate(document)
    except ValidationError as exc:
        raise InvalidInput(validation_message(exc.errors())) from None


async def read_pose_request(request: Request, settings: Settings) -> PoseRequest:
    if body_kind(request) == "form":
        form = await request.form(max_files=FORM_MAX_FILES, max_fields=FORM_MAX_FIELDS,
                                  max_part_size=FORM_MAX_PART_BYTES)
        try:
            image_bytes = await form_image(form, FORM_FIELDS, settings)
            mask = form_value(form, "mask")
            mask_bytes = None if mask is None else await file_bytes(mask, "mask", settings, InvalidMask)
            return PoseRequest(image_bytes=image_bytes, bbox=form_value(form, "bbox"), K=form_value(form, "K"),
                               mask_bytes=mask_bytes, object_ids=inputs.parse_object_ids(form.getlist("object_ids")),
                               top_k=inputs.parse_top_k(form_value(form, "top_k")),
                               min_confidence=inputs.parse_min_confidence(form_value(form, "min_confidence")),
                               box_search=inputs.parse_box_search(form_value(form, "box_search")),
                               refine=inputs.parse_flag(form_value(form, "refine"), "refine"))
        finally:
            await form.close()
    body = await read_json(request, PoseJsonRequest)
    return PoseRequest(
        image_bytes=base64_bytes(body.image_base64, "image_base64", settings, InvalidImage),
        bbox=body.bbox, K=body.K,
        mask_bytes=None if body.mask_base64 is None else base64_bytes(body.mask_base64, "mask_base64", settings,
                                                                      InvalidMask),
        object_ids=inputs.parse_object_ids(body.object_ids), top_k=body.top_k,
        min_confidence=body.min_confidence, box_search=body.box_search, refine=body.refine)


def validation_message(errors: Sequence[Any]) -> str:
    """pydantic/FastAPI error list → one readable line: ``body.top_k: Input should be ... ; ...``."""
    parts = []
    for error in errors[:5]:
        location = ".".join(str(part) for part in error.get("loc", ()))
        parts.append(f"{location}: {error.get('msg', 'invalid')}" if location else error.get("msg", "invalid"))
    if len(errors) > 5:
        parts.append(f"... and {len(errors) - 5} more")
    return "; ".join(parts) or "invalid request"


# The form parser's limits (read_pose_request): 2 files, 64 other fields, 64 KiB a text field; a body over
# them is malformed (400). The schema keeps inside them: one bbox, K, top_k, min_confidence, box_search and refine
# leave 58 object_ids fields, and 16,384 characters are at most 64 KiB in UTF-8.
FORM_MAX_FILES, FORM_MAX_FIELDS, FORM_MAX_PART_BYTES = 2, 64, 64 * 1024
FORM_FIELDS = ("image", "mask", "bbox", "K", "object_ids", "top_k", "min_confidence", "box_search", "refine")
_TEXT_FIELD_MAX_CHARS = FORM_MAX_PART_BYTES // 4

_MULTIPART_SCHEMA = {
    "type": "object",
    "required": ["image"],
    "properties": {
        "image": {"type": "string", "format": "binary",
                  "description": "PNG or JPEG: the crop, or the full image together with bbox"},
        "bbox": {"type": "string", "pattern": inputs.number_text_pattern(4, empty=True),
                 "maxLength": FORM_MAX_PART_BYTES,
                 "description": "x,y,w,h in pixels of image, separated by commas and/or spaces (or a JSON list); "
                                "w and h at least 1, the box overlapping the image and at most "
                                f"{MAX_BBOX_SCALE:g}× its size (else 422 invalid_bbox)",
                 "example": "120,80,64,72"},
        "mask": {"type": "string", "format": "binary", "description": "PNG of the image's size; >0 (or alpha) = object"},
        "K": {"type": "string", "pattern": inputs.number_text_pattern(9, empty=True), "maxLength": FORM_MAX_PART_BYTES,
              "description": "camera intrinsics: 9 numbers row-major, separated by commas and/or spaces (or a JSON "
                             "list); a pinhole matrix: fx, fy > 0, K[1][0] = 0, last row 0,0,1 (else 422 "
                             "invalid_intrinsics)",
              "example": "572.4,0,325.3,0,573.6,242.0,0,0,1"},
        "object_ids": {"type": "array", "maxItems": FORM_MAX_FIELDS - 6,
                       "items": {"type": "string", "maxLength": _TEXT_FIELD_MAX_CHARS},
                       "description": "restrict to these objects; comma list or repeated field (empty: all objects)"},
        "top_k": {"type": "integer", "minimum": 1, "maximum": inputs.MAX_TOP_K, "default": 1},
        "min_confidence": {"type": "number", "minimum": 0, "maximum": 1,
                           "description": inputs.MIN_CONFIDENCE_DESCRIPTION},
        "box_search": {"type": "string", "enum": ["true", "false"], "default": "true",
                       "description": inputs.BOX_SEARCH_DESCRIPTION + ". Also accepted: 1/0, yes/no, on/off"},
        "refine": {"type": "string", "enum": ["true", "false", ""],
                   "description": inputs.REFINE_DESCRIPTION + ". Also accepted: 1/0, yes/no, on/off"},
    },
    # Any other field is refused (422 invalid_input). A text field sent empty counts as absent.
    "additionalProperties": False,
}

POSE_REQUEST_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {"schema": _MULTIPART_SCHEMA,
                                "encoding": {"image": {"contentType": "image/png, image/jpeg"},
                                             "mask": {"contentType": "image/png"}}},
        "application/json": {"schema": PoseJsonRequest.model_json_schema()},
    },
}
