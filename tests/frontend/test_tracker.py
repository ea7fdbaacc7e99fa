import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from evvo.cli import app
from evvo.config import DisparityMethod, TrackerConfig, TrackMode
from evvo.errors import TrackingError
from evvo.frontend.nets.tracker_net import TrackerNet
from evvo.frontend.tracker import HybridTracker
from evvo.tools.train.tracker import TrainTrackerConfig, save_checkpoint


@pytest.fixture(scope="module")
def aligned(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("aligned")
    simulate(build_config("tiny", name="al", seed=2, rig="aligned", duration_s=0.25), root)
    torch.manual_seed(0)
    ckpt = root / "random.pt"
    save_checkpoint(ckpt, TrackerNet.from_preset("cpu"), None, TrainTrackerConfig(), 0, {})
    return root / "al" / "al_data.h5", ckpt


def test_tracker_state_follows_added_and_dropped_tracks():
    torch.manual_seed(0)
    net = TrackerNet.from_preset("cpu")
    config = TrackerConfig(mode=TrackMode.events, max_step_px=1e9, min_patch_events=0)
    tracker = HybridTracker(net, config, (64, 48))
    frame = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    tracker.add(np.array([0, 1]), np.array([[20.0, 20.0], [40.0, 25.0]]), frame, 0)
    x = np.array([20, 21, 40], np.uint16)
    y = np.array([20, 20, 25], np.uint16)
    t = np.array([10, 20, 30], np.int64)
    p = np.array([1, 0, 1], np.int8)
    tracker.step(x, y, t, p, 0, 10_000)
    tracker.add(np.array([2]), np.array([[30.0, 30.0]]), frame, 10_000)
    tracker.step(x, y, t + 10_000, p, 10_000, 20_000)
    assert len(tracker.history[2]) == 2 and len(tracker.history[0]) == 3
    assert tracker.tracks.state.lstm[0].shape[0] == len(tracker.tracks)
    with pytest.raises(TrackingError, match="events or hybrid"):
        HybridTracker(net, TrackerConfig(mode=TrackMode.klt), (64, 48))


def test_a_frame_correction_moves_a_track_but_not_its_patch(monkeypatch):
    """A frame's correction of a track (here a disparity refresh: a new offset) moves the
    track, not where the network cuts its event patches (the network's own chain, which its
    recurrent state remembers), up to tracker.max_patch_shift_px; further, or with 0, the
    patch re-centres on the track. A network step moves both alike."""
    import evvo.frontend.tracker as tracker_module

    frame = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    start = np.array([[20.0, 20.0], [30.0, 25.0]])
    new_offset = np.array([[-3.0, 0.0], [-10.0, 0.0]])  # the tracks move +3 and +10 px in u
    moved = start - new_offset
    cut_at = []
    cells = tracker_module.patch_cells

    def spy(x, y, centres, *args):
        cut_at.append(np.array(centres, copy=True))
        return cells(x, y, centres, *args)

    monkeypatch.setattr(tracker_module, "patch_cells", spy)
    for limit, centres in [(7.0, [start[0], moved[1]]), (0.0, moved)]:
        torch.manual_seed(0)
        config = TrackerConfig(
            mode=TrackMode.events, max_step_px=1e9, min_patch_events=0, max_patch_shift_px=limit
        )
        tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (64, 48))
        tracker.add(np.array([0, 1]), start, frame, 0)
        tracker.frame(frame, 10_000, lambda uv, o=new_offset: o)
        np.testing.assert_allclose(tracker.tracks.uv, moved)
        np.testing.assert_allclose(tracker.tracks.patch_centres, centres)
        cut_at.clear()
        tracker.step(*_sparse_window(np.random.default_rng(1), 10_000, centre=(25, 22)))
        np.testing.assert_allclose(cut_at[0], centres)  # the step's patches
        step = tracker.tracks.uv - moved
        assert np.abs(step).max() > 0
        np.testing.assert_allclose(tracker.tracks.patch_centres, np.array(centres) + step)
    # the limit is on the chain's whole distance: two corrections of +3 and +5 px take track
    # 0's patch 8 px behind, and it re-centres, while track 1's +2 and +3 px stay within; a
    # dropped track takes its shift along, and a new one starts with none
    config = TrackerConfig(
        mode=TrackMode.events, max_step_px=1e9, min_patch_events=0, max_patch_shift_px=7.0
    )
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (64, 48))
    tracker.add(np.array([0, 1]), start, frame, 0)
    tracker.frame(frame, 10_000, lambda uv: np.array([[-3.0, 0.0], [-2.0, 0.0]]))
    np.testing.assert_allclose(tracker.tracks.patch_shift, [[-3.0, 0.0], [-2.0, 0.0]])
    tracker.frame(frame, 20_000, lambda uv: np.array([[-8.0, 0.0], [-5.0, 0.0]]))
    np.testing.assert_allclose(tracker.tracks.patch_shift, [[0.0, 0.0], [-5.0, 0.0]])
    tracker._keep(np.array([False, True]))
    np.testing.assert_allclose(tracker.tracks.patch_shift, [[-5.0, 0.0]])
    tracker.add(np.array([2]), np.array([[40.0, 30.0]]), frame, 20_000)
    np.testing.assert_allclose(tracker.tracks.patch_shift, [[-5.0, 0.0], [0.0, 0.0]])


def test_klt_at_a_frame_keeps_the_event_prediction_on_a_repeating_texture(monkeypatch):
    """On a texture that repeats every 36 px, moved 20 px between frames, plain pyramidal KLT
    (from no motion) locks on the copy 16 px the other way, and its forward-backward error is
    as small as the right match's. The frame's refinement starts from the event prediction;
    plain KLT runs only for the tracks where that fails (here a prediction 150 px off)."""
    import cv2

    from evvo.frontend import klt

    rng = np.random.default_rng(0)
    tile = cv2.GaussianBlur((rng.random((36, 36)) * 255).astype(np.float32), (0, 0), 2.0)
    first = cv2.normalize(np.tile(tile, (6, 6)), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    second = np.roll(first, 20, axis=1)  # the scene moves +20 px in u
    start = np.array([[80.0, 80.0], [120.0, 100.0], [100.0, 140.0]])
    config = TrackerConfig(mode=TrackMode.hybrid, max_patch_shift_px=0.0)
    plain, ok, fb = klt.track(first, second, start, config)
    assert ok.all() and fb.max() < 0.05
    np.testing.assert_allclose(plain - start, [[-16.0, 0.0]] * 3, atol=0.1)  # the wrong copy

    calls = []
    track = klt.track

    def spy(prev, nxt, points, config, initial=None):
        calls.append((len(points), initial is not None))
        return track(prev, nxt, points, config, initial)

    monkeypatch.setattr(klt, "track", spy)
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (216, 216))
    tracker.add(np.array([0, 1, 2]), start, first, 0)
    tracker.frame(first, 0)
    guess = np.array([[19.0, 0.5], [150.0, 0.0], [20.5, 0.0]])  # the network's motion
    tracker.tracks.uv = start + guess
    calls.clear()
    tracker.frame(second, 40_000)
    # guided KLT for all three, plain KLT for the one whose guided KLT failed (it finds the copy)
    assert calls == [(3, True), (1, False)]
    np.testing.assert_allclose(
        tracker.tracks.uv - start, [[20.0, 0.0], [-16.0, 0.0], [20.0, 0.0]], atol=0.1
    )


def test_a_frame_reports_which_tracks_klt_confirmed():
    """A track whose KLT passes both fail at a frame (here: the frame is blank) keeps its event
    prediction and is reported unconfirmed; a track started after that frame counts as
    confirmed; ``events`` mode runs no KLT and reports nothing."""
    import cv2

    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.float32), (0, 0), 1.5)
    frame = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    blank = np.full_like(frame, 128)
    config = TrackerConfig(mode=TrackMode.hybrid, max_patch_shift_px=0.0)
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (128, 96))
    start = np.array([[40.0, 40.0], [80.0, 50.0]])
    tracker.add(np.array([0, 1]), start, frame, 0)
    tracker.frame(frame, 0)
    tracker.frame(frame, 40_000)  # nothing moved: KLT confirms both
    assert tracker.confirmed_at_last_frame(np.array([0, 1])).tolist() == [True, True]
    predicted = start + np.array([[1.5, 0.0], [0.0, -1.0]])  # the network's motion
    tracker.tracks.uv = predicted.copy()
    tracker.frame(blank, 80_000)
    np.testing.assert_allclose(tracker.tracks.uv, predicted)
    tracker.add(np.array([2]), np.array([[60.0, 30.0]]), frame, 80_000)
    assert tracker.confirmed_at_last_frame(np.array([0, 1, 2])).tolist() == [False, False, True]
    events = HybridTracker(
        TrackerNet.from_preset("cpu"), TrackerConfig(mode=TrackMode.events), (128, 96)
    )
    assert events.confirmed_at_last_frame(np.array([0])) is None


def _sparse_window(rng, t0_us, n=20, centre=(32, 24)):
    """n events near ``centre`` in [t0_us, t0_us + 10 ms), time-ordered."""
    x = np.clip(rng.normal(centre[0], 4, n), 0, 63).astype(np.uint16)
    y = np.clip(rng.normal(centre[1], 4, n), 0, 47).astype(np.uint16)
    t = np.sort(rng.integers(t0_us, t0_us + 10_000, n))
    return x, y, t, rng.integers(0, 2, n).astype(np.int8), t0_us, t0_us + 10_000


def test_slow_motion_windows_wait_for_events_up_to_the_longest_window(monkeypatch):
    torch.manual_seed(0)
    config = TrackerConfig(
        mode=TrackMode.events, max_step_px=1e9, min_patch_events=50, max_window_us=40_000
    )
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (64, 48))
    frame = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    tracker.add(np.array([0]), np.array([[32.0, 24.0]]), frame, 0)
    windows = []
    advance = tracker._advance

    def spy(t, p, t0, t1, cells):
        windows.append((t0, t1, len(t)))
        advance(t, p, t0, t1, cells)

    monkeypatch.setattr(tracker, "_advance", spy)
    rng = np.random.default_rng(1)
    assert not tracker.step(*_sparse_window(rng, 0))  # 20 events < 50: held
    assert windows == [] and len(tracker.history[0]) == 1
    assert not tracker.step(*_sparse_window(rng, 10_000))  # 40 < 50: held
    assert tracker.step(*_sparse_window(rng, 20_000))  # 60 >= 50: one step over three windows
    assert windows == [(0, 30_000, 60)] and len(tracker.history[0]) == 2
    for k in range(3, 7):  # 10 events a window: 40 after 40 ms, the longest window steps
        tracker.step(*_sparse_window(rng, 10_000 * k, n=10))
    assert windows[-1] == (30_000, 70_000, 40)
    tracker.step(*_sparse_window(rng, 70_000, n=10))  # held, then a frame flushes it
    tracker.frame(frame, 80_000)
    assert windows[-1] == (70_000, 80_000, 10) and len(windows) == 3
    assert tracker._pending.t0_us is None and tracker.history[0][-1][0] == 80_000
    tracker.step(*_sparse_window(rng, 80_000, n=10))  # held at the end: flush() steps on it
    assert tracker.flush() == 90_000 and tracker.flush() is None


def test_every_window_steps_without_the_event_threshold():
    torch.manual_seed(0)
    config = TrackerConfig(mode=TrackMode.events, max_step_px=1e9, min_patch_events=0)
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (64, 48))
    frame = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    tracker.add(np.array([0]), np.array([[32.0, 24.0]]), frame, 0)
    rng = np.random.default_rng(1)
    for k in range(3):
        tracker.step(*_sparse_window(rng, 10_000 * k))
    assert [t for t, _ in tracker.history[0]] == [0, 10_000, 20_000, 30_000]


def test_tracks_without_events_do_not_move():
    """A patch with no event gives the network nothing to track: that track stays where it is
    (the others move), and a window with no event in any patch is no step, also once it may
    wait no longer (``max_window_us``) and at a flush."""
    torch.manual_seed(0)
    config = TrackerConfig(mode=TrackMode.events, max_step_px=1e9, min_patch_events=0)
    tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (128, 48))
    frame = (np.random.default_rng(0).random((48, 128)) * 255).astype(np.uint8)
    start = np.array([[32.0, 24.0], [100.0, 24.0]])  # events only around the first
    tracker.add(np.array([0, 1]), start, frame, 0)
    rng = np.random.default_rng(1)
    kept = []
    for k in range(4):
        assert tracker.step(*_sparse_window(rng, 10_000 * k, n=200))
        h, c = tracker.tracks.state.lstm
        kept.append((h[1].clone(), c[1].clone(), h[0].clone()))
    # after its first step (no state to keep yet) the eventless track keeps its state
    assert all(torch.equal(kept[1][i], kept[3][i]) for i in (0, 1))
    assert not torch.equal(kept[1][2], kept[3][2])  # the other one's moves on
    moved = np.linalg.norm(tracker.tracks.uv - start, axis=1)
    assert moved[0] > 1e-3 and moved[1] == 0.0, moved
    assert len(tracker.history[1]) == 5  # recorded at every step, in place

    waiting = HybridTracker(
        TrackerNet.from_preset("cpu"),
        TrackerConfig(mode=TrackMode.events, min_patch_events=50, max_window_us=20_000),
        (128, 48),
    )
    waiting.add(np.array([0]), start[1:], frame, 0)
    far = _sparse_window(rng, 0, n=200)  # around (32, 24): outside the track's patch
    assert not waiting.step(*far)  # held
    assert not waiting.step(*_sparse_window(rng, 10_000, n=200))  # 20 ms, still no event: none
    assert not waiting.step(*_sparse_window(rng, 20_000, n=200)) and waiting.flush() is None
    assert np.array_equal(waiting.tracks.uv, start[1:]) and len(waiting.history[0]) == 1


def test_split_and_patch_chain_are_on_by_default_for_wide_event_images_only():
    from evvo.frontend.tracker import (
        WIDE_PATCH_SHIFT_PX,
        WIDE_STEP_MOTION_PX,
        patch_shift_limit_px,
        step_motion_limit_px,
    )

    default = TrackerConfig()
    assert patch_shift_limit_px(default, 640) == WIDE_PATCH_SHIFT_PX
    assert patch_shift_limit_px(default, 639) == 0.0
    assert patch_shift_limit_px(TrackerConfig(max_patch_shift_px=0), 1280) == 0.0
    assert patch_shift_limit_px(TrackerConfig(max_patch_shift_px=3), 320) == 3.0
    assert step_motion_limit_px(default, 1280) == WIDE_STEP_MOTION_PX
    assert step_motion_limit_px(default, 640) == WIDE_STEP_MOTION_PX
    assert step_motion_limit_px(default, 639) is None
    assert step_motion_limit_px(default, 320) is None
    assert step_motion_limit_px(TrackerConfig(max_step_motion_px=0), 1280) is None
    assert step_motion_limit_px(TrackerConfig(max_step_motion_px=2.5), 320) == 2.5


def test_fast_motion_splits_a_window_into_shorter_network_steps(monkeypatch):
    """With tracker.max_step_motion_px, a window in which the tracks would move further (at the
    last step's median speed) is advanced in equal shorter steps, each on its own events, up
    to MAX_SUBSTEPS and no more than leave min_patch_events in the median patch; without it,
    or before the first step, one step per window."""
    from evvo.frontend.tracker import MAX_SUBSTEPS

    torch.manual_seed(0)
    frame = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    for limit, speed_px_per_10ms, min_events, expected in [
        (None, 8.0, 0, 1),
        (4.0, 8.0, 0, 2),
        (3.0, 8.0, 0, 3),
        (0.5, 8.0, 0, MAX_SUBSTEPS),
        (4.0, 3.0, 0, 1),
        (0.5, 8.0, 25, 2),  # 60 events in the patch: two steps keep 25 or more each
    ]:
        config = TrackerConfig(
            mode=TrackMode.events,
            max_step_px=1e9,
            min_patch_events=min_events,
            max_step_motion_px=limit,
        )
        tracker = HybridTracker(TrackerNet.from_preset("cpu"), config, (64, 48))
        tracker.add(np.array([0]), np.array([[32.0, 24.0]]), frame, 0)
        windows, measured = [], []
        advance = tracker._advance

        def spy(
            t,
            p,
            t0,
            t1,
            cells,
            advance=advance,
            windows=windows,
            measured=measured,
            tracker=tracker,
            speed=speed_px_per_10ms / 10_000,
        ):
            windows.append((t0, t1, t.copy()))
            advance(t, p, t0, t1, cells)
            measured.append(tracker._speed_px_per_us)
            tracker._speed_px_per_us = speed  # as if the tracks moved this fast

        monkeypatch.setattr(tracker, "_advance", spy)
        rng = np.random.default_rng(1)
        tracker.step(*_sparse_window(rng, 0, n=60))  # no speed known yet: one step
        assert [(a, b) for a, b, _ in windows] == [(0, 10_000)]
        # the real step measured the speed (median motion / window) before the spy set it
        moved = np.linalg.norm(tracker.history[0][1][1] - tracker.history[0][0][1])
        assert measured[0] == pytest.approx(moved / 10_000) and moved > 0
        x, y, t, p, t0, t1 = _sparse_window(rng, 10_000, n=60)
        tracker.step(x, y, t, p, t0, t1)
        steps = windows[1:]
        assert len(steps) == expected, (limit, speed_px_per_10ms)
        bounds = [a for a, _, _ in steps] + [steps[-1][1]]
        np.testing.assert_allclose(bounds, np.linspace(10_000, 20_000, expected + 1), atol=1)
        # every event in exactly one sub-step, inside its bounds
        np.testing.assert_array_equal(np.concatenate([e for _, _, e in steps]), t)
        assert all(((e >= a) & (e < b)).all() for a, b, e in steps)
        assert tracker.history[0][-1][0] == 20_000


def test_eval_tracks_events_and_hybrid(aligned):
    data, ckpt = aligned
    runner = CliRunner()
    results = {}
    for mode in ("klt", "events", "hybrid"):
        out = runner.invoke(
            app,
            [
                "eval-tracks",
                "-s",
                str(data),
                "--tracks",
                mode,
                "--json",
                "--set",
                f"tracker.checkpoint={ckpt}",
            ],
        )
        assert out.exit_code == 0, out.output
        results[mode] = json.loads(out.stdout)
        assert 0 <= results[mode]["expected_feature_age"] <= 1
    # KLT at the frames corrects an untrained network's drift
    assert results["hybrid"]["expected_feature_age"] >= results["events"]["expected_feature_age"]
    assert results["events"]["num_tracks"] == results["klt"]["num_tracks"]


@pytest.fixture(scope="module")
def side_by_side(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("sbs")
    cfg = build_config("tiny", name="sbs", seed=201, speed=4.0, duration_s=0.5)
    return simulate(cfg, root).data_path


def test_side_by_side_tracks_start_at_the_gt_event_position(side_by_side):
    """Frame position + GT disparity along the rectified axis = the GT event position; the
    GT depth maps give the same disparity as the GT tracks."""
    from evvo.config import EvvoConfig
    from evvo.frontend.track_sources import rig_tracker
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth

    with Sequence.open(side_by_side) as seq:
        gt = TracksGroundTruth(seq.paths.tracks_gt)
        t0 = int(gt.t_start_us.min())
        ks = [k for k in range(len(gt)) if gt.t_start_us[k] == t0][:20]
        tracks = [gt.track(k) for k in ks]
        config = EvvoConfig()
        config.tracker.mode = TrackMode.events
        config.disparity.method = DisparityMethod.gt  # the GT depth maps
        rt = rig_tracker(seq, config, TrackerNet.from_preset("cpu"))
        assert not rt.aligned
        frame = seq.frames("ovc/left").at(t0)
        image = rt.frame_plane(frame.image)
        uv_frame = rt.frame_plane_points(np.array([tr.uv["ovc/left"][0] for tr in tracks]))
        d_gt = np.array([tr.disparity_px[0] for tr in tracks])
        ok = rt.start(np.arange(len(ks)), uv_frame, image, frame, d_gt)
        assert ok.all()
        expected = np.array([tr.uv_rect["prophesee/left"][0] for tr in tracks])
        np.testing.assert_allclose(rt.tracker.tracks.uv, expected, atol=0.05)
        d_maps, _ = rt.disparity(frame, uv_frame)
        good = np.isfinite(d_maps)
        assert good.mean() > 0.7  # the rest sit near depth edges
        np.testing.assert_allclose(d_maps[good], d_gt[good], rtol=0.03, atol=0.1)


def test_committed_checkpoint_tracks_on_the_side_by_side_rig(side_by_side):
    from evvo.tools.evaluate.tracking import evaluate_tracks

    m = evaluate_tracks(str(side_by_side), None, "events", TrackerConfig())
    assert m["camera"].startswith("prophesee/left")
    assert m["expected_feature_age"] > m["zero_motion_expected_feature_age"] + 0.05


def test_committed_checkpoint_loads_and_beats_zero_motion(tmp_path):
    from evvo.frontend.weights import DEFAULT_TRACKER
    from evvo.tools.evaluate.tracking import evaluate_tracks
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    assert DEFAULT_TRACKER[TrackerConfig().preset].is_file()
    cfg = build_config("tiny", name="held", seed=201, rig="aligned", speed=4.0, duration_s=0.5)
    result = simulate(cfg, tmp_path)
    m = evaluate_tracks(str(result.data_path), None, "events", TrackerConfig())
    assert m["expected_feature_age"] > m["zero_motion_expected_feature_age"] + 0.1


def test_side_by_side_frame_measures_tracks_and_new_corners_in_one_call(side_by_side):
    """At each frame the disparity source is called once, for the refreshed tracks and the new
    corners together (one batched forward of the learned module, frame attention over all of
    them); the new tracks start from those disparities."""
    from evvo.config import EvvoConfig
    from evvo.frontend.rig_tracker import drive
    from evvo.frontend.track_sources import rig_tracker
    from evvo.sequence.m3ed import Sequence

    with Sequence.open(side_by_side) as seq:
        config = EvvoConfig()
        config.tracker.mode = TrackMode.hybrid
        config.disparity.method = DisparityMethod.gt
        config.features.max_features = 24
        rt = rig_tracker(seq, config, TrackerNet.from_preset("cpu"))
        calls, source = [], rt.disparity

        def counted(frame, uv):
            calls.append((frame.t_us, len(uv)))
            return source(frame, uv)

        rt.disparity = counted
        started = {}

        def start(frame, image, corners):
            assert corners.disparity_px is not None and len(corners.disparity_px) == len(corners.uv)
            ids = np.arange(len(corners.uv)) + 1000 * len(started)
            ok = rt.start(ids, corners.uv, image, frame, corners.disparity_px, corners.sigma_px)
            started[frame.t_us] = (len(rt.tracker.tracks), int(ok.sum()), len(corners.uv))

        frames, events = seq.frames("ovc/left"), seq.events("prophesee/left")
        t0, t1 = int(frames.ts_us[0]), int(frames.ts_us[5])
        for _ in drive(rt, frames, events, t0, t1, 10_000, start, config.features):
            pass
    per_frame = {}
    for t, n in calls:
        per_frame.setdefault(t, []).append(n)
    assert len(started) == 5 and all(len(v) == 1 for v in per_frame.values()), per_frame
    assert started[t0][1] >= 4  # the first frame's corners started with their disparities
    # later frames: one call covers the live tracks and the new corners
    for t, (n_after, _, n_new) in list(started.items())[1:]:
        assert per_frame[t][0] >= n_new and per_frame[t][0] <= n_after + n_new
