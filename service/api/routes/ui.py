"""The web page at /ui: its static files (``service/ui``, shipped as package data) with strict security headers.

The page is plain ES modules and CSS, no build step; it calls the API on the same origin only. It is kept out
of the OpenAPI document: it is a client of the API, not part of it.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import Response

from service.api.errors import PageNotFound

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
_MEDIA_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}
# No inline script or style, no plugins, no framing, no other origin: the page needs its own files, the
# images it makes (blob:, data:) and same-origin API calls.
CONTENT_SECURITY_POLICY = ("default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
                           "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
                           "frame-ancestors 'none'")
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cache-Control": "no-cache",  # revalidate, so a new release's page and script arrive together
}

router = APIRouter(include_in_schema=False)


def page_files() -> dict[str, Path]:
    """The files /ui serves, by name: those in ``UI_DIR`` with a known type (nothing else is reachable)."""
    return {path.name: path for path in sorted(UI_DIR.iterdir())
            if path.is_file() and path.suffix in _MEDIA_TYPES}


def _file_response(name: str) -> Response:
    path = page_files().get(name)
    if path is None:
        raise PageNotFound(f"/ui/{name} is not a file of the page")
    return Response(path.read_bytes(), media_type=_MEDIA_TYPES[path.suffix], headers=SECURITY_HEADERS)


@router.get("/ui")
@router.get("/ui/")
def ui_page() -> Response:
    return _file_response("index.html")


@router.get("/ui/{name}")
def ui_file(name: str) -> Response:
    return _file_response(name)
