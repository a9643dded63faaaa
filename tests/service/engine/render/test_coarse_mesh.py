"""The coarse mesh a browser draws outlines from: bounded faces, the same frame, the silhouette kept."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.engine.render.coarse_mesh import coarse_mesh


def test_a_small_mesh_comes_back_whole():
    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    coarse = coarse_mesh(box.vertices, box.faces, max_faces=100)
    assert coarse.cell == 0 and coarse.source_faces == 12
    assert np.array_equal(coarse.vertices[coarse.faces], box.vertices[box.faces])


@pytest.mark.parametrize("max_faces", [50, 400, 3000])
def test_a_dense_mesh_is_bounded_and_keeps_its_extent(max_faces):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=50.0)  # 20,480 faces
    coarse = coarse_mesh(sphere.vertices, sphere.faces, max_faces=max_faces)
    assert 0 < len(coarse.faces) <= max_faces and coarse.source_faces == len(sphere.faces)
    assert coarse.faces.min() >= 0 and coarse.faces.max() == len(coarse.vertices) - 1
    assert np.all(coarse.faces[:, 0] != coarse.faces[:, 1]) and np.all(coarse.faces[:, 1] != coarse.faces[:, 2])
    # every vertex is a mean of vertices within one cell, so the silhouette moves by less than a cell
    radii = np.linalg.norm(coarse.vertices, axis=1)
    assert radii.max() <= 50.0 + 1e-9 and radii.min() > 50.0 - coarse.cell


def test_a_larger_bound_gives_a_finer_grid():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=50.0)
    cells = [coarse_mesh(sphere.vertices, sphere.faces, max_faces=n).cell for n in (50, 400, 3000, 12000)]
    assert cells == sorted(cells, reverse=True) and len(set(cells)) == 4


def test_faces_are_unique_and_keep_their_winding():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    coarse = coarse_mesh(sphere.vertices, sphere.faces, max_faces=500)
    assert len(np.unique(np.sort(coarse.faces, axis=1), axis=0)) == len(coarse.faces)
    triangles = coarse.vertices[coarse.faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    outward = np.einsum("ij,ij->i", normals, triangles.mean(axis=1)) > 0
    assert outward.mean() > 0.95  # clustering can fold a few thin faces; the sphere's outward winding stays


def test_max_faces_must_be_positive():
    with pytest.raises(ValueError):
        coarse_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), max_faces=0)
