import h5py
import numpy as np
import pytest

from evvo.errors import GroundTruthError, SequenceError
from evvo.sequence.calib import invert_se3
from evvo.sequence.m3ed import Sequence


@pytest.mark.parametrize("ts_dtype", [np.int64, np.float64])
def test_pose_interpolation_matches_known_motion(make_sequence, known_motion, ts_dtype):
    path = make_sequence(ts_dtype=ts_dtype, duration_us=600_000)
    with Sequence.open(path) as seq:
        gt = seq.pose_gt
    assert gt.t_us.dtype == np.int64
    np.testing.assert_allclose(gt.T_world_cam[0], np.eye(4), atol=1e-12)
    t = np.linspace(gt.t_us[0], gt.t_us[-1], 37)
    T = gt.interpolate(t)
    np.testing.assert_allclose(T, known_motion(t - gt.t_us[0]), atol=1e-9)
    assert gt.rate_hz == pytest.approx(10.0)


def test_file_stores_inverse_poses(make_sequence):
    path = make_sequence()
    with Sequence.open(path) as seq:
        gt = seq.pose_gt
        pose_path = seq.paths.pose_gt
    with h5py.File(pose_path, "r") as f:
        Cn_T_C0 = f["Cn_T_C0"][()]
    np.testing.assert_allclose(
        gt.T_world_cam @ Cn_T_C0, np.tile(np.eye(4), (len(gt), 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(invert_se3(invert_se3(Cn_T_C0)), Cn_T_C0, atol=1e-12)


def test_interpolation_outside_range(make_sequence):
    with Sequence.open(make_sequence()) as seq:
        gt = seq.pose_gt
    with pytest.raises(GroundTruthError, match="outside the GT range"):
        gt.interpolate(gt.t_us[-1] + 1)
    assert gt.covers(np.array([gt.t_us[0], gt.t_us[-1] + 1])).tolist() == [True, False]


def test_sequence_without_gt_works(make_sequence):
    with Sequence.open(make_sequence(pose_gt=False)) as seq:
        assert seq.pose_gt is None
        assert not seq.has_pose_gt and not seq.has_depth_gt
        assert seq.depth_gt is None
        assert seq.info()["has_pose_gt"] is False


def test_depth_gt(make_sequence):
    path = make_sequence(pose_gt=False, depth_gt=True)
    with Sequence.open(path) as seq:
        assert seq.has_pose_gt, "poses are read from _depth_gt.h5 when _pose_gt.h5 is absent"
        depth = seq.depth_gt
        assert len(depth) == len(seq.pose_gt)
        d = depth[depth.index_nearest(250_000)]
        assert d.shape == (48, 64) and d.dtype == np.float32
        assert np.isinf(d[0, 0]) and d[15, 20] == pytest.approx(3.5)


def test_non_rigid_pose_is_rejected(make_sequence, edit_h5):
    path = make_sequence()
    pose_path = path.parent / "seq_pose_gt.h5"
    edit_h5(pose_path, lambda f: f["Cn_T_C0"].__setitem__((2, 0, 0), 3.0))
    with (
        Sequence.open(path) as seq,
        pytest.raises(SequenceError, match=r"not a rigid transform \(pose 2\)"),
    ):
        seq.pose_gt


def test_pose_count_must_match_stamps(make_sequence, edit_h5):
    path = make_sequence()
    pose_path = path.parent / "seq_pose_gt.h5"

    def drop(f):
        ts = f["ts"][()]
        del f["ts"]
        f.create_dataset("ts", data=ts[:-1])

    edit_h5(pose_path, drop)
    with Sequence.open(path) as seq, pytest.raises(SequenceError, match="poses for"):
        seq.pose_gt
