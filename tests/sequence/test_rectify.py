import dataclasses

import cv2
import numpy as np
import pytest

from evvo.errors import CalibrationError
from evvo.sequence.rectify import DisparityAxis, rectify_pair


def _grid(calib, step=4):
    u, v = np.meshgrid(np.arange(0, calib.width, step), np.arange(0, calib.height, step))
    return np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)


def test_m3ed_rig_rectifies_vertically(rig):
    event, frame = rig
    rect = rectify_pair(event, frame)
    assert rect.axis == DisparityAxis.v
    assert rect.baseline_m == pytest.approx(np.linalg.norm(frame.T_pl_cam[:3, 3]))


def test_side_by_side_rig_rectifies_horizontally(rig):
    event, frame = rig
    T = frame.T_pl_cam.copy()
    T[:3, 3] = [0.1, 0.003, 0.0]
    rect = rectify_pair(event, dataclasses.replace(frame, T_pl_cam=T))
    assert rect.axis == DisparityAxis.u
    assert rect.baseline_m == pytest.approx(np.linalg.norm(T[:3, 3]))


@pytest.mark.parametrize("which", ["event", "frame"])
def test_rectify_unrectify_round_trip(rig, which):
    rect = rectify_pair(*rig, alpha=0.0)
    cam = getattr(rect, which)
    uv = _grid(cam.calib, step=3)
    back = cam.unrectify_points(cam.rectify_points(uv))
    assert np.abs(back - uv).max() < 0.01


@pytest.mark.parametrize("offset", [(0.002, -0.07, 0.001), (0.08, 0.002, -0.003)])
def test_rectified_disparity_equals_f_b_over_z(rig, offset):
    event, frame = rig
    T = frame.T_pl_cam.copy()
    T[:3, 3] = offset
    frame = dataclasses.replace(frame, T_pl_cam=T)
    rect = rectify_pair(event, frame)
    rng = np.random.default_rng(0)
    z = rng.uniform(1.0, 10.0, 200)
    p_event = np.column_stack([rng.uniform(-0.3, 0.3, 200) * z, rng.uniform(-0.2, 0.2, 200) * z, z])
    T_frame_event = frame.T_this_other(event)
    p_frame = p_event @ T_frame_event[:3, :3].T + T_frame_event[:3, 3]
    uv_e = rect.event.rectify_points(event.project(p_event))
    uv_f = rect.frame.rectify_points(frame.project(p_frame))
    other = 1 - int(rect.axis)
    np.testing.assert_allclose(uv_e[:, other], uv_f[:, other], atol=1e-6)
    z_rect = (p_event @ rect.event.R_rect_cam.T)[:, 2]
    np.testing.assert_allclose(
        rect.disparity(uv_e, uv_f), rect.depth_to_disparity(z_rect), rtol=1e-6
    )
    assert np.all(rect.disparity(uv_e, uv_f) > 0)
    np.testing.assert_allclose(
        rect.frame_from_event(uv_e, rect.disparity(uv_e, uv_f)), uv_f, atol=1e-9
    )
    np.testing.assert_allclose(rect.disparity_to_depth(rect.depth_to_disparity(z_rect)), z_rect)


def test_event_lookup_table_matches_point_rectification(rig):
    rect = rectify_pair(*rig)
    rng = np.random.default_rng(2)
    x = rng.integers(0, rig[0].width, 500).astype(np.uint16)
    y = rng.integers(0, rig[0].height, 500).astype(np.uint16)
    fast = rect.event.rectify_events(x, y)
    slow = rect.event.rectify_points(np.column_stack([x, y]))
    assert fast.dtype == np.float32 and fast.shape == (500, 2)
    np.testing.assert_allclose(fast, slow, atol=1e-3)
    with pytest.raises(CalibrationError, match="outside"):
        rect.event.rectify_events(np.array([rig[0].width], np.uint16), np.array([0], np.uint16))


def test_rectified_image_samples_raw_image_at_unrectified_points(rig):
    rect = rectify_pair(*rig, alpha=0.0)
    cam = rect.frame
    w, h = cam.calib.resolution
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    image = (2.0 * u + v).astype(np.float32)  # linear, so bilinear sampling is exact
    out = cam.rectify_image(image)
    assert out.shape == (rect.size[1], rect.size[0])
    uv_rect = np.array([[10.0, 12.0], [30.0, 20.0], [50.0, 30.0]])
    raw = cam.unrectify_points(uv_rect)
    expected = 2.0 * raw[:, 0] + raw[:, 1]
    got = out[uv_rect[:, 1].astype(int), uv_rect[:, 0].astype(int)]
    np.testing.assert_allclose(got, expected, atol=0.05)
    assert cam.rectify_image(image, cv2.INTER_NEAREST).shape == out.shape
    map_u, map_v = cam.maps()
    assert map_u.shape == map_v.shape == (rect.size[1], rect.size[0])
    np.testing.assert_allclose([map_u[12, 10], map_v[12, 10]], raw[0], atol=0.01)


def test_aligned_rig_has_no_baseline(rig):
    event, _ = rig
    with pytest.raises(CalibrationError, match="no stereo baseline"):
        rectify_pair(event, dataclasses.replace(event, name="ovc/left"))


def _share_inside(points: np.ndarray, size: tuple[int, int], tol: float = 1e-3) -> float:
    w, h = size
    x, y = points[:, 0], points[:, 1]
    return float(
        np.mean((x >= -0.5 - tol) & (x <= w - 0.5 + tol) & (y >= -0.5 - tol) & (y <= h - 0.5 + tol))
    )


def test_each_camera_rectification_fits_both_images_of_different_sizes():
    """M3ED's pair: a 1280x800 frame camera beside the 1280x720 event camera. OpenCV takes one
    image size for both, so the frame camera counts as 720 rows and the crop at ``alpha`` 0
    leaves out a fifth of the event camera. From each camera's own size, every rectified pixel
    is still inside both images, far more of the event camera is in view, and at ``alpha`` 1
    every pixel of both images is in the rectified one."""
    from evvo.tools.simulate.config import preset
    from evvo.tools.simulate.rig import build_rig

    event, frame = build_rig(preset("m3ed").rig)
    in_view = {}
    for each in (False, True):
        rect = rectify_pair(event, frame, 0.0, each_camera=each)
        w, h = rect.size
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        pixels = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
        for cam, rc in ((event, rect.event), (frame, rect.frame)):
            assert _share_inside(rc.unrectify_points(pixels[::7]), cam.resolution) == 1.0
        in_view[each] = _share_inside(rect.event.rectify_points(_grid(event)), rect.size)
    assert in_view[False] < 0.82 and in_view[True] > 0.92, in_view
    whole = rectify_pair(event, frame, 1.0, each_camera=True)
    for cam, rc in ((event, whole.event), (frame, whole.frame)):
        assert _share_inside(rc.rectify_points(_grid(cam)), whole.size) == 1.0
    assert whole.axis == DisparityAxis.v and whole.focal_px < rect.focal_px  # zoomed out


def test_each_camera_rectification_with_strong_distortion_and_half_pixel_borders():
    """Strong barrel distortion: the border points are undistorted to convergence (cv2's five
    iterations miss the corners by pixels), so at ``alpha`` 1 every pixel of both images still
    lands inside. At ``alpha`` 0 a constant image rectifies to that constant everywhere (a map
    within half a pixel outside the pixel centres is moved onto the border, not blended with
    the black outside)."""
    from evvo.tools.simulate.config import preset
    from evvo.tools.simulate.rig import build_rig

    event, frame = build_rig(preset("m3ed").rig)
    strong = dataclasses.replace(frame, distortion=np.array([-0.45, 0.15, 0.0004, -0.0002]))
    whole = rectify_pair(event, strong, 1.0)
    for cam, rc in ((event, whole.event), (strong, whole.frame)):
        assert _share_inside(rc.rectify_points(_grid(cam)), whole.size) == 1.0
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.07, 0.0]
    k = np.array([-0.2, 0.05, 0.0, 0.0])
    a, b = (
        dataclasses.replace(event, distortion=k),
        dataclasses.replace(event, name="ovc/left", distortion=k, T_pl_cam=T),
    )
    rect = rectify_pair(a, b, 0.0)
    for rc in (rect.event, rect.frame):
        w, h = rc.calib.resolution
        assert rc.rectify_image(np.full((h, w), 200, np.uint8)).min() == 200
