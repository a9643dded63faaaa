"""The /ui page in headless Chromium (Debian's ``chromium``, driven by Playwright) against a real ``posebank serve``:
register an LM-O mesh through the page and watch it build, pose an LM-O frame with a box dragged on it and see
the outline drawn where the object is, and read the API's message for bad files and credentials.

Screenshots of both views go to this test's output folder (and to ``POSEBANK_UI_SCREENSHOT_DIR`` when set, which
is how ``docs/ui-pose.png`` and ``docs/ui-objects.png`` were made).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from service_helpers import AUTH, LMO_DIR, free_port, start_server, stop_server

pytestmark = pytest.mark.slow

CHROMIUM = Path(os.environ.get("POSEBANK_TEST_CHROMIUM", "/usr/bin/chromium"))
SCENE = LMO_DIR / "test" / "000002"
IMAGE_ID = "3"  # the can (obj 5) is 96 % visible and stands clear of the driller
CAN, APE = 5, 1
TOKEN = AUTH["Authorization"].removeprefix("Bearer ")
# The outline colour draw.js strokes with (#ffeb3b).
OUTLINE_RGB = (255, 235, 59)


@pytest.fixture(scope="module")
def browser() -> Iterator:
    """Headless Chromium; a missing browser or Playwright fails (scripts/setup.sh installs both), never skips."""
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: the browser tests need Debian's chromium; run `bash scripts/setup.sh` "
                    "(apt-get install chromium), or point POSEBANK_TEST_CHROMIUM at a Chromium binary")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as error:
        pytest.fail(f"Playwright for Python is missing ({error}): run `bash scripts/setup.sh` (the dev extra)")
    with sync_playwright() as playwright:
        # --no-sandbox: Chromium's sandbox refuses to start as root, as CI and this machine run the tests.
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                              args=["--no-sandbox", "--disable-gpu"])
        yield instance
        instance.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[str]:
    folder = tmp_path_factory.mktemp("ui_server")
    port, log_path = free_port(), folder / "server.log"
    process = start_server(folder / "data", port, log_path)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        stop_server(process, log_path)


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ui_screenshots")


@pytest.fixture
def page(browser, server):
    """A fresh tab on the page; any script error or CSP violation fails the test at teardown."""
    context = browser.new_context(viewport={"width": 1360, "height": 900}, base_url=server)
    tab = context.new_page()
    # Playwright's 30 s default is too short for a 2-core machine running the suite (one wait timed out there)
    tab.set_default_timeout(90_000)
    problems: list[str] = []
    tab.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    tab.on("console", lambda message: problems.append(f"console: {message.text}")
           if message.type == "error" and "Content Security Policy" in message.text else None)
    yield tab
    context.close()
    assert not problems, problems


def _save(page, screenshots: Path, name: str) -> Path:
    path = screenshots / name
    page.screenshot(path=str(path), full_page=True)
    target = os.environ.get("POSEBANK_UI_SCREENSHOT_DIR")
    if target:
        shutil.copy(path, Path(target) / name)
    return path


def _enter_token(page, token: str = TOKEN) -> None:
    page.fill("#admin-token", token)
    page.press("#admin-token", "Tab")  # "change" fires on blur


def _object_row(page, name: str):
    return page.locator("#objects-table tbody tr", has=page.locator("td", has_text=name))


def test_register_a_mesh_watch_it_build_see_its_templates_and_delete_it(page, server, screenshots):
    page.goto("/ui#objects")
    page.wait_for_selector("#view-objects:not([hidden])")
    _enter_token(page)
    page.set_input_files("#mesh-file", str(LMO_DIR / "models" / f"obj_{APE:06d}.ply"))
    assert page.input_value("#mesh-name") == f"obj_{APE:06d}"  # the file's stem is offered as the name
    page.fill("#mesh-name", "ape")
    page.select_option("#mesh-units", "mm")
    page.fill("#mesh-views", "upper-0")  # 16 templates: seconds to build
    page.fill("#mesh-inplane", "360")
    page.click("#register-submit")
    page.wait_for_selector("#objects-message.ok")
    assert "registered" in page.text_content("#objects-message")

    row = _object_row(page, "ape")
    seen = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        status = row.locator("td").nth(2).text_content()
        percent = row.locator("td").nth(3).text_content().strip()
        if not seen or seen[-1] != (status, percent):
            seen.append((status, percent))
        if status in ("ready", "failed"):
            break
        time.sleep(0.1)
    assert seen[-1] == ("ready", "100 %"), seen
    assert any(status in ("queued", "rendering", "embedding") for status, _ in seen), seen  # the build was watched
    assert row.locator("td").nth(4).text_content().startswith("16 (upper-0")

    row.locator("button", has_text="Templates").click()
    page.wait_for_function("() => { const imgs = [...document.querySelectorAll('#gallery-images img')];"
                           " return imgs.length === 16 && imgs.every((i) => i.complete && i.naturalWidth === 224); }")
    assert page.text_content("#gallery-title") == "ape: 16 of 16 templates"
    _save(page, screenshots, "ui-objects.png")

    page.once("dialog", lambda dialog: dialog.accept())
    row.locator("button", has_text="Delete").click()
    page.wait_for_function("() => document.querySelector('#objects-message').textContent === 'deleted ape'")
    page.wait_for_function("() => document.querySelectorAll('#objects-table tbody tr').length === 0")
    # The empty table's hint must not replace the message of the delete that emptied it.
    assert page.text_content("#objects-message") == "deleted ape"
    objects = httpx.get(f"{server}/objects", headers=AUTH).json()["objects"]
    assert "ape" not in [o["name"] for o in objects]


def _register_can(server: str) -> str:
    mesh = LMO_DIR / "models" / f"obj_{CAN:06d}.ply"
    with httpx.Client(base_url=server, timeout=60) as client:
        response = client.post("/objects", headers=AUTH, data={"name": "can", "views": "upper-1",
                                                               "inplane_step_deg": "360"},
                               files={"mesh": (mesh.name, mesh.read_bytes())})
        assert response.status_code == 202, response.text
        object_id = response.json()["id"]
        deadline = time.monotonic() + 120
        while (status := client.get(f"/objects/{object_id}", headers=AUTH).json()["status"]) != "ready":
            assert status != "failed" and time.monotonic() < deadline, status
            time.sleep(0.2)
    return object_id


def _drag_box(page, box: list[float]) -> None:
    """Drag ``box`` (image pixels) on the image canvas, as a user does with the mouse."""
    rect = page.locator("#image-canvas").bounding_box()
    width = page.evaluate("() => document.querySelector('#image-canvas').width")
    scale = rect["width"] / width
    x0, y0 = rect["x"] + box[0] * scale, rect["y"] + box[1] * scale
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x0 + box[2] * scale / 2, y0 + box[3] * scale / 2, steps=4)
    page.mouse.move(x0 + box[2] * scale, y0 + box[3] * scale, steps=4)
    page.mouse.up()


_OUTLINE_PIXELS = """([x0, y0, x1, y1, rgb]) => {
  const canvas = document.querySelector('#image-canvas');
  const data = canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data;
  let inside = 0, outside = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (Math.abs(data[i] - rgb[0]) + Math.abs(data[i + 1] - rgb[1]) + Math.abs(data[i + 2] - rgb[2]) > 30) continue;
    const x = (i / 4) % canvas.width, y = Math.floor(i / 4 / canvas.width);
    if (x >= x0 && x <= x1 && y >= y0 && y <= y1) inside++; else outside++;
  }
  return [inside, outside];
}"""


def test_pose_an_lmo_frame_with_a_dragged_box_draws_the_outline_on_the_object(page, server, screenshots):
    can_id = _register_can(server)
    info = json.loads((SCENE / "scene_gt_info.json").read_text())[IMAGE_ID]
    gt = json.loads((SCENE / "scene_gt.json").read_text())[IMAGE_ID]
    box = info[next(i for i, g in enumerate(gt) if g["obj_id"] == CAN)]["bbox_obj"]
    K = json.loads((SCENE / "scene_camera.json").read_text())[IMAGE_ID]["cam_K"]
    image = SCENE / "rgb" / f"{int(IMAGE_ID):06d}.png"

    page.goto("/ui")
    _enter_token(page)
    page.set_input_files("#image-file", str(image))
    page.wait_for_function("() => document.querySelector('#image-canvas').width === 640")
    _drag_box(page, box)
    dragged = [int(v) for v in page.input_value("#bbox").split(",")]
    assert all(abs(a - b) <= 2 for a, b in zip(dragged, box)), (dragged, box)
    rect = page.locator("#image-canvas").bounding_box()
    page.mouse.click(rect["x"] + 20, rect["y"] + 20)  # a click is not a box: the dragged one stays
    assert [int(v) for v in page.input_value("#bbox").split(",")] == dragged
    page.fill("#bbox", ",".join(map(str, box)))  # typed, as a user corrects a box
    page.fill("#K", ",".join(map(str, K)))
    page.press("#K", "Tab")
    page.locator(f"#object-choices input[value='{can_id}']").check()  # the subset: the can only
    assert page.input_value("#object-ids") == can_id
    page.fill("#top-k", "3")
    page.click("#pose-submit")
    page.wait_for_selector("#pose-message.ok", timeout=60_000)
    assert page.text_content("#pose-message").startswith("can: score ")

    page.wait_for_function("() => document.querySelector('#overlay-note').textContent.includes('projected with K')")
    note = page.text_content("#overlay-note")
    assert "axes only" not in note, note  # the outline was drawn (the token lets the page read the mesh)
    page.wait_for_function("() => { const i = document.querySelector('#template-image');"
                           " return i.complete && i.naturalWidth === 224; }")
    rows = page.locator("#candidates tbody tr")
    assert rows.count() == 3  # top_k 3, all of the chosen subset
    assert [rows.nth(i).locator("td").nth(1).text_content() for i in range(3)] == ["can"] * 3
    timing = page.text_content("#timing")
    assert "round trip (this browser)" in timing and "total" in timing

    # the outline lies on the can: nearly all its pixels within the GT box grown by a quarter of its size
    x, y, w, h = box
    grow = 0.25 * max(w, h)
    inside, outside = page.evaluate(_OUTLINE_PIXELS, [x - grow, y - grow, x + w + grow, y + h + grow,
                                                      list(OUTLINE_RGB)])
    assert inside > 100 and outside <= 0.05 * inside, (inside, outside)
    _save(page, screenshots, "ui-pose.png")

    # a box on the table beside the objects: the service's real "no match" (confidence below min_confidence)
    page.fill("#bbox", "20,20,60,91")
    page.click("#pose-submit")
    page.wait_for_function("() => document.querySelector('#pose-message').textContent.startsWith('no match')")
    assert "below min_confidence 0.500" in page.text_content("#pose-message")
    assert page.text_content("#overlay-note") == "no match: nothing to draw"
    assert "boxes tried7" in page.text_content("#answer")  # unsure at every box: 3 scales and 4 shifts, all tried
    page.uncheck("#box-search")  # the box as given only
    page.click("#pose-submit")
    page.wait_for_function("() => document.querySelector('#answer').textContent.includes('boxes tried1')")
    page.check("#box-search")

    # K is remembered for the tab's session; the token is not written to localStorage
    page.reload()
    assert page.input_value("#K") == ",".join(map(str, K))
    assert page.evaluate("() => localStorage.length") == 0

    # without K the rotation is in the crop frame: the outline is fitted to the box, at its centre
    page.set_input_files("#image-file", str(image))
    page.wait_for_function("() => document.querySelector('#image-canvas').width === 640")
    page.fill("#bbox", ",".join(map(str, box)))
    page.fill("#K", "")
    page.click("#pose-submit")
    page.wait_for_function("() => document.querySelector('#overlay-note').textContent.includes('crop frame')")
    assert "axes only" not in page.text_content("#overlay-note")
    assert page.text_content("#answer").count("crop") == 1  # the rotation frame
    grow = 2  # the outline's line width
    inside, outside = page.evaluate(_OUTLINE_PIXELS, [x - grow, y - grow, x + w + grow, y + h + grow,
                                                      list(OUTLINE_RGB)])
    assert inside > 100 and outside <= 0.01 * inside, (inside, outside)

    # with no admin token the page cannot read the mesh: axes only, and it says why
    _enter_token(page, "")
    page.wait_for_function("() => document.querySelector('#overlay-note').textContent.includes('axes only')")
    assert "enter the admin token" in page.text_content("#overlay-note")
    assert page.evaluate(_OUTLINE_PIXELS, [0, 0, 640, 480, list(OUTLINE_RGB)]) == [0, 0]


def test_bad_files_and_credentials_show_the_apis_message(page, server):
    page.goto("/ui")
    page.set_input_files("#image-file", files=[{"name": "frame.png", "mimeType": "image/png",
                                                "buffer": b"this is not a PNG"}])
    page.click("#pose-submit")
    page.wait_for_selector("#pose-message.error")
    with httpx.Client(base_url=server) as client:
        expected = client.post("/pose", files={"image": ("frame.png", b"this is not a PNG", "image/png")})
    assert expected.status_code in (409, 422), expected.text
    error = expected.json()["error"]
    assert page.text_content("#pose-message").startswith(f"{expected.status_code} {error['code']}: {error['message']}")

    # a dropped file is taken as a chosen one
    page.goto("/ui")
    page.evaluate("""() => {
      const transfer = new DataTransfer();
      transfer.items.add(new File(['not an image either'], 'dropped.png', {type: 'image/png'}));
      document.querySelector('#drop-zone').dispatchEvent(new DragEvent('drop', {dataTransfer: transfer, bubbles: true}));
    }""")
    page.click("#pose-submit")
    page.wait_for_selector("#pose-message.error")
    assert page.text_content("#pose-message").startswith(f"{expected.status_code} {error['code']}: ")

    page.goto("/ui#objects")
    assert "enter the admin token" in page.text_content("#objects-message")
    _enter_token(page, "wrong-token")
    page.wait_for_selector("#objects-message.error")
    assert page.text_content("#objects-message").startswith("403 forbidden: wrong admin token")

    _enter_token(page)
    page.set_input_files("#mesh-file", files=[{"name": "broken.ply", "mimeType": "application/octet-stream",
                                               "buffer": b"ply\nthis is not really a ply file\n" * 10}])
    page.fill("#mesh-name", "broken")
    page.click("#register-submit")
    page.wait_for_selector("#objects-message.error")
    message = page.text_content("#objects-message")
    assert message.startswith("422 ") and "broken" not in page.text_content("#objects-table")
    assert TOKEN not in page.url and page.evaluate("() => localStorage.length") == 0


def test_a_failed_build_shows_its_reason(page):
    """A build that failed (the objects list is stood in for: a real build fails only on a broken renderer)."""
    failed = {"id": "b" * 32, "name": "unlucky", "status": "failed", "reason": "render failed: GL context lost",
              "progress": 0.5, "template_count": 0, "views": "upper-0", "inplane_step_deg": 360.0, "units": "mm",
              "mesh": None, "warnings": [], "job": "c" * 32, "created_at": 0.0, "updated_at": 0.0}
    page.route("**/objects", lambda route: route.fulfill(status=200, json={"objects": [failed]}))
    page.goto("/ui#objects")
    _enter_token(page)
    row = _object_row(page, "unlucky")
    row.wait_for()
    cells = row.locator("td")
    assert cells.nth(2).text_content() == "failed" and cells.nth(2).get_attribute("class") == "status-failed"
    assert cells.nth(3).text_content().strip() == "50 %"
    assert cells.nth(6).text_content() == "render failed: GL context lost"
    assert row.locator("button", has_text="Templates").count() == 0  # a failed object has no templates


def test_a_no_match_answer_and_confidence_are_shown(page):
    """A "no match" answer (``object_id`` null) with a candidate's ``confidence``, stood in for here so that its
    every field is known; the pose test gets a real one from a box on the table."""
    rotation = {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "quaternion": [1, 0, 0, 0], "frame": "crop"}
    candidate = {"object_id": "a" * 32, "object_name": "can", "score": 0.21, "confidence": 0.04,
                 "rotation": rotation, "translation_mm": None, "template_index": 4}
    answer = {"object_id": None, "object_name": None, "score": None, "confidence": None, "rotation": None,
              "translation_mm": None, "template_index": None, "min_confidence": 0.5, "candidates": [candidate],
              "model": {"name": "m", "hash": "0" * 64}, "timing_ms": {"total": 1.5}}
    page.route("**/pose", lambda route: route.fulfill(status=200, json=answer))
    page.goto("/ui")
    page.set_input_files("#image-file", str(SCENE / "rgb" / f"{int(IMAGE_ID):06d}.png"))
    page.wait_for_function("() => document.querySelector('#image-canvas').width === 640")
    page.fill("#bbox", "376,226,60,91")
    page.click("#pose-submit")
    page.wait_for_selector("#pose-message.ok")
    assert page.text_content("#pose-message") == ("no match: the best candidate's confidence 0.040 is below "
                                                   "min_confidence 0.500")
    assert page.text_content("#overlay-note") == "no match: nothing to draw"
    assert page.text_content("#template-caption") == "no match"
    cells = [cell.text_content() for cell in page.locator("#candidates tbody tr td").all()]
    assert cells[:5] == ["1", "can", "0.210", "0.040", "4"], cells
    page.locator("#candidates tbody tr").first.click()  # a candidate of a no-match answer can still be drawn
    page.wait_for_function("() => document.querySelector('#overlay-note').textContent.startsWith('can, template 4')")


def test_without_a_box_every_detection_is_outlined(page):
    """No box drawn: the page asks /detect too and outlines each detection (stood-in answers, every field
    known), in the detections' colour at their boxes' edges and nowhere else."""
    rotation = {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "quaternion": [1, 0, 0, 0], "frame": "crop"}
    candidate = {"object_id": "a" * 32, "object_name": "can", "score": 0.21, "confidence": 0.9,
                 "rotation": rotation, "translation_mm": None, "template_index": 4, "pose_source": "templates"}
    answer = {**candidate, "min_confidence": 0.5, "boxes_tried": 1, "candidates": [candidate],
              "model": {"name": "m", "hash": "0" * 64}, "timing_ms": {"total": 1.5}}
    detection = {key: candidate[key] for key in ("object_id", "object_name", "score", "confidence", "rotation",
                                                 "translation_mm", "template_index", "pose_source")}
    detections = {"detections": [{**detection, "bbox": [100, 120, 80, 60], "proposal": 0.8},
                                 {**detection, "object_name": "ape", "bbox": [400, 300, 50, 40], "proposal": 0.6}],
                  "min_confidence": 0.5, "proposals": 8, "model": {"name": "m", "hash": "0" * 64},
                  "timing_ms": {"total": 9.0}}
    asked = []
    page.route("**/pose", lambda route: route.fulfill(status=200, json=answer))
    page.route("**/detect", lambda route: (asked.append(route.request.url), route.fulfill(status=200, json=detections)))
    page.goto("/ui")
    page.set_input_files("#image-file", str(SCENE / "rgb" / f"{int(IMAGE_ID):06d}.png"))
    page.wait_for_function("() => document.querySelector('#image-canvas').width === 640")
    page.click("#pose-submit")
    page.wait_for_selector("#pose-message.ok")
    assert len(asked) == 1

    def pixel(x: int, y: int) -> list[int]:
        return page.evaluate(f"() => Array.from(document.querySelector('#image-canvas').getContext('2d')"
                             f".getImageData({x}, {y}, 1, 1).data)")

    def yellow(x: int, y: int) -> bool:  # the outline's #ffd400, blended where the line covers part of a pixel
        r, g, b, _ = pixel(x, y)
        return r > 180 and g > 140 and b < 60 and r > b + 150

    assert yellow(140, 120) and yellow(100, 150)  # the first box's top and left edges
    assert yellow(425, 340)  # the second box's bottom edge
    assert not yellow(140, 150) and not yellow(300, 250)  # inside a box, and away from both: the image
