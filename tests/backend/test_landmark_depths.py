import numpy as np

from evvo.backend.geometry import project_pinhole, transform_points
from evvo.backend.keyframes import KeyframeRef
from evvo.backend.landmark_depths import (
    agrees_with_view,
    body_points,
    keyframe_view,
    triangulated,
    valid_depths,
)
from evvo.backend.smoother import PinholeCamera
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3

K = np.array([[200.0, 0, 160], [0, 200.0, 100], [0, 0, 1]])
RNG = np.random.default_rng(0)
P_WORLD = np.column_stack(
    [RNG.uniform(-1, 1, 12), RNG.uniform(-0.6, 0.6, 12), RNG.uniform(3, 6, 12)]
)


def _camera(x_m: float = 0.0) -> PinholeCamera:
    T_body_cam = np.eye(4)
    T_body_cam[0, 3] = x_m
    return PinholeCamera(K, T_body_cam)


def _at(x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_m
    return T


def _pixels(T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    return project_pinhole(K, transform_points(invert_se3(T_world_cam), p_world))[0]


def test_valid_depths_keep_finite_positive_depths_with_a_sigma():
    mask = np.array([False, True, False, True, True, True, True])

    def depth_fn(m):
        assert m is mask
        return np.array([np.nan, 2.0, -1.0, 3.0, 4.0]), np.array([0.1, 0.1, 0.1, 0.0, 0.2])

    idx, z, sigma = valid_depths(depth_fn, mask)  # the step indices of the 2nd and 5th answer
    assert idx.tolist() == [3, 6] and z.tolist() == [2.0, 4.0] and sigma.tolist() == [0.1, 0.2]


def test_body_points_put_the_depth_on_the_pixel_ray_of_the_camera_on_the_rig():
    camera = _camera(0.5)
    p_cam = np.array([[0.4, -0.2, 4.0], [0.0, 0.0, 2.0]])
    uv = project_pinhole(K, p_cam)[0]
    p_body, range_m, sigma = body_points(camera, uv, p_cam[:, 2], np.array([0.4, 0.2]), None)
    np.testing.assert_allclose(p_body, p_cam + np.array([0.5, 0, 0]), atol=1e-9)
    np.testing.assert_allclose(range_m, np.linalg.norm(p_body, axis=1))
    np.testing.assert_allclose(sigma, np.array([0.4, 0.2]) * range_m / p_cam[:, 2])
    _, _, capped = body_points(camera, uv, p_cam[:, 2], np.array([0.4, 0.2]), 0.05)
    np.testing.assert_allclose(capped, np.minimum(sigma, 0.05 * range_m))


def test_keyframe_view_pairs_the_keyframe_pixels_with_the_queried_tracks():
    cameras = {"frame": _camera(0.1)}
    ref = KeyframeRef(0, np.array([3, 5, 9]), np.array([[1.0, 1], [2, 2], [3, 3]]), 3, "frame")
    view = keyframe_view(ref, _at(0.2), cameras, np.array([9, 4, 3]))
    assert view.seen.tolist() == [2, 0]  # tracks 3 and 9, in the keyframe's order
    assert view.uv_px.tolist() == [[1.0, 1], [3, 3]]
    np.testing.assert_allclose(view.T_world_cam, _at(0.3))  # the camera 0.1 m along the body
    assert keyframe_view(ref, None, cameras, np.array([3])) is None
    assert keyframe_view(None, _at(0.2), cameras, np.array([3])) is None


def test_depths_triangulated_from_the_track_motion_match_the_points():
    cameras = {"event": _camera(), "frame": _camera(0.1)}
    config = BackendConfig(triangulate_max_rel_sigma=0.2)
    ids = np.arange(len(P_WORLD))
    # the keyframe saw the tracks in another order, and not track 2
    ref_ids = np.array([7, 0, 11, 5, 1, 9, 3, 10, 4, 8, 6])
    ref = KeyframeRef(0, ref_ids, _pixels(_at(0.0), P_WORLD[ref_ids]), len(ref_ids), "event")
    T_now = _at(0.4)
    view = keyframe_view(ref, _at(0.0), cameras, ids)
    seen, z, sigma = triangulated(view, cameras, "event", _pixels(T_now, P_WORLD), T_now, config)
    assert sorted(seen.tolist()) == [i for i in ids.tolist() if i != 2]
    np.testing.assert_allclose(z, P_WORLD[seen, 2], rtol=1e-6)
    assert np.all(sigma > 0) and np.all(sigma / z <= 0.2)
    assert np.corrcoef(z, sigma)[0, 1] > 0.8  # far points: a smaller angle, a larger sigma
    # a track whose pixel moved off its point does not reproject: no depth for it
    uv = _pixels(T_now, P_WORLD)
    uv[4] += [0, 12.0]
    seen, _, _ = triangulated(view, cameras, "event", uv, T_now, config)
    assert 4 not in seen.tolist() and len(seen) == len(ids) - 2
    # no parallax (the same pose), a view across the rig, or triangulation off: none
    uv_then = _pixels(_at(0.0), P_WORLD)
    assert not len(triangulated(view, cameras, "event", uv_then, _at(0.0), config)[0])
    assert not len(triangulated(view, cameras, "frame", uv, T_now, config)[0])
    assert not len(triangulated(view, cameras, "event", uv, T_now, BackendConfig())[0])


def test_a_depth_across_a_depth_edge_disagrees_with_the_last_keyframe():
    cameras = {"event": _camera()}
    ids = np.arange(len(P_WORLD))
    ref_ids = np.array([6, 1, 4, 7, 0, 3, 2, 5])  # tracks 8-11 are new since the keyframe
    ref = KeyframeRef(0, ref_ids, _pixels(_at(0.0), P_WORLD[ref_ids]), 8, "event")
    T_now = _at(0.3)
    view = keyframe_view(ref, _at(0.0), cameras, ids)
    # the current view's ray of each point, at the right depth or 40 % further
    wrong = P_WORLD.copy()
    wrong[::2] = T_now[:3, 3] + (P_WORLD[::2] - T_now[:3, 3]) * 1.4
    agree = agrees_with_view(view, cameras, wrong, limit_px=2.0)
    assert agree[8:].all()  # the keyframe did not see them
    assert agree[1:8:2].all() and not agree[0:8:2].any()
    assert agrees_with_view(None, cameras, wrong, 2.0).all()
