"""API-level error types (subclasses of the ``service.errors`` tree, so one handler maps them all)."""

from __future__ import annotations

from service.errors import InvalidInput, NoObjects, Overloaded, PayloadTooLarge, PosebankError


class InvalidImage(InvalidInput):
    code = "invalid_image"


class ImageTooLarge(PayloadTooLarge):
    """More pixels than ``Settings.max_image_pixels`` (found from the header, before decoding)."""

    code = "image_too_large"


class InvalidBBox(InvalidInput):
    code = "invalid_bbox"


class InvalidIntrinsics(InvalidInput):
    code = "invalid_intrinsics"


class InvalidMask(InvalidInput):
    code = "invalid_mask"


class ObjectNotReady(NoObjects):
    code = "object_not_ready"


class Unauthorized(PosebankError):
    code = "unauthorized"
    http_status = 401


class Forbidden(PosebankError):
    code = "forbidden"
    http_status = 403


class AdminDisabled(PosebankError):
    """No admin token configured: the admin API is off rather than open to anyone."""

    code = "admin_disabled"
    http_status = 403


class QueueFull(Overloaded):
    code = "job_queue_full"


def retry_after_seconds(error: PosebankError) -> int | None:
    """503s tell the client when to come back."""
    return 1 if error.http_status == 503 else None


class UnsupportedMediaType(InvalidInput):
    code = "unsupported_media_type"
    http_status = 415
