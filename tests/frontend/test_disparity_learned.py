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
    from evvo.frontend.events import patch_event_counts
    from evvo.sequence.m3ed import Sequence

    config = EvvoConfig()
    with Sequence.open(held_out) as seq:
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        frame = seq.frames(config.data.frame_camera)[-1]
        t = frame.t_us
        uv = np.array([[80.0, 40.0], [160.0, 60.0], [240.0, 50.0]])
        events = seq.events(config.data.event_camera)
        centre, shape = strip_geometry(uv, rect.axis, rect.disparity_sign, 0.0)

        def median_count(window_us):
            w = events.read(t - window_us, t)
            xy = rect.event.rectify_events(w.x, w.y)
            return np.median(patch_event_counts(xy[:, 0], xy[:, 1], centre, shape))

        def window_of(min_events):
            config.disparity.min_strip_events = min_events
            matcher = LearnedMatcher(seq, config, rect)
            assert matcher.d_min == 0.0
            matcher(frame, uv)  # fills the per-frame cache
            _, events_1x = matcher._level(frame, 1)
            *_, t0 = matcher._window(t, uv, matcher.d_min, matcher.net.patch, *events_1x)
            return t - t0

        at_20, at_40 = median_count(20_000), median_count(40_000)
        assert 0 < at_20 < at_40
        assert window_of(0) == 20_000  # the trained window by default
        assert window_of(int(at_20)) == 20_000  # enough events already
        assert window_of(int((at_20 + at_40) / 2)) == 40_000  # one doubling is enough
        assert window_of(10**9) == config.disparity.max_event_window_us  # never enough


@pytest.mark.parametrize("method", ["learned", "classical"])
def test_matchers_handle_border_features_and_empty_event_windows(held_out, method):
    """Features on and beyond the image border and a window without events: the matchers
    answer every feature (a disparity or NaN, a sigma), never raise, and say nothing they do
    not measure (no events: NaN from both; the learned network would answer an empty strip
    with a made-up disparity, which a static scene then repeats at every frame)."""
    import numpy as np

    from evvo.config import DisparityMethod, EvvoConfig
    from evvo.frontend.depth import matcher_class
    from evvo.sequence.events import EventWindow
    from evvo.sequence.m3ed import Sequence

    with Sequence.open(held_out) as seq:
        config = EvvoConfig()
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        matcher = matcher_class(DisparityMethod(method))(seq, config, rect)
        frame = seq.frames(config.data.frame_camera)[5]
        w, h = rect.size
        uv = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [-20.0, 5.0], [w / 2, h / 2]])
        d, sigma = matcher(frame, uv)
        assert d.shape == sigma.shape == (4,)
        assert np.all(np.isnan(d) | np.isfinite(d)) and np.all(np.isfinite(sigma) | np.isnan(d))

        def empty(t0_us, t1_us):
            z = np.zeros(0)
            xy, t, pol = z.astype(np.uint16), z.astype(np.int64), z.astype(np.int8)
            return EventWindow(t0_us, t1_us, xy, xy.copy(), t, pol)

        matcher.events.read = empty
        matcher._cache = None
        d_empty, _ = matcher(seq.frames(config.data.frame_camera)[6], uv)
        assert d_empty.shape == (4,)
        assert np.all(np.isnan(d_empty))  # no events: nothing to match against, no answer


def test_downsample_factor_brings_the_focal_length_near_training():
    import numpy as np

    from evvo.frontend.disparity_learned import downsample_factor, downsample_image, downsampled

    assert downsample_factor(280.2) == 1 and downsample_factor(120.0) == 1  # demo, tiny
    assert downsample_factor(1034.9) == 3 and downsample_factor(1100.0) == 3  # M3ED
    assert downsample_factor(1034.9, configured=2) == 2
    # pixel centres: the 4x4 block of pixels 0-3 is pixel 0, at its centre 1.5
    assert np.allclose(downsampled(np.array([[1.5, 5.5]]), 4), [[0.0, 1.0]])
    image = np.arange(10 * 9, dtype=np.uint8).reshape(10, 9)
    small = downsample_image(image, 4)  # cropped to 8 x 8, then block means
    assert small.shape == (2, 2) and small[0, 0] == round(image[:4, :4].mean())


def test_learned_disparity_on_a_downsampled_pair_is_in_full_resolution_pixels(held_out):
    """The same sequence seen by the network at half resolution: its disparities come back
    in the sequence's pixels (a factor left out would halve them), less precise but close."""
    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.evaluate.disparity import evaluate_disparity, gt_disparity_samples

    plain = EvvoConfig()
    plain.disparity.near_check_min_px = None  # the network alone: the check keeps its own set
    native = evaluate_disparity(str(held_out), None, "learned", plain)
    config = plain.model_copy(deep=True)
    config.disparity.learned_downsample = 2
    config.disparity.learned_refine = False  # the downsampled pass alone
    half = evaluate_disparity(str(held_out), None, "learned", config)
    assert half["num_points"] == native["num_points"]
    with Sequence.open(held_out) as seq:
        frames = seq.frames(config.data.frame_camera).ts_us
        samples = gt_disparity_samples(TracksGroundTruth(seq.paths.tracks_gt), frames)
    mean_gt = np.concatenate([d for _, d in samples.values()]).mean()

    def bias(result):
        rows = result["by_gt_disparity"]
        return sum(b["bias_px"] * b["num_points"] for b in rows) / result["num_points"]

    assert abs(bias(half) - bias(native)) < 0.25 * mean_gt  # with the factor left out: -0.5
    assert native["mae_px"] < half["mae_px"] < 2.5 * native["mae_px"]


def test_downsampled_disparity_and_sigma_come_back_in_full_resolution_pixels(held_out):
    """The network's answer (in the pixels it sees) times the factor: disparity and sigma."""
    import numpy as np
    import torch

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_learned import LearnedMatcher
    from evvo.sequence.m3ed import Sequence

    config = EvvoConfig()
    config.disparity.learned_downsample = 3
    config.disparity.learned_refine = False  # the downsampled pass alone
    with Sequence.open(held_out) as seq:
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        matcher = LearnedMatcher(seq, config, rect)
        seen = {}

        def predict(template, strip):
            seen["template"], seen["strip"] = template, strip
            n = len(template)
            return torch.full((n,), 2.5), torch.full((n,), 0.5)

        matcher.net.predict = predict
        uv = np.array([[100.0, 60.0], [200.0, 90.0]])
        d, sigma = matcher(seq.frames(config.data.frame_camera)[-1], uv)
    assert np.allclose(d, 3 * (matcher.d_min + 2.5))
    assert np.allclose(sigma, 3 * np.sqrt(2.0) * 0.5 * config.disparity.learned_sigma_scale)
    p = matcher.net.patch  # the inputs keep the network's sizes
    assert seen["template"].shape[-2:] == (p, p) and seen["strip"].shape[-2:] == (2 * p, p)


def test_refining_pass_centres_its_strip_on_the_coarse_answer(held_out, monkeypatch):
    """On a downsampled pair the refining network (loaded by default) looks again at full
    resolution: the full-resolution frame, events and feature positions, its strip starting so
    that the coarse answer falls at the centre it was trained for (at 0 at the earliest); its
    disparity and sigma are the ones returned, in full-resolution pixels. At 1x there is no
    refining pass."""
    import numpy as np
    import torch

    import evvo.frontend.disparity_learned as matcher_module
    from evvo.config import EvvoConfig
    from evvo.sequence.m3ed import Sequence

    config = EvvoConfig()
    calls = []
    real = matcher_module.disparity_inputs

    def spy(image, xy, *args, **kwargs):
        start = np.broadcast_to(args[7], (len(args[4]),)).copy()
        calls.append((image.shape, np.asarray(xy).copy(), np.asarray(args[4]).copy(), start))
        return real(image, xy, *args, **kwargs)

    monkeypatch.setattr(matcher_module, "disparity_inputs", spy)
    with Sequence.open(held_out) as seq:
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        assert matcher_module.LearnedMatcher(seq, config, rect).refine_net is None  # 1x
        config.disparity.learned_downsample = 3
        matcher = matcher_module.LearnedMatcher(seq, config, rect)
        assert matcher.refine_net.trained_refine_centre_px == 15.0  # the committed refiner
        coarse = torch.tensor([10.0, 2.0])  # 30 and 6 px at full resolution
        matcher.net.predict = lambda template, strip: (coarse, torch.full((2,), 0.5))
        matcher.refine_net.predict = lambda template, strip: (
            torch.tensor([14.0, 7.0]),
            torch.tensor([0.4, 0.8]),
        )
        uv = np.array([[100.0, 60.0], [200.0, 90.0]])
        frame = seq.frames(config.data.frame_camera)[-1]
        d, sigma = matcher(frame, uv)
        w = seq.events(config.data.event_camera).read(frame.t_us - matcher.window_us, frame.t_us)
        xy_full = rect.event.rectify_events(w.x, w.y)
    (small, xy_small, uv_small, d_coarse), (full, xy_refine, uv_refine, d_refine) = calls
    assert full == rect.frame.rectify_image(frame.image).shape  # the full pair
    assert small[0] == full[0] // 3 and np.allclose(d_coarse, matcher.d_min)
    np.testing.assert_allclose(uv_small, (uv + 0.5) / 3 - 0.5)
    np.testing.assert_array_equal(uv_refine, uv)
    np.testing.assert_array_equal(xy_refine, xy_full)
    assert np.abs(xy_small).max() < np.abs(xy_full).max() / 2
    np.testing.assert_allclose(d_refine, [30.0 - 15.0, 0.0])  # 6 - 15 < 0: from 0
    np.testing.assert_allclose(d, [15.0 + 14.0, 7.0])
    scale = config.disparity.learned_sigma_scale
    np.testing.assert_allclose(sigma, scale * np.sqrt(2.0) * np.array([0.4, 0.8]))


def test_first_frame_sees_the_events_after_it_mirrored_in_time(held_out):
    """A frame with no full event window before it (the simulator's recordings start with a
    frame) gets the window after it, mirrored: times inside the window before the frame, sorted,
    polarities flipped; and the learned disparity there is about as good as at later frames."""
    import cv2
    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.frontend.depth import GTDepth, GTDisparity
    from evvo.frontend.disparity_learned import LearnedMatcher, events_before, starts_inside
    from evvo.sequence.m3ed import Sequence

    config = EvvoConfig()
    window_us = 20_000
    with Sequence.open(held_out) as seq:
        events = seq.events(config.data.event_camera)
        frames = seq.frames(config.data.frame_camera)
        first, later = frames[0], frames[5]
        assert first.t_us - window_us < events.t_first_us <= later.t_us - window_us

        assert starts_inside(events, first.t_us, window_us)
        assert not starts_inside(events, later.t_us, window_us)
        x, y, t, p = events_before(events, first.t_us, window_us, mirror=True)
        after = events.read(first.t_us, first.t_us + window_us)
        assert len(t) == len(after) > 100
        assert np.all(np.diff(t) >= 0)
        assert t.min() >= first.t_us - window_us and t.max() < first.t_us
        assert np.array_equal(x, after.x[::-1]) and np.array_equal(y, after.y[::-1])
        assert np.array_equal(p, 1 - after.p[::-1]) and p.dtype == after.p.dtype
        # a frame with a full window before it gets exactly that window
        w = events.read(later.t_us - window_us, later.t_us)
        got = events_before(events, later.t_us, window_us)
        assert all(np.array_equal(a, b) for a, b in zip(got, (w.x, w.y, w.t_us, w.p), strict=True))

        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        matcher = LearnedMatcher(seq, config, rect)
        gt = GTDisparity(
            GTDepth(seq, config), rect, config.data.event_camera, config.data.frame_camera
        )

        def error_px(frame):
            image = rect.frame.rectify_image(frame.image)
            corners = cv2.goodFeaturesToTrack(image, 60, 0.01, 8, blockSize=5)
            uv = corners.reshape(-1, 2).astype(np.float64)
            d, _ = matcher(frame, uv)
            err = np.abs(d - gt.at("frame", uv, frame.t_us))
            return float(np.nanmedian(err)), int(np.isfinite(err).sum())

        first_err, first_n = error_px(first)
        later_err, _ = error_px(later)
        assert first_n >= 20  # the first frame has disparities (it had none before)
        assert first_err < max(1.0, 2.0 * later_err), (first_err, later_err)

        # switched off: no disparity at a frame without a full window before it, as before
        config.disparity.mirror_first_window = False
        matcher = LearnedMatcher(seq, config, rect)
        assert np.isnan(matcher(first, np.array([[100.0, 50.0]]))[0]).all()
        # a longer window at slow motion (min_strip_events) starts at the stream's start
        config.disparity.min_strip_events = 10**9
        matcher = LearnedMatcher(seq, config, rect)
        frame = frames[1]  # 40 ms: a full trained window, not the longest one
        assert not matcher._mirrors(frame.t_us)
        matcher(frame, np.array([[100.0, 50.0]]))
        _, events_1x = matcher._level(frame, 1)
        *_, t0 = matcher._window(frame.t_us, np.array([[100.0, 50.0]]), 0.0, 31, *events_1x)
        assert t0 == 0 and np.all(events_1x[1] >= 0)


def test_near_check_counts_only_features_with_a_learned_answer():
    """A feature without a learned answer (no events in its strip: NaN) is neither checked nor
    left out by the near check, even where the classical matcher finds a near surface."""
    import types

    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_learned import LearnedMatcher

    m = LearnedMatcher.__new__(LearnedMatcher)  # only the check's own state
    m.config = EvvoConfig().disparity
    m.num_checked = m.num_vetoed = 0
    m._level = lambda frame, k: (None, None)
    near = (np.array([40.0, 120.0]), np.array([0.95, 0.95]), np.array([0.95, np.nan]))
    m.near_check = types.SimpleNamespace(scored=lambda *args, **kwargs: near)
    d = m._checked_near(types.SimpleNamespace(t_us=0), np.zeros((2, 2)), np.array([40.0, np.nan]))
    assert d[0] == 40.0 and np.isnan(d[1])
    assert (m.num_checked, m.num_vetoed) == (1, 0)


def test_near_check_leaves_out_learned_answers_that_miss_a_near_classical_match(held_out):
    """The near check (``disparity.near_check_min_px``) removes a learned disparity only where
    the classical matcher finds a near surface (at least the threshold, scored well enough) and
    the learned answer is far from it; every other answer comes back unchanged."""
    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_learned import LearnedMatcher
    from evvo.sequence.m3ed import Sequence

    config = EvvoConfig()
    with Sequence.open(held_out) as seq:
        rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
        frame = seq.frames(config.data.frame_camera)[5]
        w, h = rect.size
        uv = np.column_stack([np.linspace(20, w - 20, 12), np.linspace(20, h - 20, 12)])
        config.disparity.near_check_min_px = None
        plain_matcher = LearnedMatcher(seq, config, rect)
        assert plain_matcher.near_check is None
        plain, plain_sigma = plain_matcher(frame, uv)
        assert plain_matcher.last_check is None
        config.disparity.near_check_min_px = 45.0
        config.disparity.near_check_search_px = 150.0
        matcher = LearnedMatcher(seq, config, rect)
        checked, checked_sigma = matcher(frame, uv)  # no near surface in this scene
        assert matcher.num_checked == len(uv) and matcher.num_vetoed == 0
        # its classical search has its own reach; the learned answers keep theirs
        assert matcher.near_check.config.max_disparity_px == config.disparity.near_check_search_px
        assert matcher.near_check.config is not matcher.config
        assert matcher.config.max_disparity_px == EvvoConfig().disparity.max_disparity_px
        assert np.array_equal(checked, plain, equal_nan=True)
        assert np.array_equal(checked_sigma, plain_sigma, equal_nan=True)

        # classical answers: near and sure / near and unsure / far / near and agreeing / none /
        # near and sure, but the learned answer scores nearly as well there
        classical = np.array([60.0, 60.0, 20.0, 60.0, np.nan, 60.0])
        score = np.array([0.8, 0.4, 0.9, 0.8, np.nan, 0.8])
        at_learned = np.array([0.1, 0.1, 0.1, 0.1, np.nan, 0.7])
        asked = []

        def scored(frame, uv, frame_rect, at_disparity_px):
            asked.append(at_disparity_px)
            return classical, score, at_learned

        matcher.near_check.scored = scored
        learned = np.array([10.0, 10.0, 10.0, 50.0, 10.0, 10.0])
        out = matcher._checked_near(frame, uv[:6], learned)
        assert np.array_equal(asked[0], learned)  # the score is asked at the learned answers
        # what it saw, for eval-disparity's points.csv
        check = matcher.last_check
        assert np.array_equal(check["learned_px"], learned)
        assert np.array_equal(check["score_at_learned"], at_learned, equal_nan=True)
        assert np.isnan(out[0]) and np.array_equal(out[1:], learned[1:])
        assert matcher.num_vetoed == 1
        config.disparity.near_check_min_margin = None  # any disagreement is left out
        out = matcher._checked_near(frame, uv[:6], learned)
        assert np.isnan(out[[0, 5]]).all() and np.array_equal(out[1:5], learned[1:5])
        config.disparity.near_check_min_margin = 0.2
        # the threshold of the difference
        config.disparity.near_check_max_diff_px = 5.0
        assert np.isnan(matcher._checked_near(frame, uv[:6], learned)[3])


def test_bfloat16_learned_disparity_comes_back_as_float64_near_float32(held_out):
    """``tracker.precision=bfloat16`` runs the disparity network under autocast: its answers
    come back in float64, within a fraction of a pixel of float32's at most corners."""
    import numpy as np

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_learned import LearnedMatcher
    from evvo.frontend.features import detect
    from evvo.frontend.weights import native_bfloat16
    from evvo.sequence.m3ed import Sequence

    if not native_bfloat16("cpu"):
        pytest.skip("needs a CPU with native bfloat16")
    answers = {}
    with Sequence.open(held_out) as seq:
        for precision in ("float32", "bfloat16"):
            config = EvvoConfig()
            config.tracker.precision = precision
            rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
            frame = seq.frames(config.data.frame_camera)[5]
            uv = detect(frame.image, config.features).astype(np.float64)
            answers[precision] = LearnedMatcher(seq, config, rect)(frame, uv)
    (d32, _), (d16, s16) = answers["float32"], answers["bfloat16"]
    assert d16.dtype == s16.dtype == np.float64 and len(d16) >= 10
    both = np.isfinite(d32) & np.isfinite(d16)
    assert both.mean() > 0.8
    assert np.median(np.abs(d16 - d32)[both]) < 0.3  # px
    assert not np.array_equal(d16, d32)


def test_a_strip_offset_moves_the_strip_not_the_answers(held_out):
    """disparity.learned_strip_offset_px starts the strip that many px lower; the answers are
    still disparities (the offset is taken back out): at a demo scene's corners they agree
    with those without it to well under the offset, and with the GT as well as before."""
    import cv2
    import numpy as np

    from evvo.config import load_config
    from evvo.frontend.depth import GTDepth, GTDisparity
    from evvo.frontend.disparity_learned import LearnedMatcher
    from evvo.sequence.m3ed import Sequence

    offset = 4.0
    with Sequence.open(held_out) as seq:
        answers, errors = {}, {}
        for off in (0.0, offset):
            config = load_config(None, [f"disparity.learned_strip_offset_px={off}"])
            rect = seq.rectification(config.data.event_camera, config.data.frame_camera)
            matcher = LearnedMatcher(seq, config, rect)
            assert matcher.d_min == -off
            gt = GTDisparity(
                GTDepth(seq, config), rect, config.data.event_camera, config.data.frame_camera
            )
            frame = seq.frames(config.data.frame_camera)[5]
            image = rect.frame.rectify_image(frame.image)
            corners = cv2.goodFeaturesToTrack(image, 60, 0.01, 8, blockSize=5)
            uv = corners.reshape(-1, 2).astype(np.float64)
            answers[off], _ = matcher(frame, uv)
            errors[off] = np.abs(answers[off] - gt.at("frame", uv, frame.t_us))
    both = np.isfinite(answers[0.0]) & np.isfinite(answers[offset])
    assert both.sum() > 20
    assert np.median(np.abs(answers[offset] - answers[0.0])[both]) < 0.25 * offset
    assert np.nanmedian(errors[offset]) < np.nanmedian(errors[0.0]) + 0.5
