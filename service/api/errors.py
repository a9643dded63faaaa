"""Errors only the HTTP layer raises: authentication and content types (subclasses of the ``service.errors``
tree, so one handler maps every error to its status and shape)."""

from __future__ import annotations

from service.errors import InvalidInput, PosebankError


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


class PageNotFound(PosebankError):
    """A /ui path that is not one of the page's files."""

    code = "not_found"
    http_status = 404


class UnsupportedMediaType(InvalidInput):
    code = "unsupported_media_type"
    http_status = 415


def retry_after_seconds(error: PosebankError) -> int | None:
    """503s tell the client when to come back."""
    return 1 if error.http_status == 503 else None
