"""Read a /detect request body — multipart form or JSON, like /pose's — into one ``DetectRequest``; the values
are parsed once, by ``service.usecases.inputs``, in the use case."""

from __future__ import annotations

from starlette.requests import Request

from service.api.pose_request import (
    FORM_MAX_FIELDS,
    FORM_MAX_PART_BYTES,
    base64_bytes,
    body_kind,
    form_image,
    form_value,
    read_json,
)
from service.config import Settings
from service.errors import InvalidImage
from service.schemas import DetectJsonRequest
from service.usecases import inputs
from service.usecases.pose import DetectRequest

FORM_FIELDS = ("image", "K", "object_ids", "max_detections", "min_confidence")
_TEXT_FIELD_MAX_CHARS = FORM_MAX_PART_BYTES // 4


async def read_detect_request(request: Request, settings: Settings) -> DetectRequest:
    if body_kind(request) == "form":
        form = await request.form(max_files=1, max_fields=FORM_MAX_FIELDS, max_part_size=FORM_MAX_PART_BYTES)
        try:
            return DetectRequest(image_bytes=await form_image(form, FORM_FIELDS, settings), K=form_value(form, "K"),
                                 object_ids=inputs.parse_object_ids(form.getlist("object_ids")),
                                 max_detections=inputs.parse_max_detections(form_value(form, "max_detections")),
                                 min_confidence=inputs.parse_min_confidence(form_value(form, "min_confidence")))
        finally:
            await form.close()
    body = await read_json(request, DetectJsonRequest)
    return DetectRequest(image_bytes=base64_bytes(body.image_base64, "image_base64", settings, InvalidImage),
                         K=body.K, object_ids=inputs.parse_object_ids(body.object_ids),
                         max_detections=body.max_detections, min_confidence=body.min_confidence)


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
