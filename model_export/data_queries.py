"""Synthetic queries: query cameras, backgrounds, lighting, occluders and photometric jitter, and the query crop
cut the service's way (``make_query``)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from model_export.data_sources import (
    MAX_OCCLUDED_FRACTION,
    assert_no_evaluation_data,
    image_sources,
    random_colour,
)
from service.engine.geometry.crop import mask_bbox, square_crop
from service.engine.geometry.rotations import geodesic_deg, ray_alignment_rotation
from service.engine.render.renderer import LightRig

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ queries
def random_rotations(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    from service.engine.geometry.rotations import quat_to_rotmat

    q = rng.normal(size=(count, 4))
    return quat_to_rotmat(q / np.linalg.norm(q, axis=1, keepdims=True))


@dataclass(frozen=True)
class QueryCamera:
    """Query intrinsics shared by one object's queries, and the per-query rotations and translations."""

    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray


QUERY_DISTANCES = (2.5, 8.0)  # camera distance range of query renders, in object diameters


def sample_query_cameras(count: int, diameter_mm: float, size: int, rng: np.random.Generator,
                         upright: bool = False, distances: tuple[float, float] = QUERY_DISTANCES) -> QueryCamera:
    """Random rotation, distance (uniform in ``distances`` diameters; the default 2.5-8: the object spans
    ~20-70 % of the image) and image position (origin anywhere that keeps the object inside), for ``count``
    queries of one object.

    ``upright`` keeps the camera above the object's equator (camera centre at object z > 0), as for an object
    standing on its base and seen from above; the rotation stays uniform over that half of SO(3).
    """
    focal = 0.45 * size * 4.0  # at 4 diameters the object spans ~45 % of the image
    K = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    distance = diameter_mm * rng.uniform(distances[0], distances[1], count)
    span = focal * diameter_mm / distance / size  # object diameter as a fraction of the image side
    room = np.clip((1.0 - span) / 2 * 0.8, 0.0, None)
    offsets = rng.uniform(-1, 1, (count, 2)) * room[:, None] * size
    rays = np.concatenate([offsets / focal, np.ones((count, 1))], axis=1)
    t = rays / np.linalg.norm(rays, axis=1, keepdims=True) * distance[:, None]
    R = random_rotations(count, rng)
    if upright:
        # Camera centre in the object frame is -R^T t. Where it lies below the equator, turn the object 180°
        # about its x axis: R·Rx(180°) mirrors that centre's z, and right-multiplying by a fixed rotation
        # keeps the distribution uniform.
        below = np.einsum("nji,nj->ni", R, -t)[:, 2] < 0
        R[below] = R[below] @ np.diag([1.0, -1.0, -1.0])
    return QueryCamera(K, R, t)


def jitter_box(box: np.ndarray, rng: np.random.Generator, amount: float = 0.1) -> np.ndarray:
    """A detector-like box: centre shifted by up to ``amount`` × size, each side scaled by 1 ± amount."""
    x, y, w, h = np.asarray(box, dtype=np.float64)
    cx, cy = x + w / 2 + rng.uniform(-amount, amount) * w, y + h / 2 + rng.uniform(-amount, amount) * h
    w, h = w * rng.uniform(1 - amount, 1 + amount), h * rng.uniform(1 - amount, 1 + amount)
    return np.array([cx - w / 2, cy - h / 2, max(w, 1.0), max(h, 1.0)])


class BackgroundSource:
    """Random backgrounds and fills: procedural textures or random crops of the shipped sample images."""

    def __init__(self, images: list[Path] | None = None):
        from PIL import Image

        paths = image_sources() if images is None else [assert_no_evaluation_data(p) for p in images]
        self.images = [np.asarray(Image.open(p).convert("RGB")) for p in paths]

    def sample(self, size: int, rng: np.random.Generator) -> np.ndarray:
        """(size, size, 3) uint8."""
        kind = rng.choice(["noise", "gradient", "stripes", "shapes", "image", "image"])
        if kind == "image" and self.images:
            out = self._image_crop(size, rng)
        elif kind == "gradient":
            out = self._gradient(size, rng)
        elif kind == "stripes":
            out = self._stripes(size, rng)
        elif kind == "shapes":
            out = self._shapes(size, rng)
        else:
            out = self._noise(size, rng)
        if rng.random() < 0.3:  # blend two sources: more varied clutter
            other = self._shapes(size, rng) if rng.random() < 0.5 else self._noise(size, rng)
            alpha = rng.uniform(0.2, 0.6)
            out = (out * (1 - alpha) + other * alpha).astype(np.uint8)
        return out

    def _image_crop(self, size, rng):
        image = self.images[int(rng.integers(len(self.images)))]
        h, w = image.shape[:2]
        side = int(rng.uniform(0.2, 1.0) * min(h, w))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = np.rot90(image[y0 : y0 + side, x0 : x0 + side], int(rng.integers(4)))
        return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)

    @staticmethod
    def _noise(size, rng):
        out = np.zeros((size, size, 3))
        for octave in range(int(rng.integers(1, 5))):
            cells = int(2 ** rng.integers(1, 7))
            layer = rng.uniform(0, 255, (cells, cells, 3))
            out += cv2.resize(layer, (size, size), interpolation=cv2.INTER_CUBIC) / (octave + 1)
        out -= out.min()
        return (out / max(out.max(), 1e-6) * rng.uniform(120, 255)).astype(np.uint8)

    @staticmethod
    def _gradient(size, rng):
        a, b = random_colour(rng), random_colour(rng)
        angle = rng.uniform(0, 2 * np.pi)
        ys, xs = np.mgrid[0:size, 0:size] / size
        ramp = np.clip(np.cos(angle) * xs + np.sin(angle) * ys, 0, 1)[..., None]
        return (a * (1 - ramp) + b * ramp).astype(np.uint8)

    @staticmethod
    def _stripes(size, rng):
        a, b = random_colour(rng), random_colour(rng)
        angle, period = rng.uniform(0, np.pi), rng.uniform(4, size / 2)
        ys, xs = np.mgrid[0:size, 0:size]
        phase = (np.cos(angle) * xs + np.sin(angle) * ys) * 2 * np.pi / period
        wave = (np.sin(phase) > 0)[..., None] if rng.random() < 0.5 else (0.5 + 0.5 * np.sin(phase))[..., None]
        return (a * (1 - wave) + b * wave).astype(np.uint8)

    @staticmethod
    def _shapes(size, rng):
        out = np.empty((size, size, 3), np.uint8)
        out[:] = random_colour(rng).astype(np.uint8)
        for _ in range(int(rng.integers(3, 15))):
            colour = tuple(int(c) for c in random_colour(rng))
            if rng.random() < 0.5:
                centre = tuple(int(c) for c in rng.integers(0, size, 2))
                cv2.circle(out, centre, int(rng.integers(3, size // 3)), colour, -1)
            else:
                cv2.fillPoly(out, [random_polygon(rng, rng.uniform(0, size, 2), rng.uniform(5, size / 3))], colour)
        return out


def random_polygon(rng: np.random.Generator, centre: np.ndarray, radius: float) -> np.ndarray:
    """(n, 2) int32 vertices of a random star-shaped polygon with 3-8 vertices."""
    count = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = radius * rng.uniform(0.4, 1.0, count)
    points = centre + np.stack([np.cos(angles) * radii, np.sin(angles) * radii], axis=1)
    return np.round(points).astype(np.int32)


QUERY_LIGHTS = ("fixed", "random")
QUERY_APPEARANCES = ("same", "perturbed")


def random_light_rig(rng: np.random.Generator) -> LightRig:
    """A random camera-fixed rig (``LightRig`` axes: GL camera, −z = away from the camera): a key light
    from anywhere in front of the object, a weaker fill, sometimes a rim light from behind, slightly tinted,
    and a random ambient level — so the query's shading differs from its template's."""
    def direction(spread: float, z: float) -> tuple[float, float, float]:
        vector = np.array([rng.uniform(-spread, spread), rng.uniform(-spread, spread), z])
        x, y, w = (float(v) for v in vector / np.linalg.norm(vector))
        return x, y, w

    def tint() -> tuple[float, float, float]:
        colour = rng.uniform(0.8, 1.0, 3)
        r, g, b = (float(c) for c in colour / colour.max())
        return r, g, b

    lights = [(direction(1.5, -1.0), float(rng.uniform(1.0, 3.5)), tint()),
              (direction(2.0, -1.0), float(rng.uniform(0.0, 1.2)), tint())]
    if rng.random() < 0.3:
        lights.append((direction(1.0, 1.0), float(rng.uniform(0.3, 1.5)), tint()))
    return LightRig(float(rng.uniform(0.08, 0.45)), tuple(lights))


def relight(rgb: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Vary the object's lighting after rendering (the renderer's lights are fixed): gain, tint, gamma
    and a linear shading gradient across the silhouette. Returns float32 (H, W, 3) in 0..255."""
    out: np.ndarray = rgb.astype(np.float32) / 255.0
    out = out ** rng.uniform(0.7, 1.4)
    out *= rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    ys, xs = np.nonzero(mask)
    if xs.size:
        radius = max(float(np.ptp(xs)), float(np.ptp(ys)), 1.0) / 2
        angle = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0 : rgb.shape[0], 0 : rgb.shape[1]]
        ramp = (np.cos(angle) * (xx - xs.mean()) + np.sin(angle) * (yy - ys.mean())) / radius
        out *= np.clip(1.0 + rng.uniform(0.0, 0.4) * ramp, 0.3, 1.7)[..., None].astype(np.float32)
    return np.clip(out * 255.0, 0, 255)


def add_occluders(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, fills: BackgroundSource,
                  max_fraction: float = MAX_OCCLUDED_FRACTION, polygons: tuple[int, int] = (1, 2)) -> float:
    """Paste ``polygons[0]``-``polygons[1]`` random polygons over the object (in place) covering at most
    ``max_fraction`` of its silhouette; returns the fraction covered."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return 0.0
    size = image.shape[0]
    area = xs.size
    covered = np.zeros(mask.shape, bool)
    for _ in range(int(rng.integers(polygons[0], polygons[1] + 1))):
        for _attempt in range(6):
            pick = int(rng.integers(xs.size))
            radius = math.sqrt(area) * rng.uniform(0.2, 0.6)
            shape = np.zeros(mask.shape, np.uint8)
            # Centre near a silhouette pixel, pushed outwards so occluders come in from the side.
            centre = np.array([xs[pick], ys[pick]]) + rng.normal(0, radius * 0.5, 2)
            cv2.fillPoly(shape, [random_polygon(rng, centre, radius)], 1)
            trial = covered | shape.astype(bool)
            if (trial & mask).sum() / area <= max_fraction:
                covered = trial
                fill = fills.sample(size, rng) if rng.random() < 0.6 else \
                    np.full_like(image, random_colour(rng).astype(np.uint8))
                image[shape.astype(bool)] = fill[shape.astype(bool)]
                break
    return float((covered & mask).sum() / area)


def photometric_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Whole-image brightness / contrast / saturation jitter, blur and sensor noise; uint8 in and out."""
    out: np.ndarray = image.astype(np.float32)
    if rng.random() < 0.8:
        mean = out.mean()
        out = (out - mean) * rng.uniform(0.6, 1.4) + mean * rng.uniform(0.7, 1.3)
        grey = out.mean(axis=2, keepdims=True)
        out = grey + (out - grey) * rng.uniform(0.5, 1.5)
    out = np.clip(out, 0, 255)
    if rng.random() < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.4, 1.6))
    if rng.random() < 0.4:
        out = out + rng.normal(0, rng.uniform(2, 10), out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


@dataclass
class QueryCrop:
    """One augmented query: the model-sized crop, its pose in the crop frame, and provenance."""

    crop: np.ndarray          # (S, S, 3) uint8
    R_crop: np.ndarray        # (3, 3) R_align(crop centre) @ R_m2c
    box: np.ndarray           # (4,) the jittered detector box in the query image
    occluded_fraction: float


def make_query(rgb: np.ndarray, mask: np.ndarray, K: np.ndarray, R_m2c: np.ndarray, rng: np.random.Generator,
               backgrounds: BackgroundSource, crop_size: int, margin: float) -> QueryCrop:
    """Augment one render into a detector-style query crop (see the module docstring)."""
    size = rgb.shape[0]
    lit = relight(rgb, mask, rng)
    background = backgrounds.sample(size, rng).astype(np.float32)
    # A slightly soft silhouette edge, like a real object against its surroundings.
    alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), rng.uniform(0.3, 1.0))[..., None]
    image = (lit * alpha + background * (1 - alpha)).astype(np.uint8)
    occluded = add_occluders(image, mask, rng, backgrounds) if rng.random() < 0.6 else 0.0
    image = photometric_jitter(image, rng)
    box = jitter_box(mask_bbox(mask), rng)
    crop, crop_box = square_crop(image, box, crop_size, margin)
    R_crop = ray_alignment_rotation(K, crop_box.centre) @ R_m2c
    return QueryCrop(crop, R_crop, box, occluded)


def nearest_template(R_query: np.ndarray, R_templates: np.ndarray) -> tuple[int, float]:
    """Index of the template nearest to ``R_query`` by geodesic angle (in-plane included), and the angle."""
    errors = geodesic_deg(R_templates, R_query[None])
    index = int(np.argmin(errors))
    return index, float(errors[index])
