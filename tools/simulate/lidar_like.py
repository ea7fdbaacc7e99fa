"""Thin a simulated sequence's dense GT depth maps to a lidar-like pattern, as a real M3ED
``_depth_gt.h5`` holds (data at under 1 % of the pixels, inf elsewhere): to measure what the
GT depth lookup (``disparity.gt_fill_px``) does with such maps.

The pattern: a scan line every ``rows_every`` rows, bent by up to 2 px along the image, a
return every ``cols_every`` columns (random start per line), ``drop`` of them missing.
Rewrites the file in place (work on a copy of the sequence folder)::

    python -m evvo.tools.simulate.lidar_like D/NAME/NAME_depth_gt.h5
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np

DEPTH_KEY = "depth/prophesee/left"


def lidar_like_mask(
    shape: tuple[int, int],
    rng: np.random.Generator,
    rows_every: int = 12,
    cols_every: int = 9,
    drop: float = 0.1,
) -> np.ndarray:
    """(H, W) bool: the pixels a lidar-like scan keeps."""
    height, width = shape
    keep = np.zeros(shape, bool)
    for r0 in range(0, height, rows_every):
        cols = np.arange(rng.integers(0, cols_every - 1), width, cols_every)
        rows = np.clip(r0 + np.round(2 * np.sin(cols / 200.0)).astype(int), 0, height - 1)
        kept = rng.random(len(cols)) > drop
        keep[rows[kept], cols[kept]] = True
    return keep


def thin_depth_file(path: Path, seed: int = 0, **pattern) -> float:
    """Thin every map of ``path`` (a ``_depth_gt.h5``) in place; returns the share of pixels
    that keep data in the last map."""
    rng = np.random.default_rng(seed)
    share = 0.0
    with h5py.File(Path(path), "r+") as f:
        maps = f[DEPTH_KEY]
        for k in range(maps.shape[0]):
            dense = maps[k]
            keep = lidar_like_mask(dense.shape, rng, **pattern)
            maps[k] = np.where(keep, dense, np.inf).astype(dense.dtype)
            share = float(np.isfinite(maps[k]).mean())
    return share


if __name__ == "__main__":
    for name in sys.argv[1:]:
        print(f"{name}: {100 * thin_depth_file(Path(name)):.2f} % of the pixels keep data")
