"""Offscreen rendering of a Mesh at OpenCV poses: RGB, depth (mm) and mask, with pyrender.

Backends: "egl" (default) and "osmesa". PyOpenGL fixes its platform when it is first imported, so the
first backend chosen in a process wins (``PYOPENGL_PLATFORM`` is set from it and pyrender is imported
lazily afterwards); asking for the other one later raises RenderError. If EGL cannot create a context
(probed once, in a child process, because a failed EGL import cannot be undone in this one) the
process falls back to OSMesa with a logged warning.

Frames: poses are object→camera in OpenCV axes (x right, y down, z forward). The GL camera sits at
the identity looking down −z with y up, so the object's node pose is ``diag(1, −1, −1, 1) @ T_m2c``.
Pixel convention: OpenCV (pixel (u, v) has its centre at integer u, v); GL pixel centres are at
i + 0.5, so the principal point is shifted by half a pixel when handed to pyrender.

Threads: a ``Renderer`` belongs to one thread at a time. ``RenderWorker`` owns one in a dedicated
thread and is safe to call from anywhere (EGL contexts cannot move between threads, and deleting an
EGL renderer the pyrender way terminates the display shared by every other renderer).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import queue
import subprocess
import sys
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.engine.checks import check_shape
from service.engine.render.mesh import Mesh
from service.errors import RenderError

log = logging.getLogger(__name__)

BACKENDS = ("egl", "osmesa")
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_AMBIENT = 0.25
# (direction the light travels in GL camera axes, intensity): a key from the upper left of the
# camera, a weaker fill from the right, and a dim one from below so no side of an untextured object
# is flat black.
_CAMERA_LIGHTS = (((0.35, -0.45, -1.0), 2.2), ((-0.7, 0.1, -1.0), 0.8), ((0.1, 0.8, -0.6), 0.4))


@dataclass(frozen=True)
class LightRig:
    """Camera-fixed lighting: an ambient level and directional lights as (direction the light travels in GL
    camera axes, intensity, RGB colour). Templates always use ``DEFAULT_RIG``; other rigs exist so that
    training queries need not share the templates' shading (``model_export.data``)."""

    ambient: float
    lights: tuple[tuple[tuple[float, float, float], float, tuple[float, float, float]], ...]


DEFAULT_RIG = LightRig(_AMBIENT, tuple((d, i, (1.0, 1.0, 1.0)) for d, i in _CAMERA_LIGHTS))
# Bumped whenever the same mesh, pose and lights render to other pixels: stored in every bank's meta and part of
# every cache key of renders (evaluation banks, synthetic banks and queries, training data), so nothing rendered
# by an older renderer is reused as if current. 2: vertex and face colours decoded from sRGB (_OUTPUT_GAMMA).
RENDERER_VERSION = 2
_OUTPUT_GAMMA = 2.2  # pyrender's fragment shader writes colour ** (1 / 2.2)
_UNUSED_LIGHT = ((0.0, 0.0, -1.0), 0.0, (1.0, 1.0, 1.0))  # fills a rig with fewer lights than the scene holds
# Mesh nodes kept uploaded per Renderer; switching between this many objects costs no re-upload.
_MESH_CACHE_SIZE = 8
_EGL_PROBE_TIMEOUT_S = 120

_backend_lock = threading.Lock()
_active_backend: str | None = None
_egl_fell_back = False


@dataclass
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8, black background.
        depth: (H, W) float32, millimetres along the camera z axis, 0 where background.
        mask: (H, W) bool, ``depth > 0``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def active_backend() -> str | None:
    """The backend this process renders with, or None before the first Renderer."""
    return _active_backend


def select_backend(requested: str) -> str:
    """Fix the process's GL backend (first call wins) and return the one actually in use.

    Raises:
        RenderError: unknown backend, or a different backend than the one already in use.
    """
    global _active_backend, _egl_fell_back
    if requested not in BACKENDS:
        raise RenderError(f"render backend must be one of {list(BACKENDS)}, got {requested!r}")
    with _backend_lock:
        if _active_backend is None:
            _active_backend = _first_backend(requested)
            _egl_fell_back = requested == "egl" and _active_backend != "egl"
            os.environ["PYOPENGL_PLATFORM"] = _active_backend
        if requested != _active_backend and not (requested == "egl" and _egl_fell_back):
            raise RenderError(
                f"render backend {requested!r} requested, but this process already renders with "
                f"{_active_backend!r}; the backend is fixed per process by the first Renderer "
                "(PyOpenGL binds its platform at import)"
            )
        return _active_backend


def _first_backend(requested: str) -> str:
    if "OpenGL" in sys.modules:
        fixed = os.environ.get("PYOPENGL_PLATFORM")
        if fixed not in BACKENDS:
            raise RenderError(
                f"PyOpenGL was imported before posebank chose a render backend, with "
                f"PYOPENGL_PLATFORM={fixed!r}; set PYOPENGL_PLATFORM to one of {list(BACKENDS)} "
                "before anything imports OpenGL"
            )
        return fixed
    if requested == "egl":
        failure = _egl_probe_failure()
        if failure is not None:
            log.warning("EGL rendering unavailable (%s); falling back to OSMesa", failure)
            return "osmesa"
    return requested


_EGL_PROBE = """
import os
os.environ["PYOPENGL_PLATFORM"] = "egl"
import pyrender
renderer = pyrender.OffscreenRenderer(8, 8)
scene = pyrender.Scene()
scene.add(pyrender.IntrinsicsCamera(8, 8, 4, 4))
renderer.render(scene)
"""


def _egl_probe_failure() -> str | None:
    """None if EGL can render in a fresh process, else why not."""
    try:
        done = subprocess.run(
            [sys.executable, "-c", _EGL_PROBE], capture_output=True, text=True, timeout=_EGL_PROBE_TIMEOUT_S
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"probe did not run: {exc}"
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines()
        return lines[-1] if lines else f"probe exited with {done.returncode}"
    return None


def _pyrender():
    import pyrender

    _render_without_multisampling(pyrender.renderer)
    return pyrender


def _render_without_multisampling(renderer_module) -> None:
    """Make pyrender's offscreen framebuffer single-sampled (idempotent).

    pyrender hard-codes 4x MSAA for framebuffer (EGL) rendering; on Mesa llvmpipe that costs 3-4x
    the render time of a dense mesh, and OSMesa (no framebuffers) never antialiases, so without it
    both backends produce the same images.
    """
    original = renderer_module.glRenderbufferStorageMultisample
    if getattr(original, "_posebank_single_sample", False):
        return

    def single_sample(target, _samples, internal_format, width, height):
        original(target, 0, internal_format, width, height)

    single_sample._posebank_single_sample = True  # type: ignore[attr-defined]  # a marker on our own function
    renderer_module.glRenderbufferStorageMultisample = single_sample


_program_cache_class = None


def _stable_program_cache():
    """A pyrender ShaderProgramCache whose key leaves out the GL context.

    pyrender keys compiled shaders by ``OpenGL.contextdata.getContext()``. On OSMesa that returns a
    new pointer object on every call, and those compare unequal, so every render compiled new
    shader programs and never freed them: the per-render slowdown and memory growth seen on OSMesa.
    One pyrender Renderer owns exactly one context, so the context is not needed in the key.
    """
    global _program_cache_class
    if _program_cache_class is None:
        from pyrender.shader_program import ShaderProgramCache

        class ContextFreeProgramCache(ShaderProgramCache):
            def __init__(self):
                super().__init__()
                self._by_source = {}

            def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
                key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
                if key not in self._by_source:
                    self._by_source[key] = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
                return self._by_source[key]

            def clear(self):
                super().clear()
                self._by_source = {}

        _program_cache_class = ContextFreeProgramCache
    return _program_cache_class()


@dataclass
class _CachedObject:
    mesh_ref: weakref.ref
    node: Any
    radius_mm: float


class Renderer:
    """Renders Meshes offscreen at a fixed size. Not thread-safe: one thread at a time.

    The GPU copy of each Mesh is cached by object identity (the last few meshes stay uploaded), so
    a Mesh must not be modified after it was first rendered.

    Args:
        width: image width in pixels.
        height: image height in pixels.
        backend: "egl" | "osmesa" (see the module docstring for the per-process rule).
    """

    def __init__(self, width: int, height: int, backend: str = "egl"):
        if width <= 0 or height <= 0:
            raise RenderError(f"render size must be positive, got {width}x{height}")
        self.backend = select_backend(backend)
        self.width = int(width)
        self.height = int(height)
        pyrender = _pyrender()
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[DEFAULT_RIG.ambient] * 3)
        self._camera = pyrender.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0)
        self._scene.add(self._camera, pose=np.eye(4))
        self._light_nodes = []
        for direction, intensity, colour in DEFAULT_RIG.lights:
            light = pyrender.DirectionalLight(color=np.asarray(colour), intensity=intensity)
            self._light_nodes.append(self._scene.add(light, pose=_light_pose(np.asarray(direction, dtype=np.float64))))
        self._rig = DEFAULT_RIG
        self._objects: collections.OrderedDict[int, _CachedObject] = collections.OrderedDict()
        self._offscreen = None
        self._open_context()

    def render(self, mesh: Mesh, R_m2c: np.ndarray, t_m2c_mm: np.ndarray, K: np.ndarray,
               lights: LightRig | None = None) -> RenderResult:
        """Render ``mesh`` at one pose.

        Args:
            mesh: the object (millimetres, centred).
            R_m2c: (3, 3) object→camera rotation, OpenCV axes.
            t_m2c_mm: (3,) object→camera translation, millimetres.
            K: (3, 3) pinhole intrinsics in pixels (OpenCV convention; skew ignored).
            lights: the lighting (None = ``DEFAULT_RIG``, the templates' lighting).

        Returns:
            RenderResult at (height, width).
        """
        R_m2c, t_m2c_mm, K = (np.asarray(a, dtype=np.float64) for a in (R_m2c, t_m2c_mm, K))
        check_shape(R_m2c, (3, 3), "R_m2c")
        check_shape(t_m2c_mm, (3,), "t_m2c_mm")
        check_shape(K, (3, 3), "K")
        if self._offscreen is None:
            raise RenderError("this Renderer is closed")
        cached = self._show_only(mesh)
        T_m2c = np.eye(4)
        T_m2c[:3, :3] = R_m2c
        T_m2c[:3, 3] = t_m2c_mm
        self._scene.set_pose(cached.node, pose=_GL_FROM_CV @ T_m2c)
        self._set_camera(K, float(np.linalg.norm(t_m2c_mm)), cached.radius_mm)
        self._set_lights(lights or DEFAULT_RIG)
        try:
            color, depth = self._offscreen.render(self._scene)
        finally:
            self._release_context()
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        return RenderResult(rgb=np.ascontiguousarray(color[..., :3]), depth=depth, mask=depth > 0)

    def recycle_context(self, width: int | None = None, height: int | None = None) -> None:
        """Drop and recreate the GL context, optionally at a new size.

        Frees everything the GL driver holds for this Renderer. The scene and the CPU-side meshes
        are kept; their GPU buffers are re-uploaded and shaders recompiled on next use (~0.1 s).
        """
        self._close_context()
        if width is not None:
            self.width = int(width)
        if height is not None:
            self.height = int(height)
        self._open_context()

    def close(self) -> None:
        """Free the GL context and the cached meshes; idempotent."""
        self._close_context()
        self._objects.clear()

    def _open_context(self) -> None:
        pyrender = _pyrender()
        try:
            self._offscreen = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:
            raise RenderError(f"could not create a {self.backend} GL context: {type(exc).__name__}: {exc}") from exc
        self._offscreen._renderer._program_cache = _stable_program_cache()  # type: ignore[attr-defined]
        self._release_context()

    def _close_context(self) -> None:
        offscreen, self._offscreen = self._offscreen, None
        if offscreen is None:
            return
        platform = offscreen._platform
        platform.make_current()
        offscreen._renderer.delete()
        if self.backend == "egl":
            _destroy_egl_context_keep_display(platform)
        else:
            platform.delete_context()
        # OffscreenRenderer.__del__ would otherwise delete again (and terminate the EGL display).
        offscreen._renderer = None
        offscreen._platform = None

    def _release_context(self) -> None:
        """Un-bind the EGL context from this thread so another thread may use this Renderer next."""
        if self.backend == "egl" and self._offscreen is not None:
            from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

            eglMakeCurrent(self._offscreen._platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)

    def _show_only(self, mesh: Mesh) -> _CachedObject:
        cached = self._cached(mesh)
        for other in self._objects.values():
            other.node.mesh.is_visible = other is cached
        return cached

    def _cached(self, mesh: Mesh) -> _CachedObject:
        key = id(mesh)
        cached = self._objects.get(key)
        if cached is not None and cached.mesh_ref() is mesh:
            self._objects.move_to_end(key)
            return cached
        if cached is not None:  # the id was reused by a new object
            self._forget(key)
        node = self._scene.add(_to_pyrender_mesh(mesh), pose=np.eye(4))
        radius = float(np.linalg.norm(mesh.trimesh.vertices, axis=1).max())
        self._objects[key] = _CachedObject(weakref.ref(mesh), node, radius)
        while len(self._objects) > _MESH_CACHE_SIZE:
            self._forget(next(iter(self._objects)))
        return self._objects[key]

    def _forget(self, key: int) -> None:
        self._scene.remove_node(self._objects.pop(key).node)

    def _set_lights(self, rig: LightRig) -> None:
        # Same number of lights every time (unused ones at intensity 0): pyrender compiles one shader per
        # light count, so a changing count would recompile.
        if rig == self._rig:
            return
        if len(rig.lights) > len(self._light_nodes):
            raise RenderError(f"a light rig holds at most {len(self._light_nodes)} lights, got {len(rig.lights)}")
        self._scene.ambient_light = np.full(3, float(rig.ambient))
        for index, node in enumerate(self._light_nodes):
            direction, intensity, colour = rig.lights[index] if index < len(rig.lights) else _UNUSED_LIGHT
            node.light.intensity = float(intensity)
            node.light.color = np.asarray(colour, dtype=np.float64)
            self._scene.set_pose(node, pose=_light_pose(np.asarray(direction, dtype=np.float64)))
        self._rig = rig

    def _set_camera(self, K: np.ndarray, distance_mm: float, radius_mm: float) -> None:
        camera = self._camera
        camera.fx, camera.fy = float(K[0, 0]), float(K[1, 1])
        camera.cx, camera.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
        camera.znear, camera.zfar = clip_planes(distance_mm, radius_mm)

    def __del__(self):
        with contextlib.suppress(Exception):  # at interpreter exit the GL library may be gone already
            self.close()


def clip_planes(distance_mm: float, radius_mm: float) -> tuple[float, float]:
    """(znear, zfar) in mm that enclose a sphere of ``radius_mm`` at ``distance_mm`` from the camera.

    Tight planes keep the 24-bit depth buffer precise; znear never reaches 0 (the camera may be
    inside the sphere).
    """
    far = 1.05 * (distance_mm + radius_mm) + 1.0
    near = max(0.95 * (distance_mm - radius_mm), 1e-3 * far)
    return near, far


def _light_pose(direction: np.ndarray) -> np.ndarray:
    """4×4 pose whose −z axis points along ``direction`` (pyrender lights shine along their −z)."""
    z = -direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


def _to_pyrender_mesh(mesh: Mesh):
    """pyrender.Mesh with the trimesh's colours/texture, opaque and double-sided.

    Double-sided because CAD exports often have flipped or open faces that culling would punch
    holes into; opaque because alpha is meaningless for templates.
    """
    pyrender = _pyrender()
    visual = mesh.trimesh.visual
    smooth = visual is None or visual.kind != "face"  # pyrender refuses face colours on smooth meshes
    pr_mesh = pyrender.Mesh.from_trimesh(mesh.trimesh, smooth=smooth)
    for primitive in pr_mesh.primitives:
        primitive.material.alphaMode = "OPAQUE"
        primitive.material.doubleSided = True
        if primitive.color_0 is not None:
            # pyrender takes vertex/face colours as linear and encodes its output with a 1/2.2 power, while
            # files store them as display (sRGB) values: decoded here by the inverse power, a stored colour
            # comes out as stored under full light (undecoded, 150 would come out as 202). Textures it decodes
            # itself.
            colours = np.array(primitive.color_0, dtype=np.float64)
            colours[:, :3] = colours[:, :3] ** _OUTPUT_GAMMA
            primitive.color_0 = colours
    return pr_mesh


def _destroy_egl_context_keep_display(platform) -> None:
    """Destroy one EGL context; never eglTerminate, the display is shared by every context."""
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext, eglMakeCurrent

    display = platform._egl_display
    if display is None:
        return
    eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    if platform._egl_context is not None:
        eglDestroyContext(display, platform._egl_context)
    platform._egl_context = None
    platform._egl_display = None


ProgressCallback = Callable[[float], None]


@dataclass
class _Job:
    mesh: Mesh
    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray
    K: np.ndarray
    width: int
    height: int
    events: queue.Queue  # ("progress", float) … then ("done", results) or ("error", exception)
    lights: list[LightRig | None] | None = None  # one per view; None = the default rig


_STOP = object()


class RenderWorker:
    """One daemon thread that owns a Renderer; ``render_views`` is safe to call from any thread.

    Jobs run one at a time in submission order. On OSMesa the GL context is recycled every
    ``recycle_every`` views, a guard against the driver-side growth seen with OSMesa (pyrender's own
    per-render shader leak is fixed in this module; see ``_stable_program_cache``). On EGL the
    context is only recreated to change the render size, never with eglTerminate.

    Args:
        backend: "egl" | "osmesa".
        recycle_every: OSMesa views between context recycles (>= 1).
    """

    def __init__(self, backend: str = "egl", recycle_every: int = 150):
        if recycle_every < 1:
            raise RenderError(f"recycle_every must be >= 1, got {recycle_every}")
        self.backend = select_backend(backend)
        self.recycle_every = int(recycle_every)
        self._jobs: queue.Queue = queue.Queue()
        self._closed = False
        self._close_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="posebank-render", daemon=True)
        self._thread.start()

    def render_views(
        self,
        mesh: Mesh,
        R_m2c: np.ndarray,
        t_m2c_mm: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        progress: ProgressCallback | None = None,
        lights: list[LightRig] | None = None,
    ) -> list[RenderResult]:
        """Render N views of one mesh; blocks until done.

        Args:
            mesh: the object.
            R_m2c: (N, 3, 3) object→camera rotations, OpenCV axes.
            t_m2c_mm: (N, 3) translations in mm, or (3,) shared by all views.
            K: (3, 3) intrinsics in pixels.
            width, height: image size in pixels.
            progress: called in the calling thread with the fraction done, 0..1 (ends with 1.0).
            lights: one LightRig per view (None: every view lit by ``DEFAULT_RIG``, as templates are).

        Returns:
            N RenderResults, in input order.

        Raises:
            Whatever rendering raised (re-raised here), RenderError if the worker is closed.
        """
        R_m2c = np.asarray(R_m2c, dtype=np.float64)
        check_shape(R_m2c, ("N", 3, 3), "R_m2c")
        t_all = np.asarray(t_m2c_mm, dtype=np.float64)
        if t_all.ndim == 1:
            check_shape(t_all, (3,), "t_m2c_mm")
            t_all = np.broadcast_to(t_all, (len(R_m2c), 3))
        check_shape(t_all, (len(R_m2c), 3), "t_m2c_mm")
        K = np.asarray(K, dtype=np.float64)
        check_shape(K, (3, 3), "K")
        if lights is not None and len(lights) != len(R_m2c):
            raise RenderError(f"{len(lights)} light rigs for {len(R_m2c)} views")
        job = _Job(mesh, R_m2c, t_all, K, int(width), int(height), queue.Queue(),
                   None if lights is None else list(lights))
        self._submit(job)
        return self._wait(job, progress)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the thread after the queued jobs and free its GL context; idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._jobs.put(_STOP)
        self._thread.join(timeout_s)

    def _submit(self, job: _Job) -> None:
        with self._close_lock:
            if self._closed or not self._thread.is_alive():
                raise RenderError("the RenderWorker is closed")
            self._jobs.put(job)

    @staticmethod
    def _wait(job: _Job, progress: ProgressCallback | None) -> list[RenderResult]:
        while True:
            kind, payload = job.events.get()
            if kind == "progress":
                if progress is not None:
                    progress(payload)
            elif kind == "done":
                return payload
            else:
                raise payload

    def _run(self) -> None:
        renderer: Renderer | None = None
        views_since_recycle = 0
        try:
            while (job := self._jobs.get()) is not _STOP:
                try:
                    renderer, views_since_recycle = self._fit_renderer(renderer, job, views_since_recycle)
                    results = []
                    for i in range(len(job.R_m2c)):
                        if self.backend == "osmesa" and views_since_recycle >= self.recycle_every:
                            renderer.recycle_context()
                            views_since_recycle = 0
                        rig = None if job.lights is None else job.lights[i]
                        results.append(renderer.render(job.mesh, job.R_m2c[i], job.t_m2c_mm[i], job.K, rig))
                        views_since_recycle += 1
                        job.events.put(("progress", (i + 1) / len(job.R_m2c)))
                    if not results:
                        job.events.put(("progress", 1.0))
                    job.events.put(("done", results))
                except BaseException as exc:  # handed to the caller; the worker lives on
                    job.events.put(("error", exc))
        finally:
            if renderer is not None:
                renderer.close()

    def _fit_renderer(self, renderer: Renderer | None, job: _Job, views: int) -> tuple[Renderer, int]:
        if renderer is None:
            return Renderer(job.width, job.height, self.backend), 0
        if (renderer.width, renderer.height) != (job.width, job.height):
            renderer.recycle_context(job.width, job.height)
            return renderer, 0
        return renderer, views
