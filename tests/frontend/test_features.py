import cv2
import numpy as np
import pytest

from evvo.config import FeatureConfig
from evvo.errors import TrackingError
from evvo.frontend.features import detect, quality_level


def _checker(h=120, w=160, cell=10):
    yy, xx = np.mgrid[0:h, 0:w]
    img = (((xx // cell) + (yy // cell)) % 2 * 200 + 25).astype(np.uint8)
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_corners_are_spread_spaced_and_capped():
    cfg = FeatureConfig(max_features=24, min_distance_px=8, grid_cols=4, grid_rows=3, border_px=8)
    pts = detect(_checker(), cfg)
    assert 12 <= len(pts) <= 24 and pts.dtype == np.float32
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
    assert d.min() >= 7.5
    cells = set(
        zip((pts[:, 0] * 4 // 160).astype(int), (pts[:, 1] * 3 // 120).astype(int), strict=True)
    )
    assert len(cells) >= 10, "bucketing spreads corners over the grid"
    assert np.all((pts >= 8) & (pts <= [160 - 8, 120 - 8]))


def test_redetection_avoids_existing_features():
    cfg = FeatureConfig(max_features=30, min_distance_px=8, border_px=4)
    first = detect(_checker(), cfg)
    more = detect(_checker(), cfg, existing=first[:10])
    assert len(more) <= 20
    d = np.linalg.norm(more[:, None] - first[None, :10], axis=-1)
    assert d.min() >= 7.0
    assert len(detect(_checker(), cfg, existing=np.zeros((30, 2)))) == 0


def test_no_texture_gives_no_corners_and_bad_input_errors():
    cfg = FeatureConfig()
    assert len(detect(np.full((60, 80), 128, np.uint8), cfg)) == 0
    with pytest.raises(TrackingError, match="uint8"):
        detect(np.zeros((60, 80), np.float32), cfg)


def test_default_feature_count_follows_the_image_width():
    """``max_features: null``: 64 corners in a narrow image (the demo preset's 320 px), 96 in a
    wide one (M3ED's 1280 px); a set value holds at any width."""
    rng = np.random.default_rng(0)

    def texture(h, w):  # random blobs: corners everywhere, none stronger by position
        noise = rng.integers(0, 256, (h // 8, w // 8)).astype(np.uint8)
        return cv2.GaussianBlur(
            cv2.resize(noise, (w, h), interpolation=cv2.INTER_NEAREST), (5, 5), 0
        )

    narrow, wide = texture(180, 320), texture(720, 1280)
    cfg = FeatureConfig(min_distance_px=8)
    assert cfg.max_features is None
    assert 48 <= len(detect(narrow, cfg)) <= 64
    assert 80 <= len(detect(wide, cfg)) <= 96
    assert 48 <= len(detect(wide, FeatureConfig(max_features=64, min_distance_px=8))) <= 64
    assert len(detect(narrow, cfg, existing=np.zeros((64, 2)))) == 0


def test_a_blurred_half_still_gets_corners_in_a_wide_image():
    """Harris's quality threshold is relative to the image's strongest corner: with sharp,
    high-contrast corners in one half of a 640 px image and a blurred, weaker texture in the
    other (on the `m3ed` preset: a defocused poster behind sharp objects), 0.01 left the blurred
    half without a corner, so every track crowded into the sharp half; from 640 px the default
    (1e-4) keeps corners in both. Below 640 px the default stays 0.01."""
    yy, xx = np.mgrid[0:240, 0:640]
    checker = ((xx // 40) + (yy // 40)) % 2
    sharp = (checker * 230 + 10).astype(np.float32)
    soft = cv2.GaussianBlur((checker * 120 + 70).astype(np.float32), (0, 0), 2)
    img = np.where(xx < 320, sharp, soft).astype(np.uint8)
    cfg = FeatureConfig(max_features=48, min_distance_px=8, grid_cols=4, grid_rows=3)
    assert cfg.quality_level is None
    pts = detect(img, cfg)
    assert (pts[:, 0] > 340).sum() >= 8, "corners in the blurred half"
    assert (pts[:, 0] < 300).sum() >= 8
    old = detect(img, cfg.model_copy(update={"quality_level": 0.01}))
    assert (old[:, 0] > 340).sum() == 0  # what 0.01 gives
    assert quality_level(cfg, 639) == 0.01 and quality_level(cfg, 640) == 1e-4
    assert quality_level(cfg.model_copy(update={"quality_level": 0.05}), 1280) == 0.05
