"""Harris corners in frames, spread over the image by grid bucketing.

``detect(image, config, existing)`` returns new corners at least ``min_distance_px`` from each
other and from the ``existing`` (still tracked) features, at most ``max_features`` in all (by
default by the image's width), and at most a fair share per grid cell so that they cover the
image.
"""

from __future__ import annotations

import cv2
import numpy as np

from evvo.config import FeatureConfig
from evvo.errors import TrackingError

# The default feature count by image width (``features.max_features: null``): 64 on the demo
# preset's 320 px, 96 at M3ED's 1280 px, where 96 gave the smaller error on the tuning seeds
# (docs/benchmarks.md, "More features at M3ED's resolution, a weaker depth prior").
WIDE_IMAGE_PX = 640
FEATURES_NARROW, FEATURES_WIDE = 64, 96
# Harris quality levels below / from WIDE_IMAGE_PX: a blurred region's gradients per pixel fall
# with the resolution, its Harris response with their fourth power, sharp edges' do not; at
# 1280 px 0.01 of the strongest corner left defocused textures without a corner
# (docs/benchmarks.md, "Corners in blurred regions")
QUALITY_NARROW, QUALITY_WIDE = 0.01, 1e-4


def by_image_width(value, width_px: int, narrow, wide):
    """A setting whose ``null`` default follows the image's width: ``value`` when set, else
    ``narrow`` below :data:`WIDE_IMAGE_PX` and ``wide`` from it."""
    if value is not None:
        return value
    return wide if width_px >= WIDE_IMAGE_PX else narrow


def max_features(config: FeatureConfig, width_px: int) -> int:
    """The most features kept in an image ``width_px`` wide: ``config.max_features``, else
    :data:`FEATURES_NARROW` below :data:`WIDE_IMAGE_PX` and :data:`FEATURES_WIDE` from it."""
    return by_image_width(config.max_features, width_px, FEATURES_NARROW, FEATURES_WIDE)


def quality_level(config: FeatureConfig, width_px: int) -> float:
    """The weakest Harris response kept, relative to the image's strongest:
    ``config.quality_level``, else :data:`QUALITY_NARROW` below :data:`WIDE_IMAGE_PX` and
    :data:`QUALITY_WIDE` from it."""
    return by_image_width(config.quality_level, width_px, QUALITY_NARROW, QUALITY_WIDE)


def detect(
    image: np.ndarray, config: FeatureConfig, existing: np.ndarray | None = None
) -> np.ndarray:
    """New Harris corners of a (H, W) uint8 image: (K, 2) float32 (u, v), sub-pixel.

    Args:
        existing: (M, 2) positions of features still tracked; no new corner comes closer than
            ``min_distance_px`` to them, and they count towards the feature count.
    """
    if image.ndim != 2 or image.dtype != np.uint8:
        raise TrackingError(f"feature detection needs an (H, W) uint8 image, got {image.shape}")
    existing = np.zeros((0, 2), np.float32) if existing is None else np.asarray(existing)
    h, w = image.shape
    budget = max_features(config, w) - len(existing)
    if budget <= 0:
        return np.zeros((0, 2), np.float32)
    mask = np.zeros((h, w), np.uint8)
    b = config.border_px
    mask[b : h - b, b : w - b] = 255
    for u, v in np.round(existing).astype(int):
        cv2.circle(mask, (int(u), int(v)), int(np.ceil(config.min_distance_px)), 0, -1)
    # Ask for more than needed, then keep the strongest per cell (bucketing).
    corners = cv2.goodFeaturesToTrack(
        image,
        maxCorners=budget * 4,
        qualityLevel=quality_level(config, w),
        minDistance=config.min_distance_px,
        mask=mask,
        blockSize=5,
        useHarrisDetector=True,
        k=config.harris_k,
    )
    if corners is None:
        return np.zeros((0, 2), np.float32)
    corners = corners.reshape(-1, 2)  # strongest first
    cells = config.grid_rows * config.grid_cols
    per_cell = max(1, int(np.ceil(budget / cells)))
    col = np.minimum((corners[:, 0] * config.grid_cols / w).astype(int), config.grid_cols - 1)
    row = np.minimum((corners[:, 1] * config.grid_rows / h).astype(int), config.grid_rows - 1)
    cell = row * config.grid_cols + col
    rank = np.zeros(len(corners), int)
    seen = np.zeros(cells, int)
    for i, c in enumerate(cell):  # at most budget * 4 corners
        rank[i] = seen[c]
        seen[c] += 1
    keep = np.flatnonzero(rank < per_cell)[:budget]
    chosen = corners[keep].astype(np.float32)
    if len(chosen):
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01)
        chosen = cv2.cornerSubPix(image, chosen.reshape(-1, 1, 2), (3, 3), (-1, -1), criteria)
    return chosen.reshape(-1, 2)
