"""Two-view triangulation against known points."""

import numpy as np

from evvo.backend.geometry import project_pinhole, se3_exp, transform_points, triangulate_midpoint
from evvo.sequence.calib import invert_se3

K = np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]])


def test_midpoint_triangulation_recovers_points_and_reports_the_baseline():
    rng = np.random.default_rng(0)
    points = np.column_stack(
        [rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50), rng.uniform(3, 9, 50)]
    )
    T_a = np.eye(4)
    T_b = se3_exp(np.array([0.0, 0.05, 0.0, 0.3, 0.0, 0.1]))  # 0.3 m sideways, a little yaw
    uv_a, _ = project_pinhole(K, transform_points(invert_se3(T_a), points))
    uv_b, _ = project_pinhole(K, transform_points(invert_se3(T_b), points))
    p, z_b, across = triangulate_midpoint(K, T_a, uv_a, K, T_b, uv_b)
    np.testing.assert_allclose(p, points, atol=1e-6)
    np.testing.assert_allclose(z_b, transform_points(invert_se3(T_b), points)[:, 2], rtol=1e-9)
    assert np.all((across > 0.2) & (across <= np.linalg.norm(T_b[:3, 3]) + 1e-9))
    # no baseline: the rays are parallel or meet at the centre, no depth
    _, z_same, across_same = triangulate_midpoint(K, T_a, uv_a, K, T_a, uv_a)
    assert np.all(np.isnan(z_same)) and np.allclose(across_same, 0)
    # rays that meet behind camera b: no depth, never a negative one. a looks down +z from the
    # origin (centre pixel); b sits at (1, 0, 10) looking at direction (0.2, 0, 1): the rays
    # meet at (0, 0, 5), 5 m in front of a and behind b
    T_behind = np.eye(4)
    T_behind[:3, 3] = [1.0, 0.0, 10.0]
    centre = np.array([[160.0, 90.0]])
    _, z_bad, _ = triangulate_midpoint(K, T_a, centre, K, T_behind, np.array([[210.0, 90.0]]))
    assert np.isnan(z_bad).all()
    p_ok, z_ok, _ = triangulate_midpoint(K, T_a, centre, K, T_behind, np.array([[110.0, 90.0]]))
    np.testing.assert_allclose(p_ok[0], [0.0, 0.0, 15.0], atol=1e-9)  # in front of both
    np.testing.assert_allclose(z_ok, [5.0])
