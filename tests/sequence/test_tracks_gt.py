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
