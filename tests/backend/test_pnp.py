"""PnP with a pose prior: the fusion of the event tracker's steps with the motion prediction."""

import numpy as np

from evvo.backend.geometry import project_pinhole, se3_exp, transform_points
from evvo.backend.pnp import fuse_with_prior, solve_pnp
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3

K = np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]])


def _scene(rng, n=15):
    points = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 10, n)], 1)
    T_true = se3_exp(np.array([0.02, -0.01, 0.005, 0.1, -0.05, 0.2]))
    uv, _ = project_pinhole(K, transform_points(invert_se3(T_true), points))
    return points, T_true, uv


def _position_error(T, T_true):
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def test_fusion_is_pnp_with_a_loose_prior_and_the_prior_with_a_tight_one():
    rng = np.random.default_rng(0)
    points, T_true, uv = _scene(rng)
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    pnp = solve_pnp(points, noisy, K, np.eye(4), BackendConfig(pnp_min_inliers=6))
    assert pnp.ok and pnp.inliers.all()
    T_prior = T_true @ se3_exp(np.array([0.0, 0.01, 0.0, 0.05, 0.0, -0.03]))
    loose = fuse_with_prior(pnp.T_world_body, T_prior, points, noisy, K, np.eye(4), 1.0, 10, 100)
    tight = fuse_with_prior(pnp.T_world_body, T_prior, points, noisy, K, np.eye(4), 1.0, 1e-6, 1e-6)
    assert np.allclose(loose, pnp.T_world_body, atol=1e-4)  # PnP's own minimum
    assert np.allclose(tight, T_prior, atol=1e-4)
    none = fuse_with_prior(pnp.T_world_body, T_prior, points[:0], noisy[:0], K, np.eye(4), 1, 1, 1)
    assert np.allclose(none, T_prior)


def test_fusion_beats_both_pnp_and_the_prior_when_their_sigmas_are_right():
    """Known answer, Monte Carlo: pixel noise 2 px on 12 points, a prior 3 cm / 0.5 deg off
    the truth on average; with both sigmas honest the fused pose is closer than either."""
    rng = np.random.default_rng(1)
    sigma_px, sigma_m, sigma_rad = 2.0, 0.03, np.radians(0.5)
    err = {"pnp": [], "prior": [], "fused": []}
    for _ in range(60):
        points, T_true, uv = _scene(rng, 12)
        noisy = uv + rng.normal(0, sigma_px, uv.shape)
        pnp = solve_pnp(points, noisy, K, np.eye(4), BackendConfig(pnp_min_inliers=6))
        if not pnp.ok:
            continue
        xi = np.concatenate([rng.normal(0, sigma_rad, 3), rng.normal(0, sigma_m, 3)])
        T_prior = T_true @ se3_exp(xi)
        fused = fuse_with_prior(
            pnp.T_world_body, T_prior, points, noisy, K, np.eye(4), sigma_px, sigma_rad, sigma_m
        )
        for key, T in (("pnp", pnp.T_world_body), ("prior", T_prior), ("fused", fused)):
            err[key].append(_position_error(T, T_true))
    rmse = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert len(err["fused"]) >= 50
    assert rmse["fused"] < 0.9 * min(rmse["pnp"], rmse["prior"]), rmse
