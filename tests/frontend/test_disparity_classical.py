import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.config import DisparityConfig
from evvo.frontend.disparity_classical import match_disparity
from evvo.sequence.rectify import DisparityAxis


class _Rect:
    def __init__(self, axis, sign):
        self.axis, self.disparity_sign = axis, sign


@pytest.mark.parametrize("axis", [DisparityAxis.u, DisparityAxis.v])
@pytest.mark.parametrize("sign", [1, -1])
def test_match_recovers_a_known_shift(axis, sign):
    """Event image = the gradient image moved by d along the axis: d comes back sub-pixel."""
    rng = np.random.default_rng(0)
    grad = cv2.GaussianBlur(rng.random((160, 200)).astype(np.float32), (0, 0), 2.0)
    d_true = 7.3
    shift = np.float32(
        [
            [1, 0, sign * d_true if axis == DisparityAxis.u else 0],
            [0, 1, sign * d_true if axis == DisparityAxis.v else 0],
        ]
    )
    events = cv2.warpAffine(grad, shift, (200, 160), flags=cv2.INTER_CUBIC)
    uv = np.array([[100.0, 80.0], [90.5, 70.25], [120.0, 85.0]])
    config = DisparityConfig(max_disparity_px=20.0)
    d, score = match_disparity(grad, events, uv, _Rect(axis, sign), config)
    np.testing.assert_allclose(d, d_true, atol=0.25)
    assert (score > 0.9).all()
    # the score at asked disparities: at the answer nearly the best, off it lower, none
    # outside the searched range or where none is asked
    at = np.array([d_true, d_true + 6.0, np.nan])
    _, _, score_at = match_disparity(grad, events, uv, _Rect(axis, sign), config, at)
    assert score_at[0] > 0.8 and score_at[1] < score[1] - 0.2 and np.isnan(score_at[2])
    _, _, beyond = match_disparity(grad, events, uv, _Rect(axis, sign), config, np.full(3, 40.0))
    assert np.isnan(beyond).all()
    # a search that starts at 5 px: the curve's first entry is 5 px; none asked below it
    shifted = DisparityConfig(min_disparity_px=5.0, max_disparity_px=20.0)
    at = np.array([d_true, 3.0, d_true + 6.0])
    _, best, score_at = match_disparity(grad, events, uv, _Rect(axis, sign), shifted, at)
    assert score_at[0] > 0.8 and np.isnan(score_at[1]) and score_at[2] < best[2] - 0.2
    flat = np.zeros_like(grad)  # no texture: no match
    d_flat, _ = match_disparity(flat, events, uv, _Rect(axis, sign), config)
    assert np.isnan(d_flat).all()


def test_eval_disparity_classical_and_errors(tmp_path):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    sbs = simulate(build_config("tiny", name="d", seed=7, duration_s=0.6), tmp_path).data_path
    runner = CliRunner()
    out = runner.invoke(app, ["eval-disparity", "-s", str(sbs), "--json", "--out", str(tmp_path)])
    assert out.exit_code == 0, out.output
    m = json.loads(out.stdout)
    assert {"mae_px", "rmse_px", "pe1", "pe4", "num_points"} <= set(m)
    assert m["num_points"] > 30 and 0.5 < m["coverage"] <= 1
    assert np.isfinite(m["mae_px"]) and m["rmse_px"] >= m["mae_px"]  # quality: the benchmark
    assert json.loads((tmp_path / "metrics.json").read_text()) == m
    # the text report: the headline, then one line per GT-disparity bin
    text = runner.invoke(app, ["eval-disparity", "-s", str(sbs)])
    assert text.exit_code == 0, text.output
    assert f"on {m['num_points']} points" in text.stdout and "by GT disparity" in text.stdout
    bins = [line for line in text.stdout.splitlines() if line.startswith("    [")]
    assert len(bins) == len(m["by_gt_disparity"]) > 0
    assert "median sigma" not in text.stdout  # the classical matcher's sigma is a constant
    bad = runner.invoke(app, ["eval-disparity", "-s", str(sbs), "--disparity", "gt"])
    assert bad.exit_code == 2 and "choose learned or classical" in bad.stderr
    al = simulate(build_config("tiny", name="a", seed=7, duration_s=0.1, rig="aligned"), tmp_path)
    bad = runner.invoke(app, ["eval-disparity", "-s", str(al.data_path)])
    assert bad.exit_code == 2 and "aligned rig" in bad.stderr


@pytest.mark.parametrize(
    ("width_px", "sets", "window_us"),
    [(320, {}, 20_000), (1280, {}, 2_000), (1280, {"event_window_us": 7_000}, 7_000)],
)
def test_matcher_reads_the_event_window_of_its_image_width(width_px, sets, window_us):
    """At M3ED's 1280 px the image moves four times as many pixels as at 320 px: the default
    window before the frame is shorter there; a set value is used as set."""
    from types import SimpleNamespace

    from evvo.config import EvvoConfig
    from evvo.frontend.disparity_classical import ClassicalMatcher

    reads = []

    class Events:
        def read(self, t0_us, t1_us):
            reads.append((t0_us, t1_us))
            return SimpleNamespace(x=np.zeros(0), y=np.zeros(0))

    seq = SimpleNamespace(events=lambda name: Events())
    rect = SimpleNamespace(
        size=(width_px, 100),
        axis=DisparityAxis.v,
        disparity_sign=1,
        event=SimpleNamespace(rectify_events=lambda x, y: np.zeros((0, 2))),
        frame=SimpleNamespace(rectify_image=lambda image: image),
    )
    config = EvvoConfig(disparity=DisparityConfig(**sets))
    matcher = ClassicalMatcher(seq, config, rect)
    frame = SimpleNamespace(t_us=1_000_000, image=np.full((100, width_px), 128, np.uint8))
    d, sigma = matcher(frame, np.zeros((0, 2)))
    assert len(d) == len(sigma) == 0
    assert reads == [(1_000_000 - window_us, 1_000_000)]
