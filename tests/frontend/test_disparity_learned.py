import pytest


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("disp")
    cfg = build_config("demo", name="held", seed=320, duration_s=0.4, speed=2.0)
    return simulate(cfg, root).data_path


def test_committed_checkpoint_beats_the_classical_baseline(held_out):
    from evvo.frontend.weights import DEFAULT_DISPARITY
    from evvo.tools.evaluate.disparity import evaluate_disparity

    assert all(p.is_file() for p in DEFAULT_DISPARITY.values())
    learned = evaluate_disparity(str(held_out), None, "learned")
    classical = evaluate_disparity(str(held_out), None, "classical")
    assert learned["num_points"] >= 0.9 * classical["num_points"]  # no silent rejection
    # the acceptance metrics (docs/benchmarks.md, "Disparity")
    assert learned["mae_px"] < classical["mae_px"]
    assert learned["pe4"] < classical["pe4"]
    assert learned["rmse_px"] < classical["rmse_px"]


def test_learned_disparity_in_the_pipeline(held_out, tmp_path):
    import json

    from typer.testing import CliRunner

    from evvo.cli import app

    out = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        [
            "run",
            "-s",
            str(held_out),
            "--tracks",
            "klt",
            "--disparity",
            "learned",
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["disparity"] == "learned" and info["num_landmarks"] > 10
    assert info["timings_s"]["depth"] > 0


def test_event_window_grows_until_the_strips_hold_enough_events(held_out):
    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_learned import LearnedMatcher, strip_geometry
    from evvo.frontend.events import patch_cells
    from evvo.sequence.m3ed import Sequence

    def median_count(matcher, xy, uv):
        rect = matcher.rect
        centre, (rows, cols) = strip_geometry(uv, rect.axis, rect.disparity_sign, matcher.d_min)
        feature, *_ = patch_cells(xy[:, 0], xy[:, 1], centre, rows, cols)
        return np.median(np.bincount(feature, minlength=len(uv)))

    config = EvvoConfig()
    with Sequence.open(held_out) as seq:
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        t = int(seq.frames(config.data.frame_camera).ts_us[-1])
        uv = np.array([[80.0, 40.0], [160.0, 60.0], [240.0, 50.0]])
        fixed = LearnedMatcher(seq, config, rect)
        xy, *_, t0, t1 = fixed._events_before(t, uv)
        assert t1 - t0 == fixed.window_us == 20_000  # the trained window by default
        at_20ms = median_count(fixed, xy, uv)
        assert at_20ms > 0
        config.disparity.min_strip_events = int(1.5 * at_20ms) + 1
        grown = LearnedMatcher(seq, config, rect)
        xy, *_, t0, t1 = grown._events_before(t, uv)
        # the shortest of 20 / 40 / 80 ms whose median strip holds enough events
        events = seq.events(config.data.event_camera)
        enough = []
        for window in (20_000, 40_000, 80_000):
            w = events.read(t - window, t)
            count = median_count(grown, rect.event.rectify_events(w.x, w.y), uv)
            enough.append(count >= config.disparity.min_strip_events)
        expected = (20_000, 40_000, 80_000)[enough.index(True)] if any(enough) else 80_000
        assert not enough[0] and t1 - t0 == expected
        config.disparity.min_strip_events = 10**9  # never enough: the longest window
        capped = LearnedMatcher(seq, config, rect)
        *_, t0, t1 = capped._events_before(t, uv)
        assert t1 - t0 == min(config.disparity.max_event_window_us, t)
