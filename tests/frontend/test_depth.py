"""GT depth from the depth maps (`frontend/depth.py`): the maps and GT poses are the left event
camera's, whichever event camera the pipeline runs on."""

import numpy as np
import pytest

from evvo.config import load_config
from evvo.frontend.depth import GTDepth
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth


@pytest.fixture(scope="module")
def stereo_sequence(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    cfg = build_config("tiny", name="stereo", seed=5, duration_s=0.3)
    cfg = cfg.model_copy(update={"rig": cfg.rig.model_copy(update={"right_cameras": True})})
    return simulate(cfg, tmp_path_factory.mktemp("depth")).data_path


@pytest.mark.parametrize("event_camera", ["prophesee/left", "prophesee/right"])
def test_depth_from_the_maps_matches_the_gt_tracks(stereo_sequence, event_camera):
    with Sequence.open(str(stereo_sequence)) as seq:
        gt = TracksGroundTruth(seq.paths.tracks_gt)
        depth = GTDepth(seq, load_config(None, [f"data.event_camera={event_camera}"]))
        relative = []
        for i in range(len(gt)):
            track = gt.track(i)
            if not track.visible["ovc/left"][0]:
                continue
            uv = track.uv["ovc/left"][:1].astype(np.float64)
            z = depth.from_maps("ovc/left", uv, int(track.t_us[0]))[0]
            z_gt = float(track.depth_m["ovc/left"][0])
            relative.append(abs(z - z_gt) / z_gt)
    relative = np.array(relative)
    assert len(relative) > 20
    assert np.isfinite(relative).mean() > 0.9  # NaN only on depth edges
    # within the surface check's 2 %; with the right camera's calibration and pose the map
    # was sampled elsewhere (up to 44 % off)
    assert np.nanmax(relative) < 0.03
    assert np.nanmedian(relative) < 0.001


def test_fill_sparse_depth_takes_the_nearest_sample_on_one_surface():
    from evvo.frontend.depth import fill_sparse_depth

    depth = np.full((12, 16), np.inf, np.float32)
    depth[5, 5], depth[5, 7] = 3.0, 2.0  # an edge: 3 m behind 2 m
    depth[0, 0], depth[0, 1], depth[1, 0] = 5.0, np.nan, 0.0  # NaN and 0 hold no data
    depth[10, 10], depth[10, 12] = 4.0, 4.2  # one surface
    filled = fill_sparse_depth(depth, 2)
    assert filled[5, 5] == 3.0 and filled[5, 7] == 2.0  # data kept
    assert filled[4, 4] == 3.0  # 1.4 px from one sample, the other out of its window
    assert np.isinf(filled[5, 6])  # between the two surfaces: no data
    assert filled[9, 10] == 4.0 and filled[10, 13] == np.float32(4.2)  # the nearer sample
    assert filled[0, 1] == 5.0 and filled[1, 0] == 5.0
    assert np.isinf(filled[2, 5]) and np.isinf(filled[5, 10])
    assert np.isinf(filled[3, 3])  # 2.8 px away: beyond the radius
    dense = np.ones((4, 4), np.float32)
    dense[0, 0] = np.inf  # a dense map (a simulated one's sky) is not filled
    assert fill_sparse_depth(dense, 2) is dense
    assert np.isinf(fill_sparse_depth(depth, 0)[3, 3])


def test_gt_depth_from_a_lidar_like_sparse_map_needs_the_fill(stereo_sequence, monkeypatch):
    """Real M3ED maps hold data at under 1 % of their pixels: the tiny sequence's dense maps
    thinned to a grid of samples (every 8th row, every 4th column) give almost no feature a
    depth unfilled, and with the fill the features off the depth edges one close to the dense
    map's."""
    from evvo.sequence.groundtruth import DepthGroundTruth

    read = DepthGroundTruth.__getitem__

    def lidar_like(self, index):
        dense = read(self, index)
        sparse = np.full_like(dense, np.inf)
        sparse[::8, ::4] = dense[::8, ::4]
        return sparse

    def depths(fill_px, thin):
        with monkeypatch.context() as patch:
            if thin:
                patch.setattr(DepthGroundTruth, "__getitem__", lidar_like)
            with Sequence.open(str(stereo_sequence)) as seq:
                gt = TracksGroundTruth(seq.paths.tracks_gt)
                config = load_config(None, [f"disparity.gt_fill_px={fill_px}"])
                depth = GTDepth(seq, config)
                z = []
                for i in range(len(gt)):
                    track = gt.track(i)
                    if track.visible["ovc/left"][0]:
                        uv = track.uv["ovc/left"][:1].astype(np.float64)
                        z.append(depth.from_maps("ovc/left", uv, int(track.t_us[0]))[0])
        return np.array(z)

    dense = depths(0, thin=False)
    unfilled, filled = depths(0, thin=True), depths(6, thin=True)  # 6: the default
    assert np.isfinite(dense).mean() > 0.9
    assert np.isfinite(unfilled).mean() < 0.1
    # the rest lie within 6 px of a depth edge (the fill leaves those without data)
    assert np.isfinite(filled).mean() > 0.35
    relative = np.abs(filled - dense) / dense
    assert np.nanmedian(relative) < 0.03 and np.nanmax(relative) < 0.1
