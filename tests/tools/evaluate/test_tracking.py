import json

import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.tools.evaluate.tracking import PredictedTrack, track_metrics


def _gt(n=21, t0=0, dt=10_000):
    t = t0 + dt * np.arange(n)
    uv = np.column_stack([np.linspace(10, 50, n), np.full(n, 20.0)])
    return t, uv, int(t[0]), int(t[-1]) + 1


def test_perfect_tracks_have_feature_age_one():
    gt = [_gt(), _gt(t0=50_000)]
    pred = [PredictedTrack(g[0][::4], g[1][::4]) for g in gt]  # sparser, interpolated to GT
    m = track_metrics(gt, pred)
    assert m["num_tracks"] == 2
    assert m["inlier_ratio"] == pytest.approx(1.0)
    assert m["feature_age"] == pytest.approx(1.0, abs=1e-9)
    assert m["expected_feature_age"] == pytest.approx(1.0, abs=1e-9)


def test_lost_halfway_and_drifting_tracks():
    t, uv, t0, t1 = _gt()
    half = PredictedTrack(t[:11], uv[:11])  # the tracker loses it at t[10]
    m = track_metrics([(t, uv, t0, t1)], [half])
    # lost after t[10]: error is infinite from t[11], age = (t[11] - t0) / (t1 - t0)
    assert m["feature_age"] == pytest.approx((t[11] - t0) / (t1 - t0))
    drift = PredictedTrack(t, uv + np.column_stack([np.arange(len(t)) * 1.0, np.zeros(len(t))]))
    m = track_metrics([(t, uv, t0, t1)], [drift])
    fa = np.array(m["feature_age_per_threshold"])
    assert np.all(np.diff(fa) >= 0), "a larger threshold never shortens the age"
    assert m["inlier_ratio_per_threshold"][0] == 0.0  # 2 px off at the second sample
    assert m["inlier_ratio_per_threshold"][2] == 1.0


def test_eval_tracks_klt_on_a_simulated_sequence(tmp_path):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    simulate(build_config("tiny", name="al", seed=2, rig="aligned", duration_s=0.3), tmp_path)
    runner = CliRunner()
    out = runner.invoke(
        app,
        [
            "eval-tracks",
            "-s",
            str(tmp_path / "al/al_data.h5"),
            "--tracks",
            "klt",
            "--json",
            "--out",
            str(tmp_path / "trk"),
        ],
    )
    assert out.exit_code == 0, out.output
    m = json.loads(out.stdout)
    for key in ("expected_feature_age", "feature_age", "inlier_ratio", "num_tracks"):
        assert key in m
    assert m["num_tracks"] > 10
    assert 0.5 < m["expected_feature_age"] <= 1.0  # slow motion, clean frames: KLT holds on
    lines = (tmp_path / "trk" / "tracks.txt").read_text().splitlines()
    assert lines[0].startswith("# id t x y")
    first = lines[1].split()
    assert len(first) == 4 and "." in first[2]
    assert json.loads((tmp_path / "trk" / "metrics.json").read_text()) == m
    bad = runner.invoke(
        app, ["eval-tracks", "-s", str(tmp_path / "al/al_data.h5"), "--tracks", "bogus"]
    )
    assert bad.exit_code == 2 and "--tracks 'bogus'" in bad.stderr


def test_a_track_without_prediction_counts_as_lost():
    gt = [_gt(), _gt(t0=50_000)]
    pred = [
        PredictedTrack(gt[0][0], gt[0][1]),
        PredictedTrack(np.zeros(0, np.int64), np.zeros((0, 2))),
    ]
    m = track_metrics(gt, pred)
    assert m["num_tracks"] == 2 and m["inlier_ratio"] == pytest.approx(0.5)
    assert m["expected_feature_age"] == pytest.approx(0.5)


def test_inlier_needs_both_first_steps():
    t, uv, t0, t1 = _gt()
    jumpy = uv.copy()
    jumpy[1] += [5.0, 0.0]  # off at the first step, back at the second
    m = track_metrics([(t, uv, t0, t1)], [PredictedTrack(t, jumpy)])
    assert m["inlier_ratio_per_threshold"][3] == 0.0  # tau = 4 px
    assert m["inlier_ratio_per_threshold"][5] == 1.0  # tau = 6 px


def test_side_by_side_gt_is_judged_only_where_the_event_camera_sees_it(tmp_path):
    """A GT track lives while the frame camera sees it; in the event plane of a side-by-side
    rig it is judged only while its event position is visible and inside the image."""
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.evaluate.tracking import gt_tracks_on
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    simulate(build_config("tiny", name="sb", seed=200, duration_s=1.0, rig="m3ed"), tmp_path)
    with Sequence.open(str(tmp_path / "sb" / "sb_data.h5")) as seq:
        size = seq.rectification("prophesee/left", "ovc/left").size
        tracks = TracksGroundTruth(seq.paths.tracks_gt)
    full, _ = gt_tracks_on(tracks, "prophesee/left", rectified=True)
    judged, _ = gt_tracks_on(tracks, "prophesee/left", rectified=True, image_size=size)
    w, h = size
    shortened = 0
    for k, ((t, uv, t0, t1), (_, _, _, t1_full)) in enumerate(zip(judged, full, strict=True)):
        span = (t >= t0) & (t < t1)
        assert t1 <= t1_full
        shortened += t1 < t1_full
        visible = tracks.track(k).visible["prophesee/left"][span]
        assert visible.all()
        assert np.all((uv[span] >= 1) & (uv[span] <= np.array([w - 2, h - 2])))
    assert shortened > 0  # the rig leaves some tracks outside the event image


@pytest.fixture(scope="module")
def side_by_side(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("sbs")
    return simulate(build_config("tiny", name="sb", seed=3, duration_s=0.3), root).data_path


def test_tracks_txt_names_the_plane_of_its_coordinates(side_by_side, tmp_path):
    """events / hybrid on a side-by-side rig track in the rectified event image: tracks.txt
    says so (it said "the frame camera's raw grid" for every mode); klt stays raw frame px."""
    runner = CliRunner()
    headers = {}
    for mode in ("events", "klt"):
        out = tmp_path / mode
        args = ["eval-tracks", "-s", str(side_by_side), "--tracks", mode, "--out", str(out)]
        result = runner.invoke(app, [*args, "--json"])
        assert result.exit_code == 0, result.output
        headers[mode] = (out / "tracks.txt").read_text().splitlines()[0]
        camera = {"events": "prophesee/left (rectified)", "klt": "ovc/left"}[mode]
        assert json.loads(result.stdout)["camera"] == camera
    assert headers["events"].startswith("# id t x y (t in s, x y in px in the event camera's")
    assert "rectified image, prophesee/left rectified with ovc/left" in headers["events"]
    assert "raw grid" not in headers["events"]
    assert headers["klt"] == "# id t x y (t in s, x y in px on the frame camera's raw grid)"


def test_eval_tracks_out_is_checked_before_and_written_after_the_result(
    side_by_side, tmp_path, monkeypatch
):
    """An --out that cannot be a folder fails at once (exit 2, one line, no tracking); a write
    that fails at the end comes after the printed result, as a one-line error (exit 2)."""
    import errno

    import evvo.tools.evaluate.tracking as tracking

    runner = CliRunner()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    real_klt = tracking.klt_tracks
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return real_klt(*args, **kwargs)

    monkeypatch.setattr(tracking, "klt_tracks", counted)
    base = ["eval-tracks", "-s", str(side_by_side), "--tracks", "klt", "--json"]
    for out in (blocker, blocker / "sub"):
        result = runner.invoke(app, [*base, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert str(out) in result.stderr and len(result.stderr.strip().splitlines()) == 1
        assert "internal error" not in result.output
    assert not calls  # refused before the work

    def disk_full(path, *args):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(tracking, "write_tracks_txt", disk_full)
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and calls
    assert "tracks.txt: cannot write" in result.stderr and "No space left" in result.stderr
    assert json.loads(result.stdout)["num_tracks"] > 0  # the figures came first
