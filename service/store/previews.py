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


def view_preview(layout: DataLayout, object_id: str, view: int) -> bytes | None:
    """PNG bytes of a view's preview (its in-plane-0 template crop), or None when it is not on disk."""
    path = layout.view_preview_png(object_id, view)
    return path.read_bytes() if path.is_file() else None
