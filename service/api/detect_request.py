"""Read a /detect request body — multipart form or JSON, like /pose's — into one ``DetectRequest``; the values
are parsed once, by ``service.usecases.inputs``, in the use case."""

from __future__ import annotations

import json

from pydantic import ValidationError
from starlette.requests import Request

from service.api.errors import UnsupportedMediaType
from service.api.pose_request import (
    FORM_MAX_FIELDS,
    FORM_MAX_PART_BYTES,
    _b64,
    _file_bytes,
    _single,
    validation_message,
)
from service.config import Settings
from service.errors import InvalidImage, InvalidInput
from service.schemas import DetectJsonRequest
from service.usecases import inputs
from service.usecases.pose import DetectRequest

FORM_FIELDS = ("image", "K", "object_ids", "max_detections", "min_confidence")
_TEXT_FIELD_MAX_CHARS = FORM_MAX_PART_BYTES // 4


async def read_detect_request(request: Request, settings: Settings) -> DetectRequest:
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type in ("multipart/form-data", "application/x-www-form-urlencoded"):
        form = await request.form(max_files=1, max_fields=FORM_MAX_FIELDS, max_part_size=FORM_MAX_PART_BYTES)
        try:
            unknown = set(form.keys()) - set(FORM_FIELDS)
            if unknown:
                raise InvalidInput(f"unknown form field(s): {', '.join(sorted(unknown))}")
            image = _single(form, "image")
            if image is None:
                raise InvalidImage("missing form field 'image' (PNG or JPEG file)")
            return DetectRequest(image_bytes=await _file_bytes(image, "image", settings, InvalidImage),
                                 K=_single(form, "K"),
                                 object_ids=inputs.parse_object_ids(form.getlist("object_ids")),
                                 max_detections=inputs.parse_max_detections(_single(form, "max_detections")),
                                 min_confidence=inputs.parse_min_confidence(_single(form, "min_confidence")))
        finally:
            await form.close()
    if content_type == "application/json" or content_type.endswith("+json"):
        raw = await request.body()
        try:
            document = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise InvalidInput(f"request body is not valid JSON: {exc.msg} at {exc.pos}") from None
        except (ValueError, RecursionError) as exc:
            raise InvalidInput(f"request body is not valid JSON: {str(exc)[:200]}") from None
        try:
            body = DetectJsonRequest.model_validate(document)
        except ValidationError as exc:
            raise InvalidInput(validation_message(exc.errors())) from None
        return DetectRequest(image_bytes=_b64(body.image_base64, "image_base64", settings, InvalidImage), K=body.K,
                             object_ids=inputs.parse_object_ids(body.object_ids),
                             max_detections=body.max_detections, min_confidence=body.min_confidence)
    raise UnsupportedMediaType(
        f"Content-Type must be multipart/form-data or application/json, got {content_type or '(none)'!r}")


_MULTIPART_SCHEMA = {
    "type": "object",
    "required": ["image"],
    "properties": {
        "image": {"type": "string", "format": "binary", "description": "PNG or JPEG: the whole frame"},
        "K": {"type": "string", "pattern": inputs.number_text_pattern(9, empty=True), "maxLength": FORM_MAX_PART_BYTES,
              "description": "camera intrinsics: 9 numbers row-major (or a JSON list); gives each detection's "
                             "translation_mm",
              "example": "572.4,0,325.3,0,573.6,242.0,0,0,1"},
        "object_ids": {"type": "array", "maxItems": FORM_MAX_FIELDS - 4,
                       "items": {"type": "string", "maxLength": _TEXT_FIELD_MAX_CHARS},
                       "description": "look for these objects only; comma list or repeated field (empty: all)"},
        "max_detections": {"type": "integer", "minimum": 1, "maximum": inputs.MAX_DETECTIONS,
                           "default": inputs.DEFAULT_DETECTIONS},
        "min_confidence": {"type": "number", "minimum": 0, "maximum": 1,
                           "description": inputs.DETECT_MIN_CONFIDENCE_DESCRIPTION},
    },
    "additionalProperties": False,
}

DETECT_REQUEST_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {"schema": _MULTIPART_SCHEMA, "encoding": {"image": {"contentType": "image/png, image/jpeg"}}},
        "application/json": {"schema": DetectJsonRequest.model_json_schema()},
    },
}
