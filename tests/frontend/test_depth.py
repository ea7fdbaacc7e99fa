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
