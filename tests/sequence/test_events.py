import itertools

import h5py
import numpy as np
import pytest

from evvo.errors import SequenceError
from evvo.sequence.events import EventStream, _clean_ms_map
from evvo.sequence.m3ed import Sequence


def _all_events(path):
    with h5py.File(path, "r") as f:
        g = f["prophesee/left"]
        return {k: g[k][()] for k in "xytp"}


@pytest.mark.parametrize("fast_io", [True, False])
def test_slices_match_brute_force_on_random_windows(make_sequence, fast_io):
    path = make_sequence(num_events=200_000, duration_us=300_000, gap=(100_000, 150_500))
    ref = _all_events(path)
    rng = np.random.default_rng(1)
    with Sequence.open(path, fast_io=fast_io) as seq:
        stream = seq.events()
        for _ in range(200):
            t0 = int(rng.integers(-2000, 310_000))
            t1 = t0 + int(rng.integers(0, 60_000))
            window = stream.read(t0, t1)
            mask = (ref["t"] >= t0) & (ref["t"] < t1)
            np.testing.assert_array_equal(window.t_us, ref["t"][mask])
            np.testing.assert_array_equal(window.x, ref["x"][mask])
            np.testing.assert_array_equal(window.y, ref["y"][mask])
            np.testing.assert_array_equal(window.p, ref["p"][mask])
            assert window.t_us.dtype == np.int64 and window.x.dtype == np.uint16


@pytest.mark.parametrize("fast_io", [True, False])
def test_windows_cover_every_event_once(make_sequence, fast_io):
    path = make_sequence(num_events=150_000, duration_us=200_000, gap=(50_000, 90_000))
    ref = _all_events(path)
    with Sequence.open(path, fast_io=fast_io) as seq:
        windows = list(seq.events().windows(7_000))
    t = np.concatenate([w.t_us for w in windows])
    np.testing.assert_array_equal(t, ref["t"])
    assert all(w.t1_us - w.t0_us <= 7_000 for w in windows)
    assert any(len(w) == 0 for w in windows), "the gap must yield empty windows"
    for a, b in itertools.pairwise(windows):
        assert a.t1_us == b.t0_us


def test_window_iterator_respects_range(make_sequence):
    path = make_sequence()
    with Sequence.open(path) as seq:
        windows = list(seq.events().windows(10_000, 20_000, 55_000))
    assert [(w.t0_us, w.t1_us) for w in windows] == [
        (20_000, 30_000),
        (30_000, 40_000),
        (40_000, 50_000),
        (50_000, 55_000),
    ]
    assert all(((w.t_us >= w.t0_us) & (w.t_us < w.t1_us)).all() for w in windows)


def test_ms_map_zero_fill_after_last_event_is_clamped():
    raw = np.array([0, 0, 3, 7, 9, 0, 0], dtype=np.uint64)
    np.testing.assert_array_equal(_clean_ms_map(raw, 12), [0, 0, 3, 7, 9, 12, 12])
    with pytest.raises(SequenceError, match="entry 3 decreases"):
        _clean_ms_map(np.array([0, 3, 7, 2, 9], dtype=np.uint64), 12)


def test_all_events_in_the_first_millisecond(make_sequence, edit_h5):
    path = make_sequence(num_events=50, duration_us=900)

    def zero_fill(f):
        del f["prophesee/left/ms_map_idx"]
        f.create_dataset("prophesee/left/ms_map_idx", data=np.zeros(30, np.uint64))

    edit_h5(path, zero_fill)
    with Sequence.open(path) as seq:
        events = seq.events()
        assert len(events.read(0, 1000)) == 50
        assert len(events.read(1000, 30_000)) == 0
        assert sum(len(w) for w in events.windows(300)) == 50


def test_zero_filled_map_tail_in_file(make_sequence, edit_h5):
    path = make_sequence(duration_us=100_000)

    def pad_with_zeros(f):
        ms = f["prophesee/left/ms_map_idx"][()]
        del f["prophesee/left/ms_map_idx"]
        f.create_dataset(
            "prophesee/left/ms_map_idx", data=np.concatenate([ms, np.zeros(50, ms.dtype)])
        )

    edit_h5(path, pad_with_zeros)
    ref = _all_events(path)
    with Sequence.open(path) as seq:
        window = seq.events().read(90_000, 200_000)
    np.testing.assert_array_equal(window.t_us, ref["t"][ref["t"] >= 90_000])


def test_decreasing_timestamps_give_one_line_error(make_sequence, edit_h5):
    path = make_sequence()
    edit_h5(path, lambda f: f["prophesee/left/t"].__setitem__(slice(100, 101), 10**5))
    with Sequence.open(path) as seq:
        with pytest.raises(SequenceError, match="decrease|does not match"):
            for _ in seq.events().windows(50_000):
                pass


def test_window_larger_than_cap_is_refused(make_sequence):
    path = make_sequence(num_events=5_000)
    with Sequence.open(path, max_events_per_window=1_000) as seq:
        with pytest.raises(SequenceError, match="max_events_per_window"):
            seq.events().read(0, 10**6)


def test_empty_event_array(make_sequence, edit_h5):
    path = make_sequence(num_events=0)
    with Sequence.open(path) as seq:
        stream = seq.events()
        assert len(stream) == 0
        with pytest.raises(SequenceError, match="event array is empty"):
            stream.read(0, 1000)


def test_inconsistent_ms_map_is_reported(make_sequence, edit_h5):
    path = make_sequence()

    def shift(f):
        ms = f["prophesee/left/ms_map_idx"][()]
        del f["prophesee/left/ms_map_idx"]
        f.create_dataset("prophesee/left/ms_map_idx", data=ms[:-100])

    edit_h5(path, shift)
    with pytest.raises(SequenceError, match="ms_map_idx: .* do not cover"):
        Sequence.open(path).events()


def test_event_stream_requires_equal_lengths(make_sequence, edit_h5):
    path = make_sequence()

    def shorten(f):
        p = f["prophesee/left/p"][()]
        del f["prophesee/left/p"]
        f.create_dataset("prophesee/left/p", data=p[:-1])

    edit_h5(path, shorten)
    with h5py.File(path, "r") as f, pytest.raises(SequenceError, match="different lengths"):
        EventStream(f["prophesee/left"], "prophesee/left")


def test_xy_property(make_sequence):
    with Sequence.open(make_sequence()) as seq:
        w = seq.events().read(0, 50_000)
    assert w.xy.shape == (len(w), 2) and w.xy.dtype == np.float32
    np.testing.assert_array_equal(w.xy[:, 0], w.x)


def test_fast_reader_is_used_when_available(make_sequence):
    from evvo.sequence.chunks import LzfChunkReader, fast_path_available

    if not fast_path_available():
        pytest.skip("python-lzf not installed (pip install evvo[fast])")
    with Sequence.open(make_sequence()) as seq:
        readers = seq.events()._readers
    assert all(isinstance(r, LzfChunkReader) for r in readers.values())


@pytest.mark.parametrize("fast_io", [True, False])
def test_corrupt_chunk_is_reported(make_sequence, fast_io):
    path = make_sequence(num_events=100_000)
    with h5py.File(path, "r") as f:
        info = f["prophesee/left/x"].id.get_chunk_info(1)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * 64)
    with Sequence.open(path, fast_io=fast_io) as seq:
        with pytest.raises(SequenceError, match="prophesee/left/x: cannot read"):
            seq.events().read(0, 400_000)
