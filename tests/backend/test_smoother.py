"""The sliding window's factors."""

import gtsam
import numpy as np
import pytest

from evvo.backend.geometry import inverse_range_error, se3_exp, to_pose3


def test_inverse_range_jacobians_match_finite_differences():
    T = to_pose3(se3_exp(np.array([0.2, -0.1, 0.3, 0.5, -0.2, 1.0])))
    p = np.array([1.5, -0.7, 6.0])
    e, H_pose, H_point = inverse_range_error(T, p, 0.1)
    assert abs(e - (1 / np.linalg.norm(p - T.translation()) - 0.1)) < 1e-12
    eps = 1e-6
    for k in range(6):
        step = np.zeros(6)
        step[k] = eps
        e_k, _, _ = inverse_range_error(T.retract(step), p, 0.1)
        assert abs((e_k - e) / eps - H_pose[0, k]) < 1e-5, k
    for k in range(3):
        e_k, _, _ = inverse_range_error(T, p + eps * np.eye(3)[k], 0.1)
        assert abs((e_k - e) / eps - H_point[0, k]) < 1e-5, k


def test_inverse_range_factor_pulls_the_point_to_its_measured_range():
    """One pose fixed by a prior, one point with a bearing-free inverse-range factor: the
    optimiser puts it at the measured range; the factor is what the window builds."""
    from evvo.backend.smoother import L, SlidingWindow, X
    from evvo.config import BackendConfig

    window = SlidingWindow({}, BackendConfig(range_model="inverse_range", range_huber_k=0))
    factor = window._range_factor(X(0), 0, 5.0, 0.5)
    assert isinstance(factor, gtsam.CustomFactor)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(factor)
    graph.add(
        gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4))
    )
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    values.insert(L(0), np.array([0.0, 0.0, 3.0]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atPoint3(L(0)), [0, 0, 5.0], atol=1e-4)
    # its sigma is the range sigma mapped to 1 / range: 0.5 m / 25 m^2; at 4 m the error is
    # 1/4 - 1/5 = 0.05 / m, 2.5 sigma
    near = gtsam.Values()
    near.insert(X(0), gtsam.Pose3())
    near.insert(L(0), np.array([0.0, 0.0, 4.0]))
    assert abs(factor.error(near) - 0.5 * 2.5**2) < 1e-9


def test_an_indeterminate_window_is_a_one_line_error_naming_the_landmark():
    """A landmark seen once whose range is unknown (sigma 1e9 m) leaves gtsam an
    indeterminate system; the error keeps gtsam's first sentence (the odometry reads the
    landmark from it) and drops its paragraphs of advice."""
    from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow
    from evvo.config import BackendConfig
    from evvo.errors import BackendError

    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    window = SlidingWindow({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    p_world = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]])
    new = NewLandmarks(
        np.array([0, 1]), p_world, np.linalg.norm(p_world, axis=1), np.array([0.05, 1e9])
    )
    obs = Observations("ev", np.array([0, 1]), np.array([[160.0, 90.0], [211.2, 90.0]]))
    with pytest.raises(BackendError) as caught:
        window.update(0, 0.0, np.eye(4), [obs], new)
    message = str(caught.value)
    assert "\n" not in message
    assert "Indeterminate linear system" in message and "(Symbol: l1)" in message
    assert "Thrown when" not in message


def test_a_landmark_behind_the_new_keyframe_is_retired_and_the_window_goes_on():
    """A landmark the camera has passed (or one whose uncertain depth slid along its ray to
    behind the camera: its projection factors then have no Jacobian, and gtsam would find the
    system indeterminate) is retired at the next keyframe: a weak prior keeps it determined,
    it gets no new factor (a stale observation of it is ignored) and is not read back."""
    from evvo.backend.geometry import project_pinhole
    from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow
    from evvo.config import BackendConfig

    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    window = SlidingWindow({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    rng = np.random.default_rng(0)
    far = np.column_stack(
        [rng.uniform(-3, 3, 30), rng.uniform(-1.5, 1.5, 30), rng.uniform(8, 12, 30)]
    )
    points = np.vstack([far, [[0.2, 0.1, 1.0]]])  # the last one 1 m ahead of the first pose
    ids = np.arange(len(points))

    def observe(T_world_body, which):
        T = np.linalg.inv(T_world_body)
        uv, _ = project_pinhole(K, points[which] @ T[:3, :3].T + T[:3, 3])
        return Observations("ev", ids[which], uv)

    everything = np.ones(len(points), bool)
    ranges = np.linalg.norm(points, axis=1)
    new = NewLandmarks(ids, points.copy(), ranges, np.full(len(points), 0.05))
    window.update(0, 0.0, np.eye(4), [observe(np.eye(4), everything)], new)
    assert len(window.retired) == 0 and len(window.state.landmarks) == len(points)
    past = np.eye(4)
    past[2, 3] = 2.0  # 2 m forward: the near landmark is now 1 m behind the body
    seen = everything.copy()
    seen[-1] = False
    T = window.update(1, 0.2, past, [observe(past, seen)], NewLandmarks.empty())
    assert window.retired.tolist() == [ids[-1]] and ids[-1] not in window.state.landmarks
    assert np.linalg.norm(T[:3, 3] - past[:3, 3]) < 0.01
    further = past.copy()
    further[2, 3] = 2.2
    stale = Observations("ev", ids, np.vstack([observe(further, seen).uv_px, [[160.0, 90.0]]]))
    T = window.update(2, 0.4, further, [stale], NewLandmarks.empty())
    assert len(window.retired) == 0 and ids[-1] not in window.state.landmarks
    assert np.linalg.norm(T[:3, 3] - further[:3, 3]) < 0.01
