"""One feature pass over a whole frame at one scale: the frame resized so that an object of a given size fills a
crop the way it fills the templates, cut into the model's square tiles, embedded, and the tiles' descriptor grids
stitched into one map; then the mean of a cell score over every window of cells (pure numpy and cv2).

A tile sees only itself, so the cells near a tile's edge miss the context a crop centred on them would give;
the proposals only rank windows, and the pose engine verifies each from its own crop."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FrameScale:
    """A scale of the pass: ``object_side`` (frame pixels) is the object size it looks for, ``factor`` the
    resize of the frame, ``cell_px`` one descriptor cell in frame pixels, ``window_cells`` the side of the window
    (in cells) a proposal's score averages: ``window_share`` of the object's box."""

    object_side: float
    factor: float
    cell_px: float
    window_cells: int


def frame_scale(object_side: float, input_size: int, grid: int, margin: float, window_share: float) -> FrameScale:
    """The scale at which an object ``object_side`` pixels across fills a crop as a template's object does: its
    square crop (``margin`` times its side) becomes ``input_size`` pixels of ``grid`` cells."""
    factor = input_size / (margin * object_side)
    cell_px = (input_size / grid) / factor
    window = max(1, int(round(window_share * grid / margin)))
    return FrameScale(float(object_side), float(factor), float(cell_px), window)


def tile_frame(image: np.ndarray, factor: float, size: int) -> tuple[np.ndarray, int, int]:
    """``image`` resized by ``factor`` and cut into (rows × cols) tiles of ``size`` pixels, zero past its
    edges: returns (tiles (rows·cols, size, size, 3) row-major, rows, cols)."""
    height, width = image.shape[:2]
    new_w, new_h = max(1, int(round(width * factor))), max(1, int(round(height * factor)))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    scaled = cv2.resize(image, (new_w, new_h), interpolation=interpolation)
    rows, cols = -(-new_h // size), -(-new_w // size)
    canvas = np.zeros((rows * size, cols * size, 3), np.uint8)
    canvas[:new_h, :new_w] = scaled
    tiles = canvas.reshape(rows, size, cols, size, 3).transpose(0, 2, 1, 3, 4).reshape(-1, size, size, 3)
    return tiles, rows, cols


def stitch(grids: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows·cols, h, w, D) tile descriptor grids, row-major → the (rows·h, cols·w, D) map of the frame."""
    _, h, w, dim = grids.shape
    return grids.reshape(rows, cols, h, w, dim).transpose(0, 2, 1, 3, 4).reshape(rows * h, cols * w, dim)


def window_means(values: np.ndarray, window: int) -> np.ndarray:
    """(H, W) or (H, W, C) cell values → (H − window + 1, W − window + 1[, C]) means over every ``window`` ×
    ``window`` block (top-left corner indexed), channel by channel, from one integral image; empty where the map
    is smaller than the window."""
    height, width = values.shape[:2]
    if height < window or width < window:
        return np.zeros((0, 0) + values.shape[2:], np.float64)
    integral = np.zeros((height + 1, width + 1) + values.shape[2:], np.float64)
    integral[1:, 1:] = np.cumsum(np.cumsum(values, axis=0, dtype=np.float64), axis=1)
    return (integral[window:, window:] - integral[:-window, window:] - integral[window:, :-window]
            + integral[:-window, :-window]) / (window * window)


def window_boxes(means_shape: tuple[int, int], scale: FrameScale) -> np.ndarray:
    """The frame box [x, y, w, h] each window of ``window_means`` proposes: a square of the scale's object side
    centred on the window, row-major like the means."""
    rows, cols = means_shape
    ys, xs = np.mgrid[0:rows, 0:cols]
    centre_x = (xs.ravel() + scale.window_cells / 2) * scale.cell_px
    centre_y = (ys.ravel() + scale.window_cells / 2) * scale.cell_px
    half = scale.object_side / 2
    side = np.full(centre_x.shape, scale.object_side)
    return np.stack([centre_x - half, centre_y - half, side, side], axis=1)
