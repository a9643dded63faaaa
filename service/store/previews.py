"""Template preview images on disk: one PNG per view (its in-plane-0 crop), written whole or not at all."""

from __future__ import annotations

import os
import shutil

import numpy as np

from service.store.files import DataLayout


def write_view_previews(layout: DataLayout, object_id: str, previews: np.ndarray) -> None:
    """(V, S, S, 3) RGB uint8 → one PNG per view in a staging folder, then renamed into place, so the folder
    is whole or absent."""
    import cv2

    final = layout.templates_dir(object_id)
    staging = final.with_name(final.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for view, rgb in enumerate(previews):
        ok, encoded = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
        if not ok:
            raise RuntimeError(f"could not encode the preview of view {view}")
        (staging / layout.view_preview_png(object_id, view).name).write_bytes(encoded.tobytes())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)


def template_png(layout: DataLayout, object_id: str, view: int, inplane_deg: float) -> bytes | None:
    """PNG bytes of a template: its view's preview, rotated by its in-plane angle about the centre (the
    framing is the rotated preview's, not the exact re-cropped box the bank embedded). None when the view's
    preview is not on disk."""
    import cv2

    from service.engine.templates import rotate_about

    path = layout.view_preview_png(object_id, view)
    if not path.is_file():
        return None
    if inplane_deg == 0:
        return path.read_bytes()
    preview = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if preview is None:
        raise RuntimeError(f"template preview {path} does not decode")
    rotated = rotate_about(preview, np.array(preview.shape[1::-1]) / 2.0, inplane_deg)
    ok, encoded = cv2.imencode(".png", rotated)
    if not ok:
        raise RuntimeError(f"could not encode template image of view {view}")
    return encoded.tobytes()
