import numpy as np
import pytest

from evvo.errors import TrackingError
from evvo.frontend.events import patch_event_counts, sbt_max_patches, sbt_max_patches_loop


def _events(rng, n, w=80, h=60, t0=1000, t1=11000):
    t = np.sort(rng.integers(t0, t1, n))
    return (
        rng.integers(0, w, n).astype(np.uint16),
        rng.integers(0, h, n).astype(np.uint16),
        t.astype(np.int64),
        rng.integers(0, 2, n).astype(np.int8),
    )


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_patches_equal_the_per_event_loop(seed):
    rng = np.random.default_rng(seed)
    x, y, t, p = _events(rng, 3000)
    centers = np.column_stack(
        [rng.uniform(-5, 85, 7), rng.uniform(-5, 65, 7)]
    )  # sub-pixel, some at borders
    fast = sbt_max_patches(x, y, t, p, 1000, 11000, centers, patch_size=15, num_bins=5)
    slow = sbt_max_patches_loop(x, y, t, p, 1000, 11000, centers, patch_size=15, num_bins=5)
    assert fast.shape == (7, 10, 15, 15) and fast.dtype == np.float32
    np.testing.assert_allclose(fast, slow, atol=1e-7)
    # rectangles (the disparity module's strip along the epipolar axis)
    fast = sbt_max_patches(x, y, t, p, 1000, 11000, centers, patch_size=(24, 9), num_bins=3)
    slow = sbt_max_patches_loop(x, y, t, p, 1000, 11000, centers, patch_size=(24, 9), num_bins=3)
    assert fast.shape == (7, 6, 24, 9)
    np.testing.assert_allclose(fast, slow, atol=1e-7)
    # rectified events: sub-pixel float positions, some left of and above the image, and on
    # the strips' ends (left = u - 7.5: the first column's start and the last column's end),
    # where the integer-column search must neither lose nor add any
    half = centers.copy()
    half[:, 0] = np.floor(half[:, 0]) + 0.5  # left on an integer
    left = half[:, 0] - 7.5
    ends = np.concatenate([left, left + 15 - 1e-3, left + 15, left - 1e-3])
    xf = np.concatenate([rng.uniform(-4.5, 84, len(x) - len(ends)), ends]).astype(np.float32)
    rows = np.tile(half[:, 1], 4)
    yf = np.concatenate([rng.uniform(-3.5, 63, len(x) - len(ends)), rows]).astype(np.float32)
    for c in (centers, half):
        fast = sbt_max_patches(xf, yf, t, p, 1000, 11000, c, patch_size=15, num_bins=5)
        slow = sbt_max_patches_loop(xf, yf, t, p, 1000, 11000, c, patch_size=15, num_bins=5)
        np.testing.assert_allclose(fast, slow, atol=1e-7)


def test_channel_layout_and_values():
    # one ON event in the last bin, one OFF event in the first bin, at the patch centre
    x = np.array([10, 10], np.uint16)
    y = np.array([20, 20], np.uint16)
    t = np.array([1000 + 500, 1000 + 9999], np.int64)
    p = np.array([0, 1], np.int8)
    patch = sbt_max_patches(x, y, t, p, 1000, 11000, np.array([[10.5, 20.5]]), patch_size=31)[0]
    assert patch[0, 15, 15] == pytest.approx(0.05)  # bin 0, OFF
    assert patch[2 * 4 + 1, 15, 15] == pytest.approx(0.9999)  # bin 4, ON
    assert np.count_nonzero(patch) == 2


def test_most_recent_event_wins_and_empty_inputs():
    x = np.array([3, 3, 3], np.uint16)
    y = np.array([3, 3, 3], np.uint16)
    t = np.array([0, 100, 150], np.int64)
    p = np.zeros(3, np.int8)
    patch = sbt_max_patches(x, y, t, p, 0, 1000, np.array([[3.5, 3.5]]), patch_size=5, num_bins=1)
    assert patch[0, 0, 2, 2] == pytest.approx(0.15)
    empty = sbt_max_patches(x[:0], y[:0], t[:0], p[:0], 0, 1000, np.array([[3.0, 3.0]]))
    assert empty.shape == (1, 10, 31, 31) and not empty.any()
    assert sbt_max_patches(x, y, t, p, 0, 1000, np.zeros((0, 2))).shape == (0, 10, 31, 31)
    with pytest.raises(TrackingError, match="empty"):
        sbt_max_patches(x, y, t, p, 10, 10, np.array([[3.0, 3.0]]))


def test_events_outside_the_window_are_ignored():
    x = np.array([5, 5, 5], np.uint16)
    y = np.array([5, 5, 5], np.uint16)
    t = np.array([-10, 500, 1200], np.int64)
    p = np.zeros(3, np.int8)
    patch = sbt_max_patches(x, y, t, p, 0, 1000, np.array([[5.5, 5.5]]), patch_size=5)
    assert np.count_nonzero(patch) == 1 and patch.max() == pytest.approx(0.5)


def test_patch_event_counts_match_a_brute_force_count():
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 100, 500).astype(np.float32)
    y = rng.uniform(0, 80, 500).astype(np.float32)
    centers = rng.uniform(0, 100, (7, 2))
    counts = patch_event_counts(x, y, centers, 31)
    left, top = centers[:, :1] - 15.5, centers[:, 1:] - 15.5
    col, row = np.floor(x[None] - left), np.floor(y[None] - top)
    brute = ((col >= 0) & (col < 31) & (row >= 0) & (row < 31)).sum(1)
    np.testing.assert_array_equal(counts, brute)
    assert patch_event_counts(x[:0], y[:0], centers).tolist() == [0] * 7


def test_patch_cells_in_chunks_give_the_same_pairs(monkeypatch):
    """Many features on dense events: the pairs are built a chunk of features at a time
    (bounded memory), with the same result as in one pass."""
    import evvo.frontend.events as events

    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 200, 20_000), rng.uniform(0, 100, 20_000)
    centers = np.column_stack([rng.uniform(0, 200, 50), rng.uniform(0, 100, 50)])
    whole = events.patch_cells(x, y, centers, 21, 11)
    monkeypatch.setattr(events, "MAX_CANDIDATE_PAIRS", 3_000)  # about 3 features per chunk
    chunked = events.patch_cells(x, y, centers, 21, 11)
    assert len(whole[0]) > 1000
    for a, b in zip(whole, chunked, strict=True):
        np.testing.assert_array_equal(a, b)


def test_patch_cells_at_row_ends_nan_and_far_positions_match_a_brute_force_count():
    """The row-major search must neither lose nor add events on a patch's first and last rows
    (tops on an integer and just below one), and NaN or far-off positions (beyond the sort
    key's range) are never inside a patch near the image."""
    rng = np.random.default_rng(11)
    centers = np.column_stack([rng.uniform(0, 60, 6), rng.uniform(0, 40, 6)])
    centers[:3, 1] = np.floor(centers[:3, 1]) + 0.5  # top = v - 7.5 on an integer
    top = centers[:, 1] - 7.5
    ends_y = np.concatenate([top, top + 15 - 1e-3, top + 15, top - 1e-3])
    ends_x = np.tile(centers[:, 0], 4)
    x = np.concatenate([rng.uniform(-3, 63, 2000), ends_x, [np.nan, 5.0, 40_000.0, -40_000.0]])
    y = np.concatenate([rng.uniform(-3, 43, 2000), ends_y, [5.0, np.nan, 10.0, 10.0]])
    far = np.array([[np.nan, 10.0], [40_000.0, 10.0]])
    counts = patch_event_counts(x, y, np.vstack([centers, far]), 15)
    left, tops = centers[:, :1] - 7.5, centers[:, 1:] - 7.5
    with np.errstate(invalid="ignore"):
        col, row = np.floor(x[None] - left), np.floor(y[None] - tops)
        brute = ((col >= 0) & (col < 15) & (row >= 0) & (row < 15)).sum(1)
    np.testing.assert_array_equal(counts[:6], brute)
    assert counts[6] == 0  # a NaN centre sees nothing
    assert counts[7] == 1  # the event at 40,000 px is in the patch there, nothing else
