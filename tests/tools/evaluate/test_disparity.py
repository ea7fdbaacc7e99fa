import numpy as np

from evvo.tools.evaluate.disparity import disparity_metrics, errors_by_disparity


def test_metrics_and_errors_by_disparity_on_hand_made_points():
    gt = np.array([1.0, 2.0, 3.0, 7.0, 8.0, 12.0])
    pred = np.array([2.0, 2.5, np.nan, 6.0, 2.0, 12.5])  # errors 1, 0.5, -, -1, -6, 0.5
    m = disparity_metrics(pred, gt)
    assert m["num_points"] == 5 and np.isclose(m["coverage"], 5 / 6)
    assert np.isclose(m["mae_px"], 9 / 5) and np.isclose(m["pe1"], 1 / 5)
    assert np.isclose(m["pe4"], 1 / 5)
    rows = errors_by_disparity(pred, gt, bin_px=5.0)
    assert [(r["gt_from_px"], r["num_points"]) for r in rows] == [(0.0, 2), (5.0, 2), (10.0, 1)]
    assert np.isclose(rows[0]["bias_px"], 0.75) and np.isclose(rows[1]["bias_px"], -3.5)
    assert np.isclose(rows[1]["mae_px"], 3.5) and np.isclose(rows[2]["mae_px"], 0.5)
    assert [r["pe4"] for r in rows] == [0.0, 0.5, 0.0]  # the -6 px mismatch at 8 px
    assert all("sigma_median_px" not in r for r in rows)
    assert errors_by_disparity(np.full(3, np.nan), gt[:3]) == []
    # with sigmas: their median per bin, over the points with a prediction
    sigma = np.array([1.0, 3.0, 99.0, 0.5, 4.5, np.nan])
    rows = errors_by_disparity(pred, gt, bin_px=5.0, sigma_px=sigma)
    assert [r.get("sigma_median_px") for r in rows] == [2.0, 2.5, None]
    # with depth-edge flags: the bin's share on an edge and the 4PE of the flat points
    edge = np.array([False, True, True, False, True, True])
    rows = errors_by_disparity(pred, gt, bin_px=5.0, on_edge=edge)
    assert [r["edge_share"] for r in rows] == [0.5, 0.5, 1.0]
    assert [r.get("pe4_flat") for r in rows] == [0.0, 0.0, None]  # the mismatch is on an edge
    assert all("edge_share" not in r for r in errors_by_disparity(pred, gt, bin_px=5.0))


def test_evaluation_at_the_pipelines_corners(tmp_path):
    """--points corners: the Harris corners of every frame with their GT disparity from the
    depth maps, split into depth-edge and flat corners."""
    import pytest

    from evvo.config import load_config
    from evvo.errors import ConfigError
    from evvo.tools.evaluate.disparity import evaluate_disparity
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    path = simulate(build_config("demo", name="c", seed=8, duration_s=0.3), tmp_path).data_path
    tracks = evaluate_disparity(str(path), None, "classical")
    corners = evaluate_disparity(str(path), None, "classical", None, tmp_path / "m", "corners")
    assert tracks["points"] == "tracks" and "by_depth_edge" not in tracks
    assert corners["points"] == "corners" and corners["num_points"] != tracks["num_points"]
    parts = corners["by_depth_edge"]
    assert parts["edge"]["num_points"] + parts["flat"]["num_points"] == corners["num_points"]
    assert parts["edge"]["num_points"] > 0 and parts["flat"]["num_points"] > 0
    rows = corners["by_gt_disparity"]
    on_edge = sum(r["edge_share"] * r["num_points"] for r in rows)
    assert np.isclose(on_edge, parts["edge"]["num_points"])
    assert all("edge_share" not in r for r in tracks["by_gt_disparity"])
    # points.csv: every corner, with the metrics' errors and edge flags, and its context
    import csv

    with open(tmp_path / "m" / "points.csv") as f:
        table = list(csv.DictReader(f))
    pred = np.array([float(r["disparity_px"]) for r in table])
    gt = np.array([float(r["gt_disparity_px"]) for r in table])
    assert np.isclose(np.nanmean(np.abs(pred - gt)), corners["mae_px"])
    on_edge = np.array([r["on_depth_edge"] == "1" for r in table])
    assert (on_edge & np.isfinite(pred)).sum() == parts["edge"]["num_points"]
    share = np.array([float(r["axis_gradient_share"]) for r in table])
    events = np.array([float(r["events_at_gt_match"]) for r in table])
    assert np.all((share >= 0) & (share <= 1)) and np.nanmax(events) > 0
    assert len({r["t_s"] for r in table}) > 1
    # the near-check columns: empty, the classical matcher has none
    assert all(r["check_score_at_learned"] == "" and r["check_classical_px"] == "" for r in table)
    from typer.testing import CliRunner

    from evvo.cli import app

    args = ["eval-disparity", "-s", str(path), "--points", "corners"]
    text = CliRunner().invoke(app, args)
    assert text.exit_code == 0, text.output
    assert "share on depth edges, 4PE of the others" in text.stdout
    # classical: no median-sigma column, so the share is the 7th field
    bins = [line.split() for line in text.stdout.splitlines() if line.startswith("    [")]
    assert [float(b[6]) for b in bins] == [round(r["edge_share"], 2) for r in rows]
    # the config's feature count is the one the corners are detected with
    few = load_config(None, ["features.max_features=8"])
    fewer = evaluate_disparity(str(path), None, "classical", few, points="corners")
    assert 0 < fewer["num_points"] < corners["num_points"]
    with pytest.raises(ConfigError, match="--points"):
        evaluate_disparity(str(path), None, "classical", points="edges")
    # a real recording has depth and pose GT but no GT tracks: the corners need only the first
    from evvo.errors import GroundTruthError

    path.with_name("c_tracks_gt.h5").unlink()
    real = evaluate_disparity(str(path), None, "classical", points="corners")
    assert real["num_points"] == corners["num_points"] and real["mae_px"] == corners["mae_px"]
    with pytest.raises(GroundTruthError, match="--points corners needs only"):
        evaluate_disparity(str(path), None, "classical")
    path.with_name("c_depth_gt.h5").unlink()
    with pytest.raises(GroundTruthError, match="needs the depth GT"):
        evaluate_disparity(str(path), None, "classical", points="corners")


def _tiny_side_by_side(root):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    return simulate(build_config("tiny", name="t", seed=3, duration_s=0.3), root).data_path


def test_corners_on_frames_without_any(tmp_path, monkeypatch):
    """--points corners: a frame without corners (a blank frame) is skipped (it crashed in the
    depth-edge check); none in any frame is a one-line error (np.min of nothing before)."""
    import pytest
    from typer.testing import CliRunner

    import evvo.frontend.features as features
    from evvo.cli import app
    from evvo.errors import GroundTruthError
    from evvo.tools.evaluate.disparity import evaluate_disparity

    path = _tiny_side_by_side(tmp_path)
    every = evaluate_disparity(str(path), None, "classical", points="corners")
    real_detect = features.detect
    seen = []

    def none_in_every_other(image, *args, **kwargs):
        seen.append(1)
        if len(seen) % 2:
            return np.zeros((0, 2), np.float32)
        return real_detect(image, *args, **kwargs)

    monkeypatch.setattr(features, "detect", none_in_every_other)
    fewer = evaluate_disparity(str(path), None, "classical", points="corners")
    assert 0 < fewer["num_points"] < every["num_points"]
    monkeypatch.setattr(features, "detect", lambda *a, **k: np.zeros((0, 2), np.float32))
    with pytest.raises(GroundTruthError, match="no Harris corner with a GT disparity"):
        evaluate_disparity(str(path), None, "classical", points="corners")
    result = CliRunner().invoke(app, ["eval-disparity", "-s", str(path), "--points", "corners"])
    assert result.exit_code == 2 and "no Harris corner" in result.stderr
    assert "internal error" not in result.output


def test_eval_disparity_out_is_checked_before_and_written_after_the_result(tmp_path, monkeypatch):
    """An --out that cannot be a folder fails before the matching (exit 2, one line); a write
    that fails at the end comes after the printed result, as a one-line error (exit 2)."""
    import errno
    import json

    from typer.testing import CliRunner

    import evvo.tools.evaluate.disparity as disparity
    from evvo.cli import app

    path = _tiny_side_by_side(tmp_path)
    runner = CliRunner()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    opened = []
    real_open = disparity.Sequence.open

    def counted(*args, **kwargs):
        opened.append(1)
        return real_open(*args, **kwargs)

    monkeypatch.setattr(disparity.Sequence, "open", counted)
    base = ["eval-disparity", "-s", str(path), "--json"]
    for out in (blocker, blocker / "sub"):
        result = runner.invoke(app, [*base, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert str(out) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not opened  # refused before the sequence was read

    def disk_full(file, rows):
        raise OSError(errno.ENOSPC, "No space left on device", str(file))

    monkeypatch.setattr(disparity, "write_points_csv", disk_full)
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert "points.csv: cannot write" in result.stderr and "No space left" in result.stderr
    assert json.loads(result.stdout)["num_points"] > 0  # the figures came first
