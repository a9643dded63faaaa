"""Every on-disk path of the service, in one place: ``data_dir/objects/<id>/{mesh.<ext>, bank.npz, templates/}``.

Object ids are server-made uuid hex and mesh extensions come from a whitelist, so no user-supplied text
ever becomes part of a path; ``object_dir`` re-checks the id shape anyway.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

# The mesh file formats the service reads (service.engine.render.mesh loads them), and so the extensions a stored mesh
# may have.
SUPPORTED_FORMATS = ("ply", "obj", "stl", "glb", "gltf")
MESH_EXTENSIONS: tuple[str, ...] = (*SUPPORTED_FORMATS, "zip")  # a zip: one mesh and the files it references
_OBJECT_ID = re.compile(r"^[0-9a-f]{32}$")


def is_object_id(text: str) -> bool:
    return bool(_OBJECT_ID.match(text))


class DataLayout:
    def __init__(self, data_dir: Path):
        self.data_dir = Path(data_dir)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "posebank.sqlite3"

    @property
    def objects_dir(self) -> Path:
        return self.data_dir / "objects"

    def ensure(self) -> None:
        self.objects_dir.mkdir(parents=True, exist_ok=True)

    def object_dir(self, object_id: str) -> Path:
        if not is_object_id(object_id):
            raise ValueError(f"not an object id: {object_id!r}")
        return self.objects_dir / object_id

    def mesh_path(self, object_id: str, ext: str) -> Path:
        if ext not in MESH_EXTENSIONS:
            raise ValueError(f"mesh extension {ext!r} not in {MESH_EXTENSIONS}")
        return self.object_dir(object_id) / f"mesh.{ext}"

    def bank_path(self, object_id: str) -> Path:
        return self.object_dir(object_id) / "bank.npz"

    def templates_dir(self, object_id: str) -> Path:
        return self.object_dir(object_id) / "templates"

    def view_preview_png(self, object_id: str, view: int) -> Path:
        """The in-plane-0 template crop of one view (other in-plane templates are rotations of it)."""
        return self.templates_dir(object_id) / f"view_{int(view):05d}.png"

    def remove_object(self, object_id: str) -> None:
        shutil.rmtree(self.object_dir(object_id), ignore_errors=True)
