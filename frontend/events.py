"""SBT-Max event patches around features, for all features at once.

SBT-Max (the paper's event representation): ``num_bins`` temporal bins x 2 polarities, channel
``2 * bin + polarity``; each pixel holds the normalised time ``(t - t0) / window`` in (0, 1] of
the most recent event of that polarity in that bin, 0 where there is none. Only events near the
features are touched: events are sorted by integer column once, each feature takes its column
strip by binary search, and one scatter-max fills every patch.
"""

from __future__ import annotations

import numpy as np

from evvo.errors import TrackingError

MAX_STRIP_PAIRS = 2_000_000  # (feature, event) pairs :func:`patch_cells` holds at once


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
    the cell (row, col) it falls in: four (K,) int64 arrays. Events are sorted by integer
    column once (numpy's radix sort of int16: several times faster than sorting the float
    positions), each feature takes the columns its strip touches by binary search, then one
    vectorised pass keeps the events inside, for chunks of features of at most about
    ``MAX_STRIP_PAIRS`` strip pairs (bounded memory). The pairs' order within a cell is
    unspecified."""
    n = len(centers)
    empty = np.zeros(0, np.int64)
    if n == 0 or len(x) == 0:
        return empty, empty, empty, empty
    ex = np.asarray(x, dtype=np.float64)
    column = _int16_floor(ex)
    order = np.argsort(column, kind="stable")
    xs = column[order]
    left = centers[:, 0] - size / 2
    # floor is monotone: an event in [left, left + size) has its column in these bounds
    lo = np.searchsorted(xs, _int16_floor(left), side="left")
    hi = np.searchsorted(xs, _int16_floor(left + size), side="right")
    counts = hi - lo
    if counts.sum() == 0:
        return empty, empty, empty, empty
    ey = np.asarray(y, dtype=np.float64)
    top = centers[:, 1] - rows / 2
    # the strips' pairs in chunks of features of at most about MAX_STRIP_PAIRS (dense events
    # and many features: hundreds of MB of pairs, of which a few per cent lie inside)
    ends = np.cumsum(counts)
    cuts = np.searchsorted(ends, np.arange(MAX_STRIP_PAIRS, ends[-1], MAX_STRIP_PAIRS), "right")
    parts = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, n], strict=True):
        if b > a:
            chunk = np.arange(a, b)
            parts.append(
                _pairs_inside(chunk, lo[a:b], counts[a:b], order, ex, ey, left, top, rows, size)
            )
    return tuple(np.concatenate(arrays) for arrays in zip(*parts, strict=True))


def _pairs_inside(features, lo, counts, order, ex, ey, left, top, rows: int, size: int):
    """The (feature, event, row, col) of the events inside the patches of ``features`` (M,),
    from their column strips ``order[lo:lo + counts]``, without a Python loop."""
    feature = np.repeat(features, counts)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    event = order[np.arange(counts.sum()) + starts]
    col = np.floor(ex[event] - left[feature]).astype(np.int64)
    row = np.floor(ey[event] - top[feature]).astype(np.int64)
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < size)
    return feature[inside], event[inside], row[inside], col[inside]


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


def _int16_floor(v: np.ndarray) -> np.ndarray:
    """floor(v) as int16, clipped to its range (far beyond any image; NaN to its bottom)."""
    return np.clip(np.nan_to_num(np.floor(v), nan=-32768.0), -32768, 32767).astype(np.int16)
