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
            *_, t0 = matcher._window(t, uv, *matcher._cache[2])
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
    not measure (no events: no learned match inside the range is trusted over the rest, and
    the classical matcher finds no texture to match)."""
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
        assert d_empty.shape == (4,) and np.all(np.isnan(d_empty) | np.isfinite(d_empty))
        if method == "classical":
            assert np.all(np.isnan(d_empty))  # nothing to match against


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

    native = evaluate_disparity(str(held_out), None, "learned")
    config = EvvoConfig()
    config.disparity.learned_downsample = 2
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
