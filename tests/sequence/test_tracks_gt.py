import h5py
import numpy as np
import pytest

from evvo.errors import SequenceError
from evvo.sequence.tracks_gt import TracksGroundTruth
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import simulate


@pytest.fixture(scope="module")
def tracks_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracks")
    result = simulate(build_config("tiny", name="t", seed=2, duration_s=0.25), root)
    return result.data_path.parent / "t_tracks_gt.h5"


def test_tracks_are_returned_in_time_order(tracks_file):
    tracks = TracksGroundTruth(tracks_file)
    assert len(tracks) > 0
    with h5py.File(tracks_file) as f:
        rows = f["samples/track"][()]
    total = 0
    for k in range(len(tracks)):
        tr = tracks.track(k)
        total += len(tr.t_us)
        assert np.all(np.diff(tr.t_us) > 0)
        assert tr.uv["prophesee/left"].shape == (len(tr.t_us), 2)
        assert tr.disparity_px.shape == tr.t_us.shape
    assert total == len(rows)
    with pytest.raises(SequenceError, match="out of range"):
        tracks.track(len(tracks))


def test_bad_track_files(tracks_file, tmp_path):
    with pytest.raises(SequenceError, match="file not found"):
        TracksGroundTruth(tmp_path / "none_tracks_gt.h5")
    broken = tmp_path / "b_tracks_gt.h5"
    broken.write_bytes(tracks_file.read_bytes())
    with h5py.File(broken, "a") as f:
        del f["tracks/p_world"]
    with pytest.raises(SequenceError, match="missing dataset 'p_world'"):
        TracksGroundTruth(broken)


def test_rectified_columns_follow_the_readers_rectification(tracks_file):
    """The file holds rectified positions and disparities of the default rectification; a
    reader in another rectified plane (``alpha`` 1: another focal length and centre) gets them
    through its own, consistent with the GT depth; with the default one they are the file's."""
    from evvo.sequence.m3ed import Sequence

    ev, fr = "prophesee/left", "ovc/left"
    with Sequence.open(tracks_file.parent / "t_data.h5") as seq:
        default, whole = seq.rectification(), seq.rectification(alpha=1.0)
    assert abs(whole.focal_px - default.focal_px) > 1.0  # the planes differ
    stored = TracksGroundTruth(tracks_file)
    same, other = TracksGroundTruth(tracks_file, default), TracksGroundTruth(tracks_file, whole)
    checked = 0
    for k in range(len(stored)):
        a, b, c = stored.track(k), same.track(k), other.track(k)
        vis = a.visible[ev] & a.visible[fr]
        checked += int(vis.sum())
        np.testing.assert_allclose(b.uv_rect[ev][vis], a.uv_rect[ev][vis], atol=1e-3)
        np.testing.assert_allclose(b.disparity_px[vis], a.disparity_px[vis], atol=1e-3)
        np.testing.assert_allclose(
            c.uv_rect[ev][vis], whole.event.rectify_points(a.uv[ev][vis]), atol=1e-3
        )
        # d = f * b / Z_rect, Z_rect from the event camera's GT depth along its ray
        rays = np.c_[whole.event.calib.unproject(a.uv[ev][vis]), np.ones(int(vis.sum()))]
        z_rect = (rays * a.depth_m[ev][vis, None]) @ whole.event.R_rect_cam.T
        expected = whole.depth_to_disparity(z_rect[:, 2])
        np.testing.assert_allclose(c.disparity_px[vis], expected, rtol=1e-3, atol=1e-3)
    assert checked > 100
