"""A coarse copy of a mesh for drawing its outline in a browser: at most a given number of faces, by vertex
clustering on a grid (every vertex moves to the mean of its grid cell; faces that collapse are dropped).

Clustering keeps the silhouette to about one cell (reported as ``cell_mm``), needs nothing beyond numpy, and
is deterministic; it does not keep the mesh manifold, which a drawn outline does not need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The finest clustering grid tried, in cells along the mesh's longest side.
_MAX_CELLS = 256


@dataclass(frozen=True)
class CoarseMesh:
    vertices: np.ndarray  # (N, 3) float64, the input's frame and units
    faces: np.ndarray  # (M, 3) int64 indices into vertices, M <= the requested maximum
    cell: float  # the clustering grid's cell size (0 when the input was already small enough)
    source_faces: int  # the input's face count


def coarse_mesh(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> CoarseMesh:
    """``vertices`` (N, 3) and ``faces`` (M, 3) reduced to at most ``max_faces`` faces (>= 1).

    A mesh already within the bound comes back as is (unreferenced vertices dropped). Otherwise the finest
    grid (bisected over 1.._MAX_CELLS cells along the longest side) whose clustered mesh fits is used; one
    cell leaves no face, so a grid always fits."""
    if max_faces < 1:
        raise ValueError(f"max_faces must be >= 1, got {max_faces}")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) <= max_faces:
        return _compact(vertices, faces, cell=0.0, source_faces=len(faces))
    low = vertices.min(axis=0)
    # A hair over the span, so that the farthest vertex still falls in the last cell.
    span = float((vertices.max(axis=0) - low).max()) * (1 + 1e-9) or 1.0
    fits, too_fine = 1, _MAX_CELLS + 1
    best = _cluster(vertices, faces, low, span / fits)
    while too_fine - fits > 1:
        cells = (fits + too_fine) // 2
        clustered = _cluster(vertices, faces, low, span / cells)
        if len(clustered[1]) <= max_faces:
            fits, best = cells, clustered
        else:
            too_fine = cells
    return _compact(*best, cell=span / fits, source_faces=len(faces))


def _cluster(vertices: np.ndarray, faces: np.ndarray, low: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    # At most _MAX_CELLS cells a side, so one integer names a cell.
    cell_xyz = np.clip(np.floor((vertices - low) / cell).astype(np.int64), 0, _MAX_CELLS - 1)
    keys = (cell_xyz[:, 0] * _MAX_CELLS + cell_xyz[:, 1]) * _MAX_CELLS + cell_xyz[:, 2]
    _, cluster_of, counts = np.unique(keys, return_inverse=True, return_counts=True)
    cluster_of = cluster_of.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, cluster_of, vertices)
    centres = sums / counts[:, None]
    mapped = cluster_of[faces]
    keep = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    mapped = mapped[keep]
    # One face per vertex triple, whatever its order; the first one's winding is kept.
    ordered = np.sort(mapped, axis=1)
    n = np.int64(len(counts))  # at most the vertex count, so n**3 fits an int64 for any mesh load_mesh allows
    _, first = np.unique((ordered[:, 0] * n + ordered[:, 1]) * n + ordered[:, 2], return_index=True)
    return centres, mapped[np.sort(first)]


def _compact(vertices: np.ndarray, faces: np.ndarray, cell: float, source_faces: int) -> CoarseMesh:
    used, remapped = np.unique(faces.reshape(-1), return_inverse=True)
    return CoarseMesh(vertices=vertices[used], faces=remapped.reshape(-1, 3).astype(np.int64), cell=cell,
                      source_faces=source_faces)
