import cv2
import numpy as np

from evvo.config import TrackerConfig
from evvo.frontend.klt import track


def _texture(seed=0, h=120, w=160):
    rng = np.random.default_rng(seed)
    img = cv2.resize(
        rng.random((h // 4, w // 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC
    )
    return (img * 200 + 25).clip(0, 255).astype(np.uint8)


def test_klt_follows_a_shift_and_rejects_lost_points():
    img = _texture()
    M = np.float32([[1, 0, 3.5], [0, 1, -2.25]])
    moved = cv2.warpAffine(
        img, M, (160, 120), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    pts = np.array([[40.0, 40.0], [80.0, 60.0], [120.0, 80.0]], np.float32)
    out, ok, fb = track(img, moved, pts, TrackerConfig())
    assert ok.all() and fb.max() < 0.2
    np.testing.assert_allclose(out, pts + np.array([3.5, -2.25]), atol=0.1)
    # a point that leaves the image is not ok
    out, ok, _ = track(img, moved, np.array([[158.5, 60.0]], np.float32), TrackerConfig())
    assert not ok[0]


def test_initial_guess_rescues_large_motion():
    img = _texture(1)
    M = np.float32([[1, 0, 40.0], [0, 1, 0]])
    moved = cv2.warpAffine(img, M, (160, 120), borderMode=cv2.BORDER_REFLECT)
    pts = np.array([[50.0, 60.0]], np.float32)
    cfg = TrackerConfig(klt_levels=0, klt_window_px=11)
    plain, ok_plain, _ = track(img, moved, pts, cfg)
    out, ok_guess, _ = track(img, moved, pts, cfg, initial=pts + np.array([38.0, 1.0]))
    # without a guess a 40 px jump is out of reach of an 11 px window at one level
    assert not ok_plain[0] or np.linalg.norm(plain[0] - [90.0, 60.0]) > 1.0
    assert ok_guess[0]
    np.testing.assert_allclose(out[0], [90.0, 60.0], atol=0.2)
