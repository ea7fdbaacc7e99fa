"""The keyframe policy: why a step becomes a keyframe."""

import numpy as np

from evvo.backend.keyframes import KeyframeRef, keyframe_reason
from evvo.config import BackendConfig


def _ref(n: int) -> KeyframeRef:
    return KeyframeRef(0, np.arange(n), np.zeros((n, 2)), n, "cam")


def _reason(config, track_ids, num_landmarks_seen, t_us=100_000):
    uv = np.zeros((len(track_ids), 2))  # no parallax
    return keyframe_reason(_ref(20), t_us, track_ids, uv, num_landmarks_seen, config, "cam")


def test_keyframe_reasons():
    config = BackendConfig()
    same = np.arange(20)
    assert keyframe_reason(None, 0, same, np.zeros((20, 2)), 0, config) == "first"
    assert _reason(config, same, 5) == "few landmarks"
    assert _reason(config, same, 20, t_us=600_000) == "time"
    thirty = np.arange(30)
    lost = keyframe_reason(_ref(30), 100_000, thirty, np.zeros((30, 2)), 15, config, "cam")
    assert lost == "tracked fraction"  # 15 of 30 landmarks still seen: below 0.6
    assert _reason(config, same, 20) == ""
    moved = keyframe_reason(_ref(20), 100_000, same, np.full((20, 2), 9.0), 20, config, "cam")
    assert moved == "parallax"


def test_new_tracks_make_a_keyframe_when_asked():
    """Texture entering the view: 16 of the last keyframe's 20 landmarks seen, and tracks
    started since that keyframe with no landmark yet; at a fraction of 0.5 of the landmarks
    seen now (not of the keyframe's), eight of them call a keyframe."""
    on = BackendConfig(keyframe_new_track_fraction=0.5)
    off = BackendConfig(keyframe_new_track_fraction=None)
    seven_new = np.concatenate([np.arange(20), np.arange(100, 107)])
    eight_new = np.concatenate([np.arange(20), np.arange(100, 108)])
    assert _reason(on, seven_new, 16) == ""
    assert _reason(on, eight_new, 16) == "new tracks"
    assert _reason(off, eight_new, 16) == ""
