"""`evvo eval-tracks --pipeline`: the pipeline's tracks against the exact projections."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.cli.base import run_config
from evvo.errors import GroundTruthError, SequenceError
from evvo.tools.evaluate.pipeline_tracks import TrackErrors, evaluate_pipeline_tracks

runner = CliRunner()


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("tracksim")
    simulate(build_config("tiny", name="side", seed=5, duration_s=0.4), root)
    return root


def _evaluate(sim_root, tracks, out=None, disparity="gt"):
    cfg = run_config(None, ["output.progress=false"], tracks, disparity)
    return evaluate_pipeline_tracks("m3ed/side", cfg, sim_root, out)


def test_gt_tracks_sit_on_their_points(sim_root):
    result = _evaluate(sim_root, "gt")
    assert result["num_tracks"] > 10
    assert set(result["per_camera"]) == {"ovc/left", "prophesee/left"}
    for stats in result["per_camera"].values():
        assert stats["num_observations"] > 100
        assert stats["p90_error_px"] < 1e-3  # the same points, the same exact poses
        assert stats["num_slips"] == 0
    assert result["num_tracks_with_slip"] == 0


def test_klt_tracks_are_judged_and_written(sim_root, tmp_path):
    result = _evaluate(sim_root, "klt", tmp_path)
    frame = result["per_camera"]["ovc/left"]
    assert set(result["per_camera"]) == {"ovc/left"}  # klt: frames only
    assert 0 < frame["median_error_px"] < 1.0, frame  # a clean-ish tiny scene, slow motion
    assert frame["within_3px"] > 0.8
    by_age = frame["median_error_px_by_age_s"]
    assert sum(row[2] for row in by_age) == frame["num_observations"]
    assert by_age[0][0] == 0.0 and by_age[0][1] <= 0.05
    rows = list(csv.DictReader(open(tmp_path / "track_errors.csv")))
    assert len(rows) == result["num_observations"]
    errors = np.array([float(r["error_px"]) for r in rows])
    assert np.median(errors) == pytest.approx(result["median_error_px"], abs=1e-3)
    assert json.loads((tmp_path / "metrics.json").read_text()) == result
    assert (tmp_path / "track_errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hybrid_frame_observations_are_split_by_klt(sim_root):
    cfg = run_config(None, ["output.progress=false", "data.t1_s=0.2"], "hybrid", "gt")
    result = evaluate_pipeline_tracks("m3ed/side", cfg, sim_root)
    by_klt = result["at_frames_by_klt"]
    assert set(by_klt) == {"confirmed", "unconfirmed", "after_unconfirmed"}
    counted = sum(s["num_observations"] for s in by_klt.values())
    assert counted == result["per_camera"]["ovc/left"]["num_observations"]  # frames only
    assert by_klt["confirmed"]["num_observations"] > 0
    assert "at_frames_by_klt" not in _evaluate(sim_root, "klt")


def test_points_from_the_depth_maps_sit_on_the_gt_tracks(sim_root, monkeypatch):
    """The path every tracker but gt takes: the point from the GT depth maps at the track's
    first pixel (moved with the exact poses), not the GT track's own depth."""
    import dataclasses

    from evvo.tools.evaluate import pipeline_tracks

    steps = pipeline_tracks.track_steps

    def without_depth(*args):
        for step in steps(*args):
            yield dataclasses.replace(step, depth_m=None)

    monkeypatch.setattr(pipeline_tracks, "track_steps", without_depth)
    result = _evaluate(sim_root, "gt")
    assert result["num_tracks"] > 10
    assert result["num_tracks_without_depth"] < result["num_tracks"]  # depth edges: not judged
    assert result["p90_error_px"] < 0.05, result  # the depth maps' sampling, nothing more


def test_no_observation_after_the_first_steps(sim_root):
    cfg = run_config(None, ["output.progress=false"], "gt", "gt", None, 0.001)
    result = evaluate_pipeline_tracks("m3ed/side", cfg, sim_root)
    assert result["num_observations"] == 0 and "median_error_px" not in result
    args = ["eval-tracks", "-s", "m3ed/side", "--data-root", str(sim_root), "--pipeline"]
    out = runner.invoke(app, [*args, "--tracks", "gt", "--t1", "0.001"])
    assert out.exit_code == 0, out.output
    assert "no observation after the tracks' first steps" in out.output


def test_a_jump_is_a_slip_slow_drift_is_not():
    errors = TrackErrors(slip_px=3.0)
    ids = np.array([1, 2])
    for t_us, e in enumerate([(0.0, 0.0), (1.0, 0.5), (2.0, 4.0), (2.5, 4.2)]):
        errors.add(t_us, "cam", ids, np.zeros((2, 2)), np.array(e), np.full(2, t_us))
    errors.add(9, "other", ids, np.zeros((2, 2)), np.array([50.0, 50.0]), np.full(2, 9))
    assert errors.slips == {"cam": 1, "other": 0}  # 0.5 -> 4.0 on track 2; first steps: none
    assert errors.tracks_with_slip == {2}
    summary = errors.summary("cam")  # the first step (age 0, error 0 by construction): out
    assert summary["num_observations"] == 6 and summary["num_slips"] == 1
    assert summary["within_1px"] == pytest.approx(2 / 6)


def test_hybrid_frame_errors_are_split_by_what_klt_did():
    errors = TrackErrors(slip_px=3.0)
    ids, uv = np.array([1, 2, 3]), np.zeros((3, 2))
    assert errors.klt_summary() is None
    steps = [  # (errors, confirmed): track 2 is unconfirmed at the second frame
        ([0.0, 0.0, 0.0], [True, True, True]),
        ([0.1, 5.0, 0.2], [True, False, True]),
        ([0.2, 6.0, 0.3], [True, True, True]),
    ]
    for t_us, (e, ok) in enumerate(steps):
        errors.add(t_us, "frame", ids, uv, np.array(e), np.full(3, t_us), np.array(ok))
        errors.note_unconfirmed(ids, np.array(ok))
    errors.add(9, "events", ids, uv, np.full(3, 9.0), np.full(3, 9))  # between frames: none
    by_klt = errors.klt_summary()
    assert {k: v["num_observations"] for k, v in by_klt.items()} == {
        "confirmed": 4,  # the first frame is every track's start (age 0): not counted
        "unconfirmed": 1,
        "after_unconfirmed": 1,
    }
    assert by_klt["unconfirmed"]["median_error_px"] == 5.0
    assert by_klt["after_unconfirmed"]["median_error_px"] == 6.0
    assert by_klt["confirmed"]["median_error_px"] == pytest.approx(0.2)  # 0.1, 0.2, 0.2, 0.3


def test_a_wrong_or_missing_simulation_record_or_depth_is_refused(sim_root, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(sim_root, root)
    record = root / "side" / "side_simulation.json"
    sim = json.loads(record.read_text())
    sim["config"]["seed"] += 1  # another motion than the one the files were made with
    record.write_text(json.dumps(sim))
    with pytest.raises(GroundTruthError, match="differ from its simulation record"):
        _evaluate(root, "gt")
    record.write_text(
        json.dumps({**sim, "config": {**sim["config"], "seed": sim["config"]["seed"] - 1}})
    )
    (root / "side" / "side_depth_gt.h5").unlink()  # gt tracks bring their own depth
    assert _evaluate(root, "gt")["num_tracks"] > 10
    with pytest.raises(GroundTruthError, match="needs the GT depth maps"):
        _evaluate(root, "klt")
    record.unlink()
    with pytest.raises(SequenceError, match="side_simulation.json: missing"):
        _evaluate(root, "gt")
    args = ["eval-tracks", "-s", "m3ed/side", "--data-root", str(root), "--pipeline"]
    result = runner.invoke(app, [*args, "--tracks", "gt"])
    assert result.exit_code != 0
    assert "side_simulation.json: missing" in result.output


def test_cli_prints_per_camera_lines_and_refuses_pipeline_options_alone(sim_root):
    args = ["eval-tracks", "-s", "m3ed/side", "--data-root", str(sim_root)]
    result = runner.invoke(app, [*args, "--pipeline", "--tracks", "gt", "--t1", "0.2"])
    assert result.exit_code == 0, result.output
    assert "ovc/left:" in result.output and "prophesee/left:" in result.output
    assert "0.00-0.19 s" in result.output or "0.00-0.20 s" in result.output
    for extra in (["--disparity", "gt"], ["--slip-px", "2"], ["--t1", "0.2"]):
        result = runner.invoke(app, [*args, *extra])
        assert result.exit_code != 0 and "go with --pipeline" in result.output
    result = runner.invoke(app, [*args, "--tracks", "gt"])
    assert result.exit_code != 0 and "choose hybrid, klt, events" in result.output


def test_pipeline_out_is_checked_before_and_written_after_the_result(
    sim_root, tmp_path, monkeypatch
):
    """--pipeline with an --out that cannot be a folder fails before the tracking (exit 2, one
    line); a write that fails at the end comes after the printed result (exit 2, one line)."""
    import errno

    import evvo.tools.evaluate.pipeline_tracks as pt

    blocker = tmp_path / "file"
    blocker.write_text("x")
    steps = []
    real_steps = pt.track_steps

    def counted(*args, **kwargs):
        steps.append(1)
        return real_steps(*args, **kwargs)

    monkeypatch.setattr(pt, "track_steps", counted)
    args = ["eval-tracks", "-s", "m3ed/side", "--data-root", str(sim_root), "--pipeline"]
    args += ["--tracks", "gt", "--t1", "0.2", "--json"]
    for out in (blocker, blocker / "sub"):
        result = runner.invoke(app, [*args, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert str(out) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not steps  # refused before the tracking

    def disk_full(errors, path, *rest):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(pt, "plot_track_errors", disk_full)
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert "track_errors.png: cannot write" in result.stderr and "internal" not in result.output
    assert json.loads(result.stdout)["num_tracks"] > 10  # the figures came first
