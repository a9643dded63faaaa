"""Render-and-compare refinement of a query's hypotheses (``refinement.refine_pose`` on each): the objects'
meshes, loaded once through a source and kept, and a render thread of the refinement's own."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from service.engine.geometry.rotations import rotmat_to_quat
from service.engine.pose.candidate import Candidate
from service.engine.pose.refinement import RefinementConfig, refine_pose
from service.engine.render.mesh import Mesh
from service.engine.render.renderer import RenderWorker

RENDER_MESHES_KEPT = 32  # meshes kept loaded (least recently used dropped)
MODEL_POINTS = 2000  # model vertices projected for the crops and the checks


class Refiner:
    """Refines candidates' poses against their object's mesh; thread-safe.

    Args:
        mesh_source: object id → the object's mesh (mm, centred, as its bank was rendered from), or None where
            it has none. None: every refinement is skipped ("no_mesh").
        render_backend: the GL backend of the refinement's own render thread, started at its first use.
    """

    def __init__(self, mesh_source: Callable[[str], Mesh | None] | None, render_backend: str = "egl"):
        self.mesh_source = mesh_source
        self.render_backend = render_backend
        self._meshes: OrderedDict[str, tuple[Mesh, np.ndarray]] = OrderedDict()
        self._worker: RenderWorker | None = None
        self._lock = threading.Lock()

    def refine(self, image: np.ndarray, K: np.ndarray | None, candidates: list[Candidate],
               config: RefinementConfig, hypotheses: int) -> None:
        """Refine the poses of the first ``hypotheses`` candidates of the best one's object by render-and-compare
        and put the one whose render agrees best with the image first among them. A candidate's ``refinement``
        says what happened; its pose changes only where the refinement rendered closer to the image than the
        coarse pose did (``pose_source`` "refined").

        ``candidates`` are changed in place. Needs K (the render is the camera's) and the object's mesh; without
        either every hypothesis is marked skipped. A tracker can pass a previous frame's pose as a candidate."""
        if not candidates:
            return
        best_object = candidates[0].object_id
        chosen = [c for c in candidates if c.object_id == best_object][:hypotheses]
        for candidate in candidates:
            candidate.refinement = {"status": "skipped", "reason": "not_a_hypothesis"}
        if K is None:
            for candidate in chosen:
                candidate.refinement = {"status": "skipped", "reason": "no_intrinsics"}
            return
        shape = self.mesh(best_object)
        if shape is None:
            for candidate in chosen:
                candidate.refinement = {"status": "skipped", "reason": "no_mesh"}
            return
        mesh, points = shape

        def render(R: np.ndarray, t: np.ndarray, camera: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
            result = self._renderer().render_views(mesh, R[None], t, camera, size, size)[0]
            return result.rgb, result.depth

        agreements = []
        for candidate in chosen:
            if candidate.translation_mm is None:
                candidate.refinement = {"status": "skipped", "reason": "no_intrinsics"}
                agreements.append(-np.inf)
                continue
            refined = refine_pose(image, K, candidate.R_m2c, candidate.translation_mm, points, render, config)
            candidate.refinement = {
                "status": "refined" if refined.refined else "kept", "reason": refined.reason,
                "coarse_pose_source": candidate.pose_source,
                "passes": refined.passes, "inliers": refined.inliers, "pairs": refined.pairs,
                "agreement": None if not np.isfinite(refined.agreement_after) else round(refined.agreement_after, 4),
                "agreement_before": None if not np.isfinite(refined.agreement_before)
                else round(refined.agreement_before, 4)}
            if refined.refined:
                candidate.R_m2c, candidate.translation_mm = refined.R_m2c, refined.t_m2c_mm
                candidate.quaternion = rotmat_to_quat(refined.R_m2c)
                candidate.pose_source = "refined"
            value = refined.agreement_after if refined.refined else refined.agreement_before
            agreements.append(value if np.isfinite(value) else -np.inf)
        if len(chosen) > 1:
            # the hypothesis that renders closest to the image leads; the others keep their order behind it
            winner = chosen[int(np.argmax(agreements))]
            if winner is not candidates[0]:
                candidates.remove(winner)
                candidates.insert(0, winner)

    def mesh(self, object_id: str) -> tuple[Mesh, np.ndarray] | None:
        """The object's mesh and up to ``MODEL_POINTS`` of its vertices, loaded once through ``mesh_source``
        and kept (least recently used dropped past ``RENDER_MESHES_KEPT``); None without a mesh."""
        with self._lock:
            kept = self._meshes.get(object_id)
            if kept is not None:
                self._meshes.move_to_end(object_id)
                return kept
        if self.mesh_source is None:
            return None
        mesh = self.mesh_source(object_id)
        if mesh is None:
            return None
        vertices = np.asarray(mesh.trimesh.vertices, np.float64)
        kept = (mesh, vertices[::max(1, len(vertices) // MODEL_POINTS)])
        with self._lock:
            self._meshes[object_id] = kept
            while len(self._meshes) > RENDER_MESHES_KEPT:
                self._meshes.popitem(last=False)
        return kept

    def forget(self, object_id: str) -> None:
        """Drop the object's kept mesh (it was removed, or its bank replaced)."""
        with self._lock:
            self._meshes.pop(object_id, None)

    def _renderer(self) -> RenderWorker:
        with self._lock:
            if self._worker is None:
                self._worker = RenderWorker(self.render_backend)
            return self._worker

    def close(self) -> None:
        """Stop the render thread, if one was started; idempotent."""
        with self._lock:
            worker, self._worker = self._worker, None
        if worker is not None:
            worker.close()
