"""crop: square crops (inside, padded, masks), box validation, mask helpers and the GT-pose crop."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.geometry.crop import (
    CropBox,
    gt_pose_crop,
    mask_bbox,
    mask_to_grid,
    scaled_box,
    search_boxes,
    square_box,
    square_crop,
    validate_box,
)
from service.errors import InvalidInput


def gradient_image(height: int = 200, width: int = 240) -> np.ndarray:
    """Every pixel non-zero and (x, y) recoverable from (R, G) — zero padding is distinguishable."""
    ys, xs = np.mgrid[:height, :width]
    image = np.stack([1 + xs % 250, 1 + ys % 250, 1 + (xs + ys) % 250], axis=-1)
    return image.astype(np.uint8)


# ------------------------------------------------------------------------------------------- square_box


def test_square_box_centre_and_side():
    region = square_box(np.array([50.0, 60.0, 40.0, 20.0]), margin=1.5)
    assert region.side == 60
    np.testing.assert_allclose(region.centre, [70.0, 70.0])
    assert (region.x0, region.y0) == (40, 40)
    assert square_box(np.array([0, 0, 0.2, 0.2]), margin=1.0).side == 1


def test_search_boxes_are_the_scaled_boxes_then_the_shifted_ones():
    box = np.array([50.0, 60.0, 40.0, 20.0])
    boxes = search_boxes(box, [1.0, 1.5], [0.1])
    np.testing.assert_allclose(boxes, [box, scaled_box(box, 1.5), [46.0, 60.0, 40.0, 20.0], [54.0, 60.0, 40.0, 20.0],
                                       [50.0, 58.0, 40.0, 20.0], [50.0, 62.0, 40.0, 20.0]])
    assert len(search_boxes(box, [1.0], [])) == 1 and len(search_boxes(box, [1.0, 1.2], [0.1, 0.2])) == 10


def test_scaled_box_keeps_the_centre():
    np.testing.assert_allclose(scaled_box(np.array([50.0, 60.0, 40.0, 20.0]), 1.5), [40.0, 55.0, 60.0, 30.0])
    np.testing.assert_allclose(scaled_box(np.array([50.0, 60.0, 40.0, 20.0]), 1.0), [50.0, 60.0, 40.0, 20.0])
    np.testing.assert_allclose(scaled_box(np.array([10.0, 10.0, 1.0, 1.0]), 0.5), [10.0, 10.0, 1.0, 1.0])  # >= 1 px


# ---------------------------------------------------------------------------------------- square_crop


def test_square_crop_inside_is_exact():
    image = gradient_image()
    crop, region = square_crop(image, np.array([50.0, 60.0, 40.0, 40.0]), size=40, margin=1.0)
    assert crop.shape == (40, 40, 3) and crop.dtype == np.uint8
    assert region == CropBox(x0=50, y0=60, side=40, size=40)
    np.testing.assert_array_equal(crop, image[60:100, 50:90])


def test_square_crop_margin_and_non_square_box():
    image = gradient_image()
    # w=40, h=20, margin 1.1 → side 44 around centre (70, 70)
    crop, region = square_crop(image, np.array([50.0, 60.0, 40.0, 20.0]), size=44, margin=1.1)
    assert region == CropBox(x0=48, y0=48, side=44, size=44)
    np.testing.assert_array_equal(crop, image[48:92, 48:92])


def test_square_crop_downscale_by_two_is_block_mean():
    image = gradient_image()
    crop, region = square_crop(image, np.array([20.0, 30.0, 64.0, 64.0]), size=32, margin=1.0)
    assert region.side == 64
    source = image[30:94, 20:84].astype(np.float64)
    expected = source.reshape(32, 2, 32, 2, 3).mean(axis=(1, 3))
    assert np.abs(crop.astype(np.float64) - expected).max() <= 1.0


def test_square_crop_partly_outside_is_zero_padded_in_place():
    image = gradient_image(100, 100)
    crop, region = square_crop(image, np.array([-20.0, -10.0, 40.0, 40.0]), size=40, margin=1.0)
    assert region == CropBox(x0=-20, y0=-10, side=40, size=40)
    np.testing.assert_array_equal(crop[10:, 20:], image[0:30, 0:20])
    assert np.all(crop[:10] == 0) and np.all(crop[:, :20] == 0)


def test_square_crop_partly_outside_bottom_right():
    image = gradient_image(100, 120)
    crop, region = square_crop(image, np.array([100.0, 80.0, 30.0, 30.0]), size=30, margin=1.0)
    assert (region.x0, region.y0) == (100, 80)
    np.testing.assert_array_equal(crop[:20, :20], image[80:100, 100:120])
    assert np.all(crop[20:] == 0) and np.all(crop[:, 20:] == 0)


def test_square_crop_fully_outside_is_all_zero():
    image = gradient_image(100, 100)
    crop, _ = square_crop(image, np.array([300.0, 300.0, 20.0, 20.0]), size=16)
    assert crop.shape == (16, 16, 3)
    assert not crop.any()


def test_square_crop_never_distorts_a_square_near_the_border():
    image = np.zeros((100, 100, 3), np.uint8)
    image[0:20, 0:20] = 255  # a 20×20 square touching the top-left corner
    # a tall box hanging off the left: the crop is 80 px of source, scaled ×2; clipping it to the image
    # would leave a 40 × 70 region, which a resize to a square would stretch
    crop, region = square_crop(image, np.array([-30.0, -10.0, 60.0, 80.0]), size=160, margin=1.0)
    assert (region.x0, region.y0, region.side) == (-40, -10, 80)
    scale = 160 / 80
    box = mask_bbox(crop[..., 0] > 127)
    assert abs(box[2] - box[3]) <= 1, f"square became {box[2]}×{box[3]}"
    np.testing.assert_allclose(box[2:], [20 * scale, 20 * scale], atol=1)
    np.testing.assert_allclose(box[:2], [(0 - region.x0) * scale, (0 - region.y0) * scale], atol=1)


def test_square_crop_bool_mask():
    mask = np.zeros((100, 100), bool)
    mask[30:60, 40:55] = True
    box = mask_bbox(mask)
    crop, region = square_crop(mask, box, size=30, margin=1.0)
    assert crop.dtype == bool and crop.shape == (30, 30)
    np.testing.assert_array_equal(crop, mask[region.y0 : region.y0 + 30, region.x0 : region.x0 + 30])
    # resized masks stay bool and keep their area roughly
    big, _ = square_crop(mask, box, size=60, margin=1.0)
    small, _ = square_crop(mask, box, size=15, margin=1.0)
    assert big.dtype == bool and small.dtype == bool
    assert abs(big.sum() - 4 * mask.sum()) <= 0.1 * 4 * mask.sum()
    assert abs(small.sum() - mask.sum() / 4) <= 0.15 * mask.sum() / 4
    # the input mask is not modified
    assert mask.sum() == 30 * 15


def test_square_crop_uint8_mask_and_padding():
    mask = np.full((50, 50), 7, np.uint8)
    crop, _ = square_crop(mask, np.array([-10.0, 0.0, 20.0, 20.0]), size=20, margin=1.0)
    assert crop.shape == (20, 20) and crop.dtype == np.uint8
    assert np.all(crop[:, :10] == 0) and np.all(crop[:, 10:] == 7)


def test_square_crop_rejects_bad_box():
    with pytest.raises(InvalidInput):
        square_crop(gradient_image(), np.array([np.nan, 0, 10, 10]), size=16)


# --------------------------------------------------------------------------------------- validate_box


def test_validate_box_accepts():
    out = validate_box([1, 2, 3, 4])
    assert out.dtype == np.float64 and out.shape == (4,)
    validate_box(np.array([[-5.0, -5.0, 10.0, 10.0]]), (100, 100, 3))  # partly outside, any (1, 4) layout
    validate_box([90.5, 90.5, 1.0, 1.0], (100, 100))


@pytest.mark.parametrize(
    "box",
    [
        [np.nan, 0, 10, 10],
        [0, 0, np.inf, 10],
        [0, 0, 0, 10],
        [0, 0, 10, 0],
        [0, 0, -5, 10],
        [0, 0, 10, -1],
        [0, 0, 0.5, 10],
        [0, 0, 10],
        [0, 0, 10, 10, 10],
    ],
)
def test_validate_box_rejects_bad_numbers(box):
    with pytest.raises(InvalidInput):
        validate_box(np.asarray(box, dtype=float))


@pytest.mark.parametrize(
    "box",
    [
        [100, 10, 10, 10],  # starts right of the image
        [10, 80, 10, 10],  # starts below it
        [-10, 10, 10, 10],  # ends exactly at x = 0
        [10, -20, 10, 20],  # ends exactly at y = 0
        [500, 500, 10, 10],
        [0, 0, 401, 10],  # absurdly wide: more than 4× the image
        [0, 0, 10, 321],
    ],
)
def test_validate_box_rejects_outside_or_absurd(box):
    with pytest.raises(InvalidInput) as info:
        validate_box(box, (80, 100, 3))
    assert "100×80" in str(info.value)


# ----------------------------------------------------------------------------------- mask helpers


def test_mask_bbox():
    mask = np.zeros((20, 30), bool)
    mask[3:8, 10:15] = True
    mask[12, 25] = True
    np.testing.assert_array_equal(mask_bbox(mask), [10, 3, 16, 10])
    single = np.zeros((5, 5), bool)
    single[2, 3] = True
    np.testing.assert_array_equal(mask_bbox(single), [3, 2, 1, 1])


def test_mask_bbox_empty():
    with pytest.raises(InvalidInput):
        mask_bbox(np.zeros((4, 4), bool))


def test_mask_to_grid_coverage_rule():
    mask = np.zeros((32, 32), bool)  # grid 4×4 → 8×8 pixel cells of 64 pixels
    mask[0:8, 0:8] = True  # cell (0, 0): full
    mask[0:2, 8:16] = True  # cell (0, 1): 16/64 = 0.25 → kept
    mask[8:9, 0:8] = True  # cell (1, 0): 8/64
    mask[9:10, 0:7] = True  # cell (1, 0): + 7/64 = 15/64 < 0.25 → dropped
    mask[24:32, 24:28] = True  # cell (3, 3): half
    grid = mask_to_grid(mask, (4, 4))
    assert grid.shape == (4, 4) and grid.dtype == bool
    expected = np.zeros((4, 4), bool)
    expected[0, 0] = expected[0, 1] = expected[3, 3] = True
    np.testing.assert_array_equal(grid, expected)
    # a higher threshold drops the quarter-covered and the half-covered cells
    strict = mask_to_grid(mask, (4, 4), min_coverage=0.6)
    np.testing.assert_array_equal(strict, np.eye(4, dtype=bool) & np.array([[1, 0, 0, 0]] * 4, bool))


def test_mask_to_grid_batch_and_non_square_grid():
    masks = np.zeros((3, 24, 24), bool)
    masks[1] = True
    masks[2, :12] = True
    out = mask_to_grid(masks, (2, 3))
    assert out.shape == (3, 2, 3)
    assert not out[0].any() and out[1].all()
    np.testing.assert_array_equal(out[2], [[True] * 3, [False] * 3])


# ------------------------------------------------------------------------------------------- GT crop


def _gaussian(shape, uv, sigma) -> np.ndarray:
    ys, xs = np.mgrid[: shape[0], : shape[1]].astype(np.float64)
    return 255 * np.exp(-((xs - uv[0]) ** 2 + (ys - uv[1]) ** 2) / (2 * sigma**2))


def _centroid(channel: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[: channel.shape[0], : channel.shape[1]]
    w = channel.astype(np.float64)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


def _rotation(axis, angle_deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


@pytest.mark.parametrize(
    "R, t",
    [
        (_rotation([1, 0, 0], -100.0), np.array([0.0, 0.0, 700.0])),
        (_rotation([0.3, 0.8, -0.2], 70.0), np.array([80.0, -50.0, 650.0])),
        (_rotation([0.5, -0.4, 0.6], 160.0), np.array([-120.0, 70.0, 900.0])),
    ],
)
def test_gt_pose_crop_centres_origin_and_points_z_up(R, t):
    height, width, size = 480, 640, 96
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])

    def project(p):
        cam = R @ p + t
        uvw = K @ cam
        return uvw[:2] / uvw[2]

    origin_uv = project(np.zeros(3))
    z_uv = project(np.array([0, 0, 60.0]))
    image = np.zeros((height, width, 3), np.uint8)
    image[..., 0] = _gaussian((height, width), origin_uv, 5.0).astype(np.uint8)
    image[..., 1] = _gaussian((height, width), z_uv, 5.0).astype(np.uint8)
    crop = gt_pose_crop(image, K, R, t, size=size, box_mm=200.0)
    assert crop.shape == (size, size, 3) and crop.dtype == np.uint8
    origin = _centroid(crop[..., 0])
    z_tip = _centroid(crop[..., 1])
    np.testing.assert_allclose(origin, [size / 2, size / 2], atol=1.0)
    up = z_tip - origin
    assert up[1] < -3, f"object +z must point up in the crop, got {up}"
    assert abs(up[0]) < 1.0, f"object +z must point straight up, got {up}"


def test_gt_pose_crop_scale_and_handedness():
    """A point box_mm/4 along the crop's "right" (object +x here, facing the camera) lands a quarter to the right."""
    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # object +z → camera −y (up), +x → camera +x
    t = np.array([0.0, 0.0, 800.0])
    size = 64
    image = np.zeros((480, 640, 3), np.uint8)
    uv = (K @ (R @ np.array([50.0, 0, 0]) + t))[:2] / 800.0
    image[..., 2] = _gaussian((480, 640), uv, 4.0).astype(np.uint8)
    crop = gt_pose_crop(image, K, R, t, size=size, box_mm=200.0)
    np.testing.assert_allclose(_centroid(crop[..., 2]), [size / 2 + size / 4, size / 2], atol=0.7)


def test_gt_pose_crop_bool_mask():
    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    t = np.array([0.0, 0.0, 800.0])
    mask = np.zeros((480, 640), bool)
    mask[240:, :] = True  # lower half of the image
    crop = gt_pose_crop(mask, K, R, t, size=32)
    assert crop.dtype == bool and crop.shape == (32, 32)
    assert not crop[:15].any() and crop[17:].all()


# ------------------------------------------------------------------- bounded memory, extreme shapes

def _padded_reference(image: np.ndarray, box: np.ndarray, size: int, margin: float) -> np.ndarray:
    """The crop by its definition: zero-pad the whole square at source resolution, then resize it."""
    import cv2

    region = square_box(box, margin)
    padded = np.zeros((region.side, region.side) + image.shape[2:], image.dtype)
    sx0, sy0 = max(region.x0, 0), max(region.y0, 0)
    sx1 = min(region.x0 + region.side, image.shape[1])
    sy1 = min(region.y0 + region.side, image.shape[0])
    padded[sy0 - region.y0 : sy1 - region.y0, sx0 - region.x0 : sx1 - region.x0] = image[sy0:sy1, sx0:sx1]
    interpolation = cv2.INTER_AREA if region.side > size else cv2.INTER_LINEAR
    return cv2.resize(padded, (size, size), interpolation=interpolation)


@pytest.mark.parametrize("box", [[-37.0, 15.0, 150.0, 90.0], [180.0, 150.0, 97.0, 131.0], [-300.0, -200.0, 700.0, 600.0],
                                 [3.0, 4.0, 5.0, 7.0]])
def test_square_crop_over_an_edge_matches_padding_first_within_a_pixel(box):
    """Resizing only the inside part lands it within half an output pixel of where full padding puts it."""
    image = gradient_image(200, 240)
    crop, _ = square_crop(image, np.array(box), size=56, margin=1.1)
    reference = _padded_reference(image, np.array(box), 56, 1.1)
    difference = np.abs(crop.astype(np.int16) - reference.astype(np.int16))
    inner = (slice(2, -2), slice(2, -2))  # away from the edges of the inside rectangle, where rounding moves a row
    assert np.mean(difference) < 4.0
    assert np.mean(crop[inner] == 0) == pytest.approx(np.mean(reference[inner] == 0), abs=0.06)


@pytest.mark.parametrize("shape, box", [
    ((1, 100_000, 3), None),  # 100000×1 image, whole image as the crop: a 110,000² square before
    ((20_000, 2, 3), None),
    ((1, 100_000, 3), [50_000.0, 0.0, 1.0, 1.0]),  # one pixel
    ((300, 400, 3), [-1_500.0, -1_100.0, 1_600.0, 1_200.0]),  # 4× the image, mostly outside
    ((300, 400), [10.0, 10.0, 0.5 * 400, 3.0]),
])
def test_square_crop_memory_does_not_grow_with_the_square(shape, box):
    import tracemalloc

    image = np.full(shape, 200, np.uint8)
    height, width = shape[:2]
    whole_image = box is None
    box = np.array([0.0, 0.0, width, height]) if whole_image else np.array(box)
    tracemalloc.start()
    crop, region = square_crop(image, box, size=224, margin=1.1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert crop.shape == (224, 224) + shape[2:] and crop.dtype == np.uint8
    bound = image.nbytes + 4 * crop.nbytes + (1 << 20)  # the image's size and the crop's, never the square's
    assert peak < bound, peak
    if whole_image:  # padding first would have needed a side² square: 1.4 GB and 36 GB here
        assert region.side ** 2 * crop.itemsize * (shape[2] if len(shape) == 3 else 1) > 100 * bound


def test_square_crop_of_a_bool_mask_far_outside_is_empty_not_an_error():
    mask = np.ones((50, 60), bool)
    crop, _ = square_crop(mask, np.array([-500.0, -500.0, 451.0, 451.0]), size=32, margin=1.0)
    assert crop.dtype == bool and crop.shape == (32, 32)
    assert crop.sum() <= 1  # the overlap is one source pixel: less than an output pixel
