"""The writer produces the exact M3ED layout (dtypes, shapes, LZF, chunking, byte strings)."""

import h5py
import numpy as np

from evvo.sequence.writer import EVENT_CHUNK


def test_data_file_layout(make_sequence):
    path = make_sequence(num_events=100_000, duration_us=400_000)
    with h5py.File(path, "r") as f:
        assert {"version", "creation_date"} <= set(f.attrs)
        ev = f["prophesee/left"]
        for key, dtype in (("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8)):
            assert ev[key].dtype == dtype and ev[key].ndim == 1
            assert ev[key].compression == "lzf" and ev[key].chunks == (EVENT_CHUNK,)
        ms = ev["ms_map_idx"]
        assert ms.dtype == np.uint64 and ms.compression is None
        t = ev["t"][()]
        k = np.arange(len(ms))
        np.testing.assert_array_equal(ms[()], np.searchsorted(t, k * 1000, side="left"))
        frames = f["ovc/left/data"]
        assert frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[3] == 1
        assert frames.chunks == (1, *frames.shape[1:3], 1) and frames.compression == "lzf"
        ts = f["ovc/ts"][()]
        assert ts.dtype == np.int64 and len(ts) == frames.shape[0]
        ts_map = f["ovc/ts_map_prophesee_left_t"][()]
        assert ts_map.dtype == np.uint64
        np.testing.assert_array_equal(ts_map, np.searchsorted(t, ts, side="left"))
        calib = f["ovc/left/calib"]
        assert calib["camera_model"][()] == b"pinhole"
        assert calib["distortion_model"][()] == b"radtan"
        assert calib["intrinsics"].shape == (4,) and calib["intrinsics"].dtype == np.float64
        assert calib["distortion_coeffs"].shape == (4,)
        assert calib["resolution"].dtype == np.int64
        assert calib["T_to_prophesee_left"].shape == (4, 4)
        np.testing.assert_array_equal(f["prophesee/left/calib/T_to_prophesee_left"][()], np.eye(4))


def test_gt_file_layout(make_sequence):
    path = make_sequence(depth_gt=True)
    for suffix in ("pose_gt", "depth_gt"):
        with h5py.File(path.parent / f"seq_{suffix}.h5", "r") as f:
            assert f["Cn_T_C0"].shape[1:] == (4, 4) and f["ts"].dtype == np.int64
            np.testing.assert_allclose(f["Cn_T_C0"][0], np.eye(4), atol=1e-12)
            assert f.attrs["cam_name"] == "/prophesee/left"
    with h5py.File(path.parent / "seq_depth_gt.h5", "r") as f:
        depth = f["depth/prophesee/left"]
        assert depth.dtype == np.float32 and depth.shape[0] == len(f["ts"])


def test_colour_frame_camera_layout(tmp_path, rig):
    """``/ovc/rgb`` as in M3ED: (F, H, W, 3) uint8 BGR, one frame or a batch at a time; a frame
    of the wrong shape is refused."""
    from dataclasses import replace

    import pytest

    from evvo.errors import SequenceError
    from evvo.sequence.writer import M3EDWriter

    calib = replace(rig[1], name="ovc/rgb")
    w, h = calib.resolution
    frames = np.random.default_rng(0).integers(0, 256, (3, h, w, 3), dtype=np.uint8)
    path = tmp_path / "rgb_data.h5"
    with M3EDWriter(path) as writer:
        writer.add_frame_camera(calib, frames[:2], channels=3)
        writer.append_frames("ovc/rgb", frames[2])
        with pytest.raises(SequenceError, match="do not match"):
            writer.append_frames("ovc/rgb", frames[0, ..., 0])
    with h5py.File(path, "r") as f:
        data = f["ovc/rgb/data"]
        assert data.shape == (3, h, w, 3) and data.chunks == (1, h, w, 3)
        np.testing.assert_array_equal(data[()], frames)
