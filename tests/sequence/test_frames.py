from dataclasses import replace

import h5py
import numpy as np
import pytest

from evvo.errors import SequenceError
from evvo.sequence.m3ed import Sequence


def test_frames_by_index_and_time(make_sequence):
    path = make_sequence()
    with h5py.File(path, "r") as f:
        raw = f["ovc/left/data"][()]
        ts = f["ovc/ts"][()]
    assert raw.ndim == 4 and raw.shape[3] == 1
    with Sequence.open(path) as seq:
        frames = seq.frames("ovc/left")
        assert len(frames) == len(ts)
        frame = frames[3]
        assert frame.image.shape == raw.shape[1:3] and frame.image.dtype == np.uint8
        np.testing.assert_array_equal(frame.image, raw[3, :, :, 0])
        assert frame.t_us == ts[3]
        assert frames.index_nearest(int(ts[2]) + 15_000) == 2
        assert frames.index_nearest(int(ts[2]) + 25_000) == 3
        assert frames.index_before(int(ts[2]) - 1) == 1
        assert frames.index_before(int(ts[0]) - 1) == -1
        assert list(frames.indices_between(int(ts[1]), int(ts[4]))) == [1, 2, 3]
        assert frames.at(int(ts[5])).index == 5
        assert frames[-1].index == len(ts) - 1
        with pytest.raises(SequenceError, match="out of range"):
            frames[len(ts)]


def test_frame_stamps_must_not_decrease(make_sequence, edit_h5):
    path = make_sequence()
    edit_h5(path, lambda f: f["ovc/ts"].__setitem__(slice(4, 5), 0))
    with (
        Sequence.open(path) as seq,
        pytest.raises(SequenceError, match="ovc/ts: timestamps decrease"),
    ):
        seq.frames()


def test_frame_resolution_must_match_calibration(make_sequence, edit_h5):
    path = make_sequence()
    edit_h5(path, lambda f: f["ovc/left/calib/resolution"].__setitem__(slice(None), [10, 10]))
    with Sequence.open(path) as seq, pytest.raises(SequenceError, match="calib/resolution"):
        seq.frames()


def test_wrong_frame_dtype(make_sequence, edit_h5):
    path = make_sequence()

    def to_float(f):
        data = f["ovc/left/data"][()]
        del f["ovc/left/data"]
        f.create_dataset("ovc/left/data", data=data.astype(np.float32))

    edit_h5(path, to_float)
    with Sequence.open(path) as seq, pytest.raises(SequenceError, match="ovc/left/data"):
        seq.frames()


def test_imu_gaps_are_dropped(make_sequence):
    with Sequence.open(make_sequence(imu_gaps=True)) as seq:
        imu = seq.imu()
    assert imu is not None
    assert np.all(np.isfinite(imu.accel_mps2)) and np.all(np.isfinite(imu.omega_radps))
    assert np.all(imu.t_us >= 0) and np.all(np.diff(imu.t_us) > 0)
    assert imu.accel_mps2.shape == (len(imu.t_us), 3)
    assert imu.T_pl_imu.shape == (4, 4)


def test_imu_is_optional(make_sequence, edit_h5):
    path = make_sequence()
    edit_h5(path, lambda f: f.__delitem__("ovc/imu"))
    with Sequence.open(path) as seq:
        assert seq.imu() is None


def test_colour_camera_frames_are_grayscale_and_counted(make_sequence, edit_h5, rig):
    """Real M3ED files carry ``/ovc/rgb`` (F, H, W, 3) BGR: read as grayscale, and ``info``
    counts its frames like the others'."""
    import cv2

    from evvo.sequence.writer import write_calibration

    path = make_sequence()
    rng = np.random.default_rng(3)

    def add_rgb(f):
        calib = replace(rig[1], name="ovc/rgb")
        w, h = calib.resolution
        group = f.require_group("ovc/rgb")
        write_calibration(group, calib)
        n = len(f["ovc/ts"])
        group.create_dataset("data", data=rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8))

    edit_h5(path, add_rgb)
    with h5py.File(path, "r") as f:
        bgr = f["ovc/rgb/data"][2]
    with Sequence.open(path) as seq:
        frames = seq.frames("ovc/rgb")
        assert frames.channels == 3 and (frames.width, frames.height) == rig[1].resolution
        image = frames[2].image
        assert image.shape == bgr.shape[:2] and image.dtype == np.uint8
        np.testing.assert_array_equal(image, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
        info = seq.info()
    assert info["cameras"]["ovc/rgb"]["num_frames"] == len(frames)
    assert info["cameras"]["ovc/left"]["num_frames"] == len(frames)


def test_frames_with_two_channels_are_refused(make_sequence, edit_h5):
    path = make_sequence()

    def two_channels(f):
        data = f["ovc/left/data"][()]
        del f["ovc/left/data"]
        f.create_dataset("ovc/left/data", data=np.concatenate([data, data], axis=3))

    edit_h5(path, two_channels)
    with Sequence.open(path) as seq, pytest.raises(SequenceError, match="or \\(F, H, W, 3\\)"):
        seq.frames()
