"""PnP with a pose prior: the fusion of the event tracker's steps with the motion prediction."""

import numpy as np
from scipy.optimize import least_squares

from evvo.backend.geometry import project_pinhole, se3_exp, se3_log, transform_points
from evvo.backend.pnp import fuse_with_prior, projection_jacobian, solve_pnp
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3

K = np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]])
IDENTITY = np.eye(4)


def _scene(rng, n=15, T_true=None, T_body_cam=IDENTITY):
    """World points (n, 3) in front of the camera at ``T_true @ T_body_cam``, their pixels."""
    if T_true is None:
        T_true = se3_exp(np.array([0.02, -0.01, 0.005, 0.1, -0.05, 0.2]))
    p_cam = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 10, n)], 1)
    points = transform_points(T_true @ T_body_cam, p_cam)
    uv, _ = project_pinhole(K, p_cam)
    return points, T_true, uv


def _fuse(T, T_prior, points, uv, T_body_cam=IDENTITY, px=1.0, rad=1.0, m=1.0):
    return fuse_with_prior(
        T,
        T_prior,
        points,
        uv,
        K,
        T_body_cam,
        pixel_sigma_px=px,
        prior_sigma_rad=rad,
        prior_sigma_m=m,
    )


def _position_error(T, T_true):
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def test_fusion_is_pnp_with_a_loose_prior_and_the_prior_with_a_tight_one():
    rng = np.random.default_rng(0)
    points, T_true, uv = _scene(rng)
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    pnp = solve_pnp(points, noisy, K, np.eye(4), BackendConfig(pnp_min_inliers=6))
    assert pnp.ok and pnp.inliers.all()
    T_prior = T_true @ se3_exp(np.array([0.0, 0.01, 0.0, 0.05, 0.0, -0.03]))
    loose = _fuse(pnp.T_world_body, T_prior, points, noisy, rad=10, m=100)
    tight = _fuse(pnp.T_world_body, T_prior, points, noisy, rad=1e-6, m=1e-6)
    assert np.allclose(loose, pnp.T_world_body, atol=1e-4)  # PnP's own minimum
    assert np.allclose(tight, T_prior, atol=1e-4)
    assert np.allclose(_fuse(pnp.T_world_body, T_prior, points[:0], noisy[:0]), T_prior)


def test_fusion_finds_the_minimum_of_its_objective():
    """Large rotation, a camera off the body origin, different rotation and position sigmas:
    the result is the minimiser of the pixel residuals / sigma plus the prior's residual
    ``se3_log(T_prior^-1 T)`` / sigma (scipy least squares from the same start)."""
    rng = np.random.default_rng(5)
    T_body_cam = se3_exp(np.array([0.02, -0.03, 0.01, 0.0, -0.07, 0.02]))
    T_true = se3_exp(np.array([0.4, -0.9, 0.3, 1.5, -0.4, 2.0]))
    points, _, uv = _scene(rng, 20, T_true, T_body_cam)
    noisy = uv + rng.normal(0, 1.0, uv.shape)
    T_prior = T_true @ se3_exp(np.array([0.01, -0.02, 0.015, 0.04, 0.03, -0.05]))
    px, rad, m = 1.0, 0.005, 0.03
    T_start = T_true @ se3_exp(np.array([-0.003, 0.002, 0.001, -0.01, 0.01, 0.01]))
    fused = _fuse(T_start, T_prior, points, noisy, T_body_cam, px, rad, m)

    def residual(xi):
        T = T_start @ se3_exp(xi)
        p_cam = transform_points(invert_se3(T @ T_body_cam), points)
        pixels = (project_pinhole(K, p_cam)[0] - noisy).ravel() / px
        prior = se3_log(invert_se3(T_prior) @ T) / np.array([rad] * 3 + [m] * 3)
        return np.concatenate([pixels, prior])

    best = T_start @ se3_exp(least_squares(residual, np.zeros(6), xtol=1e-12, ftol=1e-12).x)
    assert np.allclose(fused[:3, 3], best[:3, 3], atol=2e-4)
    assert np.allclose(fused[:3, :3], best[:3, :3], atol=2e-5)
    assert _position_error(fused, T_start) > 0.01  # it moved: the test is not trivial


def test_projection_jacobian_matches_central_differences():
    """The fusion's analytic Jacobian against central differences in the chart
    ``T @ se3_exp(xi)``, for a rotated body and a camera off its origin."""
    rng = np.random.default_rng(11)
    T_body_cam = se3_exp(np.array([0.1, -0.2, 0.05, 0.03, -0.07, 0.02]))
    T = se3_exp(np.array([0.4, -0.9, 0.3, 1.5, -0.4, 2.0]))
    points, _, _ = _scene(rng, 12, T, T_body_cam)
    _, front, J = projection_jacobian(T, T_body_cam, K, points)
    assert front.all() and J.shape == (12, 2, 6)
    step = 1e-6
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = step
        plus = projection_jacobian(T @ se3_exp(xi), T_body_cam, K, points)[0]
        minus = projection_jacobian(T @ se3_exp(-xi), T_body_cam, K, points)[0]
        assert np.allclose(J[:, :, i], (plus - minus) / (2 * step), rtol=1e-5, atol=1e-4)
    assert np.abs(J).max() > 10  # pixels per rad or m: not a zero matrix


def test_fusion_leaves_out_points_behind_the_camera():
    rng = np.random.default_rng(3)
    points, T_true, uv = _scene(rng, 12)
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    T_prior = T_true @ se3_exp(np.array([0.01, 0.0, -0.01, 0.03, 0.02, 0.0]))
    behind = transform_points(T_true, np.array([[0.5, 0.2, -3.0]]))  # z < 0 in the camera
    with_it = _fuse(T_true, T_prior, np.vstack([points, behind]), np.vstack([noisy, [[10, 20]]]))
    assert np.allclose(with_it, _fuse(T_true, T_prior, points, noisy), atol=1e-12)


def test_fusion_beats_both_pnp_and_the_prior_when_their_sigmas_are_right():
    """Known answer, Monte Carlo: pixel noise 2 px on 12 points, a prior 3 cm / 0.5 deg off
    the truth on average; with both sigmas honest the fused pose is closer than either."""
    rng = np.random.default_rng(1)
    sigma_px, sigma_m, sigma_rad = 2.0, 0.03, np.radians(0.5)
    err = {"pnp": [], "prior": [], "fused": []}
    for _ in range(100):
        points, T_true, uv = _scene(rng, 12)
        noisy = uv + rng.normal(0, sigma_px, uv.shape)
        pnp = solve_pnp(points, noisy, K, np.eye(4), BackendConfig(pnp_min_inliers=6))
        if not pnp.ok:
            continue
        xi = np.concatenate([rng.normal(0, sigma_rad, 3), rng.normal(0, sigma_m, 3)])
        T_prior = T_true @ se3_exp(xi)
        fused = _fuse(
            pnp.T_world_body, T_prior, points, noisy, px=sigma_px, rad=sigma_rad, m=sigma_m
        )
        for key, T in (("pnp", pnp.T_world_body), ("prior", T_prior), ("fused", fused)):
            err[key].append(_position_error(T, T_true))
    rmse = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert len(err["fused"]) >= 80
    assert rmse["fused"] < 0.95 * min(rmse["pnp"], rmse["prior"]), rmse
