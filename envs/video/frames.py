"""Per-frame image measurements in plain numpy: what the robot computes before it decides.

Nothing here needs OpenCV, so these functions (and their tests) run without the ``video`` extra.
Frames are greyscale ``uint8`` (or float) arrays ``[H, W]``; every feature is scaled to [0, 1]
so that it can enter the observation unchanged.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "THUMBNAIL_SHAPE",
    "area_resize",
    "thumbnail",
    "frame_difference",
    "sharpness",
    "brightness",
    "box_height_fraction",
    "working_size",
]

#: Height x width of the thumbnails that frame differences and embeddings are computed on.
THUMBNAIL_SHAPE = (24, 32)

# The frame difference is a mean absolute grey-level change; a cut to another scene gives about
# 0.2-0.3 of the grey range, ordinary motion 0.005-0.05. Four times the change, clipped at 1,
# spreads both over [0, 1].
_DIFF_GAIN = 4.0
# Variance of the Laplacian: about 10 on a blurred frame, a few thousand on a crisp one; a log
# scale up to this value maps it to [0, 1].
_SHARPNESS_MAX = 5000.0


def area_resize(gray: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Average-pool an image to ``shape`` (rows, cols), each output pixel the mean of its area.

    Args:
        gray: ``[H, W]`` image with ``H >= rows`` and ``W >= cols``.
        shape: output ``(rows, cols)``.

    Returns:
        ``[rows, cols]`` float32.

    Raises:
        ValueError: if the image is not 2-d or smaller than ``shape``.
    """
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise ValueError(f"expected a 2-d greyscale image, got shape {gray.shape}")
    rows, cols = shape
    height, width = gray.shape
    if height < rows or width < cols:
        raise ValueError(f"image {gray.shape} is smaller than the requested {shape}")
    row_edges = np.linspace(0, height, rows + 1).astype(np.int64)
    col_edges = np.linspace(0, width, cols + 1).astype(np.int64)
    data = gray.astype(np.float64)
    summed = np.add.reduceat(np.add.reduceat(data, row_edges[:-1], axis=0), col_edges[:-1], axis=1)
    areas = np.outer(np.diff(row_edges), np.diff(col_edges))
    return (summed / areas).astype(np.float32)


def thumbnail(gray: np.ndarray) -> np.ndarray:
    """The frame's :data:`THUMBNAIL_SHAPE` thumbnail (float32 grey levels 0-255)."""
    return area_resize(gray, THUMBNAIL_SHAPE)


def frame_difference(current: np.ndarray, previous: np.ndarray | None) -> float:
    """The paper's frame-difference feature: how much the view changed since the previous frame.

    Mean absolute grey-level difference of two thumbnails, as a fraction of the grey range, times
    four and clipped to [0, 1]. The first frame of a stream (``previous is None``) has 0.

    Args:
        current: thumbnail of this frame.
        previous: thumbnail of the previous frame of the stream, or None.
    """
    if previous is None:
        return 0.0
    current = np.asarray(current, dtype=np.float32)
    previous = np.asarray(previous, dtype=np.float32)
    if current.shape != previous.shape:
        raise ValueError(f"thumbnails differ in shape: {current.shape} and {previous.shape}")
    change = float(np.abs(current - previous).mean()) / 255.0
    return min(1.0, _DIFF_GAIN * change)


def sharpness(gray: np.ndarray) -> float:
    """Focus measure: variance of the 4-neighbour Laplacian, on a log scale in [0, 1].

    Motion blur and defocus make a detector miss faces, so a blurred frame is one where the
    cheap model is least trustworthy.
    """
    g = np.asarray(gray, dtype=np.float64)
    if g.ndim != 2 or min(g.shape) < 3:
        raise ValueError(f"expected a 2-d image of at least 3 x 3 pixels, got shape {g.shape}")
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4.0 * g[1:-1, 1:-1]
    return min(1.0, math.log1p(float(lap.var())) / math.log1p(_SHARPNESS_MAX))


def brightness(gray: np.ndarray) -> float:
    """Mean grey level as a fraction of the grey range (dark frames defeat cheap detectors)."""
    return float(np.asarray(gray, dtype=np.float64).mean()) / 255.0


def box_height_fraction(boxes: np.ndarray, frame_height: int) -> float:
    """Height of the tallest box as a fraction of the frame height (0 when there is none).

    Args:
        boxes: ``[n, 4]`` boxes ``(x, y, w, h)`` in pixels.
        frame_height: height of the frame the boxes are in.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if not len(boxes):
        return 0.0
    return min(1.0, float(boxes[:, 3].max()) / float(frame_height))


def working_size(height: int, width: int, target_height: int) -> tuple[int, int]:
    """``(height, width)`` of a frame scaled to ``target_height`` rows, keeping its aspect ratio.

    Raises:
        ValueError: for a non-positive size.
    """
    if height < 1 or width < 1 or target_height < 1:
        raise ValueError(f"sizes must be positive, got {height} x {width} -> {target_height}")
    return int(target_height), max(1, int(round(width * target_height / height)))
