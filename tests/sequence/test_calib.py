import numpy as np
import pytest

from evvo.errors import CalibrationError, SequenceError
from evvo.sequence.calib import check_rigid, invert_se3
from evvo.sequence.m3ed import Sequence


def test_calibration_is_read_as_written(make_sequence, rig):
    event, frame = rig
    with Sequence.open(make_sequence()) as seq:
        cams = seq.cameras
    assert set(cams) == {"prophesee/left", "ovc/left"}
    got = cams["ovc/left"]
    np.testing.assert_array_equal(got.intrinsics, frame.intrinsics)
    np.testing.assert_array_equal(got.distortion, frame.distortion)
    np.testing.assert_array_equal(got.T_pl_cam, frame.T_pl_cam)
    assert got.resolution == frame.resolution
    assert got.camera_model == "pinhole" and got.distortion_model == "radtan"
    assert cams["prophesee/left"].resolution == event.resolution


def test_transform_between_sensors(rig):
    event, frame = rig
    T_frame_event = frame.T_this_other(event)
    np.testing.assert_allclose(T_frame_event, invert_se3(frame.T_pl_cam), atol=1e-12)
    np.testing.assert_allclose(event.T_this_other(frame) @ T_frame_event, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_se3(frame.T_pl_cam) @ frame.T_pl_cam, np.eye(4), atol=1e-12)


def test_sequence_transform_between_any_two_sensors(make_sequence, rig):
    _, frame = rig
    with Sequence.open(make_sequence()) as seq:
        T_pl_ovc = seq.transform("prophesee/left", "ovc/left")
        T_ovc_pl = seq.transform("ovc/left", "prophesee/left")
    np.testing.assert_allclose(T_pl_ovc, frame.T_pl_cam, atol=1e-12)
    np.testing.assert_allclose(T_ovc_pl @ T_pl_ovc, np.eye(4), atol=1e-12)


def test_transform_to_the_imu(make_sequence):
    with Sequence.open(make_sequence()) as seq:
        T = seq.transform("ovc/imu", "ovc/left")
        np.testing.assert_allclose(T, seq.calibration("ovc/left").T_pl_cam, atol=1e-12)


def test_project_unproject_round_trip(rig):
    _, frame = rig
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-1, 1, 100), rng.uniform(-0.7, 0.7, 100), np.full(100, 2.0)])
    uv = frame.project(p)
    np.testing.assert_allclose(frame.unproject(uv), p[:, :2] / 2.0, atol=1e-9)
    assert frame.project(np.zeros((0, 3))).shape == (0, 2)


def test_non_rigid_transform_is_rejected():
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(CalibrationError, match="not a rigid"):
        check_rigid(T, "x")
    with pytest.raises(CalibrationError, match="not a rigid transform"):
        check_rigid(np.full((4, 4), np.nan), "x")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f["ovc/left/calib"].__delitem__("intrinsics"), "missing dataset 'intrinsics'"),
        (lambda f: f["ovc/left"].__delitem__("calib"), "missing group 'calib'"),
        (lambda f: f["ovc/left/calib/T_to_prophesee_left"].__setitem__((0, 0), 5.0), "not a rigid"),
        (
            lambda f: (
                f["ovc/left/calib"].__delitem__("intrinsics"),
                f["ovc/left/calib"].create_dataset("intrinsics", data=np.ones(3)),
            ),
            r"intrinsics: shape \(3,\), expected \(4\)",
        ),
        (
            lambda f: (
                f["ovc/left/calib"].__delitem__("camera_model"),
                f["ovc/left/calib"].create_dataset("camera_model", data=b"fisheye"),
            ),
            "unsupported model 'fisheye'",
        ),
    ],
)
def test_bad_calibration(make_sequence, edit_h5, edit, message):
    path = make_sequence()
    edit_h5(path, edit)
    with Sequence.open(path) as seq, pytest.raises(SequenceError, match=message):
        seq.cameras


def test_aligned_rig_detection(make_sequence, edit_h5):
    path = make_sequence()
    with Sequence.open(path) as seq:
        assert not seq.is_aligned_rig()  # the fixture's frame camera sits 7 cm above

    def align(f):
        for key in ("intrinsics", "distortion_coeffs", "resolution"):
            del f[f"ovc/left/calib/{key}"]
            f[f"ovc/left/calib/{key}"] = f[f"prophesee/left/calib/{key}"][()]
        f["ovc/left/calib/T_to_prophesee_left"][...] = np.eye(4)

    edit_h5(path, align)
    with Sequence.open(path) as seq:
        assert seq.is_aligned_rig()
