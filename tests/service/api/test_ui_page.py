"""The /ui page's files and headers (no browser): strict CSP, no inline script or style, same-origin calls only,
nothing served but the page's own files, kept out of the API schema."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient
from service_helpers import assert_error, make_settings

from service.api.routes.ui import CONTENT_SECURITY_POLICY, UI_DIR, page_files
from service.app import create_app


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    # no lifespan: the page's routes need neither the model nor the store
    return TestClient(create_app(make_settings(tmp_path_factory.mktemp("ui"))))


def _assert_security_headers(response) -> None:
    assert response.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["referrer-policy"] == "no-referrer"
    assert response.headers["x-frame-options"] == "DENY"


def test_the_csp_allows_no_inline_script_style_plugin_framing_or_other_origin():
    directives = dict(part.strip().split(" ", 1) for part in CONTENT_SECURITY_POLICY.split(";"))
    assert directives["script-src"] == "'self'" and directives["style-src"] == "'self'"
    assert directives["default-src"] == "'self'" and directives["connect-src"] == "'self'"
    assert directives["object-src"] == "'none'" and directives["frame-ancestors"] == "'none'"
    assert directives["base-uri"] == "'none'" and directives["img-src"] == "'self' blob: data:"
    assert "unsafe" not in CONTENT_SECURITY_POLICY


@pytest.mark.parametrize("path", ["/ui", "/ui/"])
def test_the_page_is_served_with_the_security_headers(client, path):
    response = client.get(path)
    assert response.status_code == 200 and response.headers["content-type"] == "text/html; charset=utf-8"
    _assert_security_headers(response)
    assert "<title>posebank</title>" in response.text


def test_every_file_the_page_references_is_served_with_its_type(client):
    html = (UI_DIR / "index.html").read_text()
    referenced = set(re.findall(r'(?:src|href)="/ui/([^"]+)"', html))
    for script in UI_DIR.glob("*.js"):
        referenced |= set(re.findall(r'from "/ui/([^"]+)"', script.read_text()))
    assert referenced == {"style.css", "app.js", "api.js", "draw.js"}
    types = {"css": "text/css; charset=utf-8", "js": "text/javascript; charset=utf-8"}
    for name in referenced:
        response = client.get(f"/ui/{name}")
        assert response.status_code == 200, name
        assert response.headers["content-type"] == types[name.rsplit(".", 1)[1]]
        _assert_security_headers(response)


@pytest.mark.parametrize("path", ["/ui/nope.js", "/ui/..%2Fapp.py", "/ui/%2E%2E", "/ui/index.html.bak"])
def test_nothing_but_the_pages_files_is_served(client, path):
    assert_error(client.get(path), 404, "not_found")


def test_no_inline_script_style_or_handler_and_no_other_origin():
    html = (UI_DIR / "index.html").read_text()
    for tag in re.findall(r"<script\b[^>]*>", html):
        assert re.search(r'\bsrc="/ui/', tag), tag  # every script is a file of the page
    assert not re.search(r"<script\b[^>]*>(?!</script>)", html)  # and has no body
    assert "<style" not in html and not re.search(r"\sstyle=", html)
    assert not re.search(r"\son[a-z]+=", html)  # no inline event handlers
    for path in page_files().values():
        text = path.read_text()
        assert not re.search(r"https?://", text), f"{path.name} names another origin"
        assert "localStorage.setItem" not in text, f"{path.name} keeps something beyond the tab"
        assert "innerHTML" not in text and "eval(" not in text, path.name


def test_the_page_is_not_in_the_api_schema(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert not [path for path in paths if path.startswith("/ui")]
