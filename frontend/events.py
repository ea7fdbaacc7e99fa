"""SBT-Max event patches around features, for all features at once.

SBT-Max (the paper's event representation): ``num_bins`` temporal bins x 2 polarities, channel
``2 * bin + polarity``; each pixel holds the normalised time ``(t - t0) / window`` in (0, 1] of
the most recent event of that polarity in that bin, 0 where there is none. Only events near the
features are touched: events are sorted by integer pixel once, each feature takes the runs of
its patch rows by binary search, and one scatter-max fills every patch.
"""

from __future__ import annotations

import numpy as np

from evvo.errors import TrackingError

MAX_CANDIDATE_PAIRS = 2_000_000  # (feature, event) candidates :func:`patch_cells` holds at once
KEY_MAX_PX = 16_000  # pixel coordinates the sort key tells apart: [-2, KEY_MAX_PX]
assert (KEY_MAX_PX + 3) ** 2 < 2**31, "the row-major pixel key must fit an int32"


def sbt_max_patches(
    x: np.ndarray,
    y: np.ndarray,
    t_us: np.ndarray,
    p: np.ndarray,
    t0_us: int,
    t1_us: int,
    centers: np.ndarray,
    patch_size: int | tuple[int, int] = 31,
    num_bins: int = 5,
) -> np.ndarray:
    """SBT-Max patches of one event window around sub-pixel feature centres.

    Args:
        x, y: (M,) event pixel coordinates (integers or floats, e.g. rectified).
        t_us: (M,) event times in [t0_us, t1_us), us; p: (M,) polarity 0/1.
        centers: (N, 2) float feature positions (u, v) in the same pixel frame.
        patch_size: P (square) or (rows H, columns W) for a rectangle.

    Returns:
        (N, 2 * num_bins, H, W) float32; cell (i, j) of a patch covers pixels with
        ``floor(x - (u - W / 2)) == j`` and ``floor(y - (v - H / 2)) == i``.
    """
    if t1_us <= t0_us:
        raise TrackingError(f"event window [{t0_us}, {t1_us}) us is empty")
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    rows, size = (patch_size, patch_size) if np.isscalar(patch_size) else patch_size
    n = len(centers)
    if n == 0 or len(t_us) == 0:
        return np.zeros((n, 2 * num_bins, rows, size), np.float32)
    t_all = np.asarray(t_us)
    in_window = (t_all >= t0_us) & (t_all < t1_us)
    if not in_window.all():  # events outside the window would land in wrong channels
        x, y, t_us, p = (np.asarray(a)[in_window] for a in (x, y, t_us, p))
    cells = patch_cells(x, y, centers, rows, size)
    return sbt_max_from_cells(cells, t_us, p, t0_us, t1_us, n, (rows, size), num_bins)


def sbt_max_from_cells(
    cells: tuple[np.ndarray, ...],
    t_us: np.ndarray,
    p: np.ndarray,
    t0_us: int,
    t1_us: int,
    n: int,
    shape: tuple[int, int],
    num_bins: int = 5,
) -> np.ndarray:
    """SBT-Max patches (n, 2 * num_bins, rows, cols) from :func:`patch_cells` of events that
    all lie in [t0_us, t1_us) (so a caller that counted the cells need not find them again)."""
    rows, size = shape
    channels = 2 * num_bins
    out = np.zeros(n * channels * rows * size, np.float32)
    feature, event, row, col = cells
    if len(event) == 0:
        return out.reshape(n, channels, rows, size)
    tau = (np.asarray(t_us)[event] - t0_us) / (t1_us - t0_us)  # in [0, 1)
    bins = np.minimum((tau * num_bins).astype(np.int64), num_bins - 1)
    channel = 2 * bins + np.asarray(p)[event].astype(np.int64)
    value = np.maximum(tau, 1e-6).astype(np.float32)  # (0, 1]: 0 stays "no event"
    flat = ((feature * channels + channel) * rows + row) * size + col
    np.maximum.at(out, flat, value)
    return out.reshape(n, channels, rows, size)


def patch_event_counts(
    x: np.ndarray, y: np.ndarray, centers: np.ndarray, patch_size: int | tuple[int, int] = 31
) -> np.ndarray:
    """(N,) int: the number of events (x, y) (M,) inside each feature's P x P (or rows x cols)
    patch (the cells :func:`sbt_max_patches` fills)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    rows, cols = (patch_size, patch_size) if np.isscalar(patch_size) else patch_size
    feature, *_ = patch_cells(x, y, centers, rows, cols)
    return np.bincount(feature, minlength=len(centers))


def patch_cells(x, y, centers: np.ndarray, rows: int, size: int):
    """Every (feature, event) pair with the event inside the feature's rows x size patch, and
    the cell (row, col) it falls in: four (K,) int64 arrays. Events are sorted by their
    integer pixel, row-major, once; each row of a patch is then one run of that order, found
    by binary search, so only the events in the patch's bounding pixels are paired with it
    (not the whole image column above and below it) before the exact test on their float
    positions. Chunks of features of at most about
    ``MAX_CANDIDATE_PAIRS`` candidate pairs keep the memory bounded. The pairs' order within a
    cell is unspecified."""
    n = len(centers)
    empty = np.zeros(0, np.int64)
    if n == 0 or len(x) == 0:
        return empty, empty, empty, empty
    ex, ey = np.asarray(x), np.asarray(y)  # converted to float only where paired
    keys = _pixel_key(_key_floor(ey), _key_floor(ex))
    order = np.argsort(keys)  # the order within a pixel does not matter
    keys = keys[order]
    left = centers[:, 0] - size / 2
    top = centers[:, 1] - rows / 2
    # floor is monotone: an event in [left, left + size) x [top, top + rows) has its integer
    # column in [c0, c1] and its integer row in [r0, r0 + span)
    c0, c1 = _key_floor(left), _key_floor(left + size)
    span = rows + 1
    patch_rows = _key_floor(top)[:, None] + np.arange(span, dtype=np.int32)  # (n, span)
    lo = np.searchsorted(keys, _pixel_key(patch_rows, c0[:, None]), side="left").ravel()
    hi = np.searchsorted(keys, _pixel_key(patch_rows, c1[:, None]), side="right").ravel()
    counts = hi - lo  # (n * span,): one run per patch row
    if counts.sum() == 0:
        return empty, empty, empty, empty
    per_feature = counts.reshape(n, span).sum(axis=1)
    ends = np.cumsum(per_feature)
    cuts = np.searchsorted(
        ends, np.arange(MAX_CANDIDATE_PAIRS, ends[-1], MAX_CANDIDATE_PAIRS), "right"
    )
    parts = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, n], strict=True):
        if b > a:
            runs = slice(a * span, b * span)
            feature = np.repeat(np.arange(a, b), span)  # the feature of each run
            parts.append(
                _pairs_inside(feature, lo[runs], counts[runs], order, ex, ey, left, top, rows, size)
            )
    return tuple(np.concatenate(arrays) for arrays in zip(*parts, strict=True))


def _pairs_inside(run_feature, lo, counts, order, ex, ey, left, top, rows: int, size: int):
    """The (feature, event, row, col) of the events inside the patches, from runs
    ``order[lo:lo + counts]`` (M,) of candidate events, run ``k`` belonging to feature
    ``run_feature[k]``; without a Python loop."""
    feature = np.repeat(run_feature, counts)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    event = order[np.arange(counts.sum()) + starts]
    col = np.floor(ex[event] - left[feature])
    row = np.floor(ey[event] - top[feature])
    # compared as floats, before any cast: NaN is never inside (its int cast is platform-defined)
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < size)
    return (
        feature[inside],
        event[inside],
        row[inside].astype(np.int64),
        col[inside].astype(np.int64),
    )


def _key_floor(v) -> np.ndarray:
    """floor(v) as int32, clipped to [-2, KEY_MAX_PX] (NaN to -2): the pixel index the sort
    key uses. Clipping is monotone, so an event inside a patch stays among its candidates."""
    v = np.asarray(v)
    if v.dtype.kind in "iub":
        return np.clip(v, -2, KEY_MAX_PX).astype(np.int32)
    return np.fmin(np.fmax(np.floor(v), -2), KEY_MAX_PX).astype(np.int32)  # fmax: NaN -> -2


def _pixel_key(row: np.ndarray, column: np.ndarray) -> np.ndarray:
    """Pixel indices from :func:`_key_floor` (any shape) as one int32 that sorts row-major."""
    return (row + 2) * np.int32(KEY_MAX_PX + 3) + (column + 2)


def sbt_max_patches_loop(x, y, t_us, p, t0_us, t1_us, centers, patch_size=31, num_bins=5):
    """The same patches with a per-event Python loop, as the reference implementation builds
    them; kept as the benchmark baseline and the test oracle."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    channels = 2 * num_bins
    rows, cols = (patch_size, patch_size) if np.isscalar(patch_size) else patch_size
    out = np.zeros((len(centers), channels, rows, cols), np.float32)
    window = t1_us - t0_us
    for k, (u, v) in enumerate(centers):
        left, top = u - cols / 2, v - rows / 2
        for xi, yi, ti, pi in zip(x, y, t_us, p, strict=True):
            col, row = int(np.floor(xi - left)), int(np.floor(yi - top))
            if 0 <= col < cols and 0 <= row < rows:
                tau = (ti - t0_us) / window
                b = min(int(tau * num_bins), num_bins - 1)
                c = 2 * b + int(pi)
                out[k, c, row, col] = max(out[k, c, row, col], max(tau, 1e-6))
    return out
