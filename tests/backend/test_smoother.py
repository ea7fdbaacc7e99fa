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


def _nearly_unknown_range_window(factorization: str):
    """A window of one keyframe and a landmark seen once whose range is nearly unknown (sigma
    1e9 m), and what to add to it."""
    from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow
    from evvo.config import BackendConfig

    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    config = BackendConfig(factorization=factorization)
    window = SlidingWindow({"ev": PinholeCamera(K, np.eye(4))}, config)
    p_world = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]])
    new = NewLandmarks(
        np.array([0, 1]), p_world, np.linalg.norm(p_world, axis=1), np.array([0.05, 1e9])
    )
    obs = Observations("ev", np.array([0, 1]), np.array([[160.0, 90.0], [211.2, 90.0]]))
    return window, obs, new


def test_an_indeterminate_window_is_a_one_line_error_naming_the_landmark():
    """With Cholesky, a landmark seen once whose range is unknown (sigma 1e9 m) leaves gtsam an
    indeterminate system; the error keeps gtsam's first sentence (the odometry reads the
    landmark from it) and drops its paragraphs of advice."""
    from evvo.errors import BackendError

    window, obs, new = _nearly_unknown_range_window("cholesky")
    with pytest.raises(BackendError) as caught:
        window.update(0, 0.0, np.eye(4), [obs], new)
    message = str(caught.value)
    assert "\n" not in message
    assert "Indeterminate linear system" in message and "(Symbol: l1)" in message
    assert "Thrown when" not in message


def test_qr_solves_the_window_cholesky_finds_indeterminate():
    """The default factorization (QR) solves that ill-conditioned window: the pose stays at
    its prior and the landmark at its measured position."""
    window, obs, new = _nearly_unknown_range_window("qr")
    T = window.update(0, 0.0, np.eye(4), [obs], new)
    np.testing.assert_allclose(T, np.eye(4), atol=1e-6)
    np.testing.assert_allclose(window.state.landmarks[1], [1.0, 0.0, 5.0], atol=1e-3)


def _slide_behind_window(
    monkeypatch, smoother: str, retire: bool, factorization: str = "qr", discard: bool = False
):
    """A landmark with a nearly unknown depth (sigma 80 m at 5 m, as a far point's disparity
    gives) that a later range measurement pulls along its ray through the camera that saw it:
    three keyframes on a rig whose camera is offset from the body; with ``discard`` the
    landmark is discarded (an outlier) once pulled, before the third. The range factors are
    Gaussians in range (``range_model="range"``): the scenario's numbers (the 12 m pull that
    puts the landmark 2 m behind the first camera) were built on them. Returns the window."""
    from evvo.backend.geometry import project_pinhole, transform_points
    from evvo.backend.smoother import (
        NewLandmarks,
        Observations,
        PinholeCamera,
        Ranges,
        SlidingWindow,
    )
    from evvo.config import BackendConfig
    from evvo.sequence.calib import invert_se3

    if not retire:
        monkeypatch.setattr(SlidingWindow, "_retire_behind", lambda self: np.zeros(0, np.int64))
    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    T_body_cam = se3_exp(np.array([0.02, 0.0, 0.0, 0.0, -0.07, 0.0]))  # 7 cm above, tilted
    config = BackendConfig(smoother=smoother, factorization=factorization, range_model="range")
    window = SlidingWindow({"cam": PinholeCamera(K, T_body_cam)}, config)
    rng = np.random.default_rng(0)
    n = 30
    far = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-3, 3, n), rng.uniform(20, 30, n)])
    T0 = np.eye(4)
    p_cam = np.array([[0.0, 0.0, 5.0]])
    slider = transform_points(T0 @ T_body_cam, p_cam)  # 5 m along the camera's optical axis
    points = np.vstack([far, slider])
    ids = np.arange(n + 1)

    def observe(T_world_body, which):
        p = transform_points(invert_se3(T_world_body @ T_body_cam), points[which])
        uv, _ = project_pinhole(K, p)
        return Observations("cam", ids[which], uv)

    ranges = np.linalg.norm(points - transform_points(T0, np.zeros((1, 3))), axis=1)
    sigma = np.full(n + 1, 0.05)
    sigma[-1] = 80.0
    new = NewLandmarks(ids, points.copy(), ranges, sigma)
    window.update(0, 0.0, T0, [observe(T0, np.ones(n + 1, bool))], new)
    far_only = np.arange(n + 1) < n
    T1 = np.eye(4)
    T1[2, 3] = 10.0  # 10 m forward, past the slider
    # a precise range of 12 m from here: the slider's ray meets it 2 m behind the first camera
    pull = Ranges(ids[-1:], np.array([12.0]), np.array([0.01]))
    window.update(1, 0.5, T1, [observe(T1, far_only)], NewLandmarks.empty(), pull)
    if discard:
        window.discard(ids[-1:])
    T2 = T1.copy()
    T2[2, 3] = 10.5
    window.update(2, 0.9, T2, [observe(T2, far_only)], NewLandmarks.empty())
    return window, ids[-1], T2


@pytest.mark.parametrize("smoother", ["incremental", "batch"])
def test_a_landmark_behind_the_camera_that_saw_it_is_retired_and_the_window_goes_on(
    monkeypatch, smoother
):
    """Without the retirement such a landmark leaves iSAM2 with Cholesky an indeterminate
    system (its only projection factor has no Jacobian behind the camera; the batch smoother's
    damped Levenberg-Marquardt gets through); with it, the window goes on: the landmark gets a
    weak prior, no new factor, and is not read back."""
    from evvo.errors import BackendError

    if smoother == "incremental":
        with pytest.raises(BackendError, match="Indeterminate linear system"):
            with monkeypatch.context() as patch:
                _slide_behind_window(patch, smoother, retire=False, factorization="cholesky")
    window, slider, T2 = _slide_behind_window(monkeypatch, smoother, retire=True)
    assert window.retired.tolist() == [slider]  # at the third keyframe, once it slid
    assert slider not in window.state.landmarks and len(window.state.landmarks) == slider
    assert np.linalg.norm(window.state.poses[2][:3, 3] - T2[:3, 3]) < 0.01


def test_a_discarded_landmark_that_slides_behind_the_camera_is_pinned(monkeypatch):
    """A landmark discarded as an outlier keeps its old factors until it leaves the window; if
    it slides behind the camera that saw it, only its range factor holds it and iSAM2 with
    Cholesky finds the system indeterminate (a restart of the window, as on `gt` + `learned`
    seed 335 at 0.16 s). It is pinned as a retired one is, and the window goes on."""
    from evvo.backend.smoother import SlidingWindow

    pinned = []
    pin = SlidingWindow._pin_removed

    def recording_pin(self, graph):
        pinned.extend(self._to_pin)
        pin(self, graph)

    monkeypatch.setattr(SlidingWindow, "_pin_removed", recording_pin)
    window, slider, T2 = _slide_behind_window(
        monkeypatch, "incremental", retire=True, factorization="cholesky", discard=True
    )
    assert pinned == [slider] and window.retired.tolist() == []  # its track is gone already
    assert slider not in window.state.landmarks and not window._discarded
    assert np.linalg.norm(window.state.poses[2][:3, 3] - T2[:3, 3]) < 0.01


def test_without_the_retirement_qr_fails_loudly_or_stays_finite(monkeypatch):
    """QR does not raise on that landmark as Cholesky does; whatever it solves, the window
    never holds a non-finite estimate: it stays finite or the update is a BackendError that
    names the variable (the caller restarts without it)."""
    from evvo.errors import BackendError

    try:
        window, _, _ = _slide_behind_window(monkeypatch, "incremental", retire=False)
    except BackendError as err:
        assert "(Symbol: " in str(err)
    else:
        for p_world in window.state.landmarks.values():
            assert np.all(np.isfinite(p_world))
        for T in window.state.poses.values():
            assert np.all(np.isfinite(T))


def test_a_non_finite_estimate_is_an_error_naming_the_variable():
    from evvo.errors import BackendError

    window, obs, new = _nearly_unknown_range_window("qr")
    window.update(0, 0.0, np.eye(4), [obs], new)
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    values.insert(gtsam.symbol("l", 1), np.array([np.inf, 0.0, 5.0]))
    with pytest.raises(BackendError, match=r"non-finite estimate \(Symbol: l1\)"):
        window._read(values, 0.5)
    values.update(gtsam.symbol("l", 1), np.array([1.0, 0.0, 5.0]))
    window._read(values, 0.5)  # finite: no error


def _pose_error_after_one_keyframe(iterations: int) -> float:
    """Translation error (m) of a second keyframe whose guess is 0.3 m and 6 deg off, after
    its update with ``backend.smoother_iterations``: 40 landmarks with precise ranges, exact
    pixels in both keyframes."""
    from evvo.backend.geometry import project_pinhole, transform_points
    from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow
    from evvo.config import BackendConfig
    from evvo.sequence.calib import invert_se3

    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    config = BackendConfig(smoother_iterations=iterations)
    window = SlidingWindow({"cam": PinholeCamera(K, np.eye(4))}, config)
    rng = np.random.default_rng(1)
    n = 40
    points = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 8, n)])
    ids = np.arange(n)

    def observe(T_world_body):
        uv, _ = project_pinhole(K, transform_points(invert_se3(T_world_body), points))
        return Observations("cam", ids, uv)

    new = NewLandmarks(ids, points.copy(), np.linalg.norm(points, axis=1), np.full(n, 0.02))
    window.update(0, 0.0, np.eye(4), [observe(np.eye(4))], new)
    T1 = se3_exp(np.array([0.0, 0.05, 0.0, 0.2, 0.0, 0.3]))
    guess = T1 @ se3_exp(np.array([0.1, 0.0, 0.0, 0.3, 0.0, 0.0]))
    T = window.update(1, 0.1, guess, [observe(T1)], NewLandmarks.empty())
    return float(np.linalg.norm(T[:3, 3] - T1[:3, 3]))


def test_more_smoother_iterations_converge_further_from_a_poor_guess():
    one, three = _pose_error_after_one_keyframe(1), _pose_error_after_one_keyframe(3)
    assert three < 0.5 * one and three < 0.01, (one, three)


def _first_map_translation_sigma_m(anchor: bool, after_reset: bool = False) -> float:
    """Translation sigma (m) of the keyframe that brings the window's first landmarks, after a
    keyframe without any (the first frame, before a depth): 30 landmarks seen there;
    ``after_reset``: in a window that had a map before its reset."""
    from evvo.backend.geometry import project_pinhole, transform_points
    from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow, X
    from evvo.config import BackendConfig
    from evvo.sequence.calib import invert_se3

    K = np.array([[256.0, 0, 160], [0, 256, 90], [0, 0, 1]])
    window = SlidingWindow(
        {"cam": PinholeCamera(K, np.eye(4))}, BackendConfig(anchor_first_map=anchor)
    )
    rng = np.random.default_rng(2)
    if after_reset:
        old = np.column_stack([rng.uniform(-2, 2, 8), rng.uniform(-1, 1, 8), rng.uniform(4, 8, 8)])
        uv_old, _ = project_pinhole(K, old)
        old_map = NewLandmarks(np.arange(100, 108), old, old[:, 2], 0.1 * old[:, 2])
        window.update(0, 0.0, np.eye(4), [Observations("cam", old_map.ids, uv_old)], old_map)
        window.reset()
    window.update(0, 0.0, np.eye(4), [], NewLandmarks.empty())
    n = 30
    points = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 8, n)])
    ids = np.arange(n)
    T1 = se3_exp(np.array([0.0, 0.02, 0.0, 0.1, 0.0, 0.05]))
    uv, _ = project_pinhole(K, transform_points(invert_se3(T1), points))
    ranges = np.linalg.norm(points - T1[:3, 3], axis=1)
    new = NewLandmarks(ids, points.copy(), ranges, 0.2 * ranges)
    window.update(1, 0.04, T1, [Observations("cam", ids, uv)], new)
    covariance = window._smoother.marginalCovariance(X(1))  # gtsam order: rotation, translation
    return float(np.sqrt(np.diag(covariance)[3:].max()))


def test_the_keyframe_of_the_first_map_is_anchored_not_left_on_a_weak_tether():
    # without the anchor only the 0.5 m between factor from the landmark-less keyframe holds
    # the map and every pose where they are: the whole window can drift (fresh m3ed 362)
    assert _first_map_translation_sigma_m(True) < 0.002
    assert _first_map_translation_sigma_m(False) > 0.3
    assert _first_map_translation_sigma_m(True, after_reset=True) < 0.002
