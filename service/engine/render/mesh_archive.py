"""Multi-file meshes: a ``.zip`` holding one mesh (OBJ, glTF, GLB, PLY or STL) and the files it references
(MTL, textures, ``.bin`` buffers), read in memory, and the resolver that lets trimesh find those files.

Nothing is written to disk and no reference can leave the archive: member names that are absolute, climb
out with ``..``, are symlinks or are encrypted are refused outright, and a reference is looked up among the
members only, relative to the mesh's folder inside the archive. The archive is bounded before anything is
decompressed (member count, total declared size); ``zipfile`` never returns more than a member declares and
refuses one whose data does not match it (CRC), so a lying header cannot inflate past that bound.
"""

from __future__ import annotations

import io
import posixpath
import stat
import zipfile
import zlib
from dataclasses import dataclass

from trimesh.resolvers import Resolver

from service.errors import InvalidArchive

MESH_MEMBER_FORMATS = ("obj", "gltf", "glb", "ply", "stl")
MAX_MEMBERS = 256


@dataclass
class MeshArchive:
    """The members of an archive by normalised path, and which one is the mesh."""

    files: dict[str, bytes]
    main: str

    @property
    def main_format(self) -> str:
        return posixpath.splitext(self.main)[1].lower().lstrip(".")


def _member_name(info: zipfile.ZipInfo) -> str:
    """The member's path, normalised; InvalidArchive for one that could point outside the archive."""
    raw = info.filename.replace("\\", "/")
    if raw.startswith("/") or (len(raw) > 1 and raw[1] == ":"):
        raise InvalidArchive(f"archive member {info.filename!r} has an absolute path; only relative paths are allowed")
    name = posixpath.normpath(raw)
    if name == ".." or name.startswith("../"):
        raise InvalidArchive(f"archive member {info.filename!r} climbs out of the archive with '..'")
    if stat.S_ISLNK(info.external_attr >> 16):
        raise InvalidArchive(f"archive member {info.filename!r} is a symbolic link; links are not allowed")
    if info.flag_bits & 0x1:
        raise InvalidArchive(f"archive member {info.filename!r} is encrypted")
    return name


def read_mesh_archive(data: bytes, max_total_bytes: int, max_members: int = MAX_MEMBERS) -> MeshArchive:
    """Check and read a ``.zip`` mesh upload.

    Args:
        data: the archive's bytes.
        max_total_bytes: the most the members may add up to once decompressed.
        max_members: the most files it may hold.

    Raises:
        InvalidArchive: not a zip, an unsafe member, too many or too large members, no mesh or several.
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError) as exc:
        raise InvalidArchive(f"the .zip upload is not a readable zip archive: {exc}") from exc
    with archive:
        members = [info for info in archive.infolist() if not info.is_dir()]
        if len(members) > max_members:
            raise InvalidArchive(f"the archive holds {len(members)} files; the limit is {max_members}")
        declared = sum(info.file_size for info in members)
        if declared > max_total_bytes:
            raise InvalidArchive(f"the archive's files add up to {declared} bytes uncompressed; the limit is "
                                 f"{max_total_bytes}")
        files: dict[str, bytes] = {}
        for info in members:
            name = _member_name(info)
            if name in files:
                raise InvalidArchive(f"the archive holds {name!r} twice")
            files[name] = _read_bounded(archive, info)
    meshes = sorted(name for name in files if posixpath.splitext(name)[1].lower().lstrip(".") in MESH_MEMBER_FORMATS)
    if not meshes:
        raise InvalidArchive(f"the archive holds no mesh file ({', '.join('.' + f for f in MESH_MEMBER_FORMATS)}); "
                             f"it has {sorted(files)[:10]}")
    if len(meshes) > 1:
        raise InvalidArchive(f"the archive holds {len(meshes)} mesh files ({', '.join(meshes[:10])}); upload one "
                             f"mesh per object, with the files it references")
    return MeshArchive(files, meshes[0])


def _read_bounded(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    """A member's bytes: at most its declared size (``zipfile`` stops there), InvalidArchive if unreadable."""
    try:
        return archive.read(info)
    except (zipfile.BadZipFile, NotImplementedError, RuntimeError, EOFError, OSError, zlib.error) as exc:
        raise InvalidArchive(f"archive member {info.filename!r} cannot be read: {exc}") from exc


class ArchiveResolver(Resolver):
    """trimesh's view of the files that came with a mesh: members of an archive, or none for a single file.

    ``get`` finds a reference relative to ``folder`` (the mesh's folder in the archive) among ``files`` only,
    else the one member with the same file name; a name that is in neither raises KeyError (trimesh then loads
    without it) and is remembered in ``missing``. Nothing outside ``files`` is ever read.
    """

    def __init__(self, files: dict[str, bytes] | None = None, folder: str = "", missing: list[str] | None = None):
        self.files = files or {}
        self.folder = folder
        self.missing = [] if missing is None else missing

    def _path(self, name) -> str | None:
        if name is None:
            return None
        if isinstance(name, bytes):
            name = name.decode("utf-8", "replace")
        name = str(name).replace("\\", "/").strip()
        if name.startswith("/"):
            return None
        path = posixpath.normpath(posixpath.join(self.folder, name))
        return None if path == ".." or path.startswith("../") else path

    def get(self, key):
        path = self._path(key)
        if path is not None and path in self.files:
            return self.files[path]
        # Exporters often write their own absolute paths or folders: a member with the same file name, if it
        # is the only one, is what was meant. Only members are ever returned.
        wanted = posixpath.basename(str(key or "").replace("\\", "/"))
        same_name = [name for name in self.files if posixpath.basename(name) == wanted]
        if wanted and len(same_name) == 1:
            return self.files[same_name[0]]
        if key is not None and str(key) not in self.missing:
            self.missing.append(str(key))
        raise KeyError(key)

    def write(self, name: str, data) -> None:
        raise InvalidArchive("mesh references are read-only")

    def namespaced(self, namespace: str) -> ArchiveResolver:
        return ArchiveResolver(self.files, posixpath.normpath(posixpath.join(self.folder, namespace)), self.missing)

    def keys(self):
        return iter(self.files)
