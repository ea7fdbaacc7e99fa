"""`evvo eval-landmarks` (tools/evaluate/landmarks.py): a run's landmarks against the GT depth."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.outputs import read_ply_landmarks, write_ply_landmarks
from evvo.sequence.m3ed import Sequence
from evvo.tools.evaluate.trajectory import read_tum

runner = CliRunner()


@pytest.fixture(scope="module")
def gt_run(tmp_path_factory):
    """A `gt` + `gt` run on a tiny sequence: its landmarks are the GT points."""
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("lmsim")
    simulate(build_config("tiny", name="side", seed=5, duration_s=0.6, pose_rate_hz=50), root)
    out = root / "run"
    args = ["run", "-s", "m3ed/side", "--data-root", str(root), "--out", str(out)]
    result = runner.invoke(app, [*args, "--tracks", "gt", "--disparity", "gt"])
    assert result.exit_code == 0, result.output
    return root, out


def _eval(run, *args):
    result = runner.invoke(app, ["eval-landmarks", "--run", str(run), "--json", *args])
    return result


def test_the_landmarks_of_a_gt_run_lie_on_the_gt_surface(gt_run):
    _, run = gt_run
    result = _eval(run)  # the sequence and data root from run.json
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["num_landmarks"] == report["num_with_birth"] > 10
    assert report["num_with_gt"] >= 0.8 * report["num_landmarks"]  # not at the depth edges
    assert report["depth_rel_error_abs_median"] < 0.01
    assert report["offset_cam_median_m"] < 0.02 and report["offset_world_median_m"] < 0.05
    assert sum(b["num"] for b in report["by_birth_time_s"]) == report["num_with_gt"]
    assert sum(b["num"] for b in report["by_gt_range_m"]) == report["num_with_gt"]


def test_a_map_moved_short_along_its_rays_reads_as_short(gt_run, tmp_path):
    """Each landmark moved 10 % nearer its birth camera (the run's own pose of that keyframe):
    the depth error reads -10 % on nearly all of them, and the files of --out are written."""
    import shutil

    root, run = gt_run
    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    landmarks, cameras = read_ply_landmarks(moved / "landmarks.ply")
    assert set(cameras) == {"prophesee/left", "ovc/left"}  # the rig's, in the header
    keyframes = read_tum(moved / "keyframes.tum")
    p = np.column_stack([landmarks["x"], landmarks["y"], landmarks["z"]]).astype(np.float64)
    with Sequence.open("m3ed/side", root) as seq:
        T_body_cam = [seq.transform("prophesee/left", name) for name in cameras]
    for i, (t_s, camera) in enumerate(zip(landmarks["t_s"], landmarks["camera"], strict=True)):
        k = int(np.argmin(np.abs(keyframes.t_s - t_s)))
        assert abs(keyframes.t_s[k] - t_s) < 1e-6  # born at a keyframe
        centre = (keyframes.T_world_cam[k] @ T_body_cam[camera])[:3, 3]
        p[i] = centre + 0.9 * (p[i] - centre)
    landmarks["x"], landmarks["y"], landmarks["z"] = p.T
    write_ply_landmarks(moved / "landmarks.ply", landmarks, cameras)
    out = tmp_path / "report"
    result = _eval(moved, "-s", "m3ed/side", "--data-root", str(root), "--out", str(out))
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["depth_rel_error_median"] == pytest.approx(-0.1, abs=0.01)
    assert report["share_short"] > 0.95
    assert json.loads((out / "landmarks.json").read_text()) == report
    rows = np.loadtxt(out / "landmark_errors.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(rows) == report["num_with_gt"]
    assert (out / "landmarks.png").stat().st_size > 1000


def test_bad_run_folders_give_one_line_errors(gt_run, tmp_path):
    _, run = gt_run
    empty = tmp_path / "empty"
    empty.mkdir()
    result = _eval(empty)
    assert result.exit_code == 2 and "run.json: not found" in result.output
    assert isinstance(result.exception, SystemExit)  # handled: one line, no traceback
    result = _eval(run, "--bin", "0")
    assert result.exit_code == 2 and "--bin 0.0: must be a number > 0" in result.output
    import shutil

    old = tmp_path / "old"
    shutil.copytree(run, old)
    points = np.column_stack([read_ply_landmarks(run / "landmarks.ply")[0][a] for a in "xyz"])
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex "
        f"{len(points)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    (old / "landmarks.ply").write_bytes(header.encode() + points.astype("<f4").tobytes())
    result = _eval(old)
    assert result.exit_code == 2 and "carry no birth" in result.output
    (old / "landmarks.ply").unlink()
    result = _eval(old)
    assert result.exit_code == 2 and "landmarks.ply: no such file" in result.output


def test_a_sequence_without_depth_gt_is_a_one_line_error(gt_run, tmp_path):
    import shutil

    root, run = gt_run
    bare = tmp_path / "bare"
    shutil.copytree(root / "side", bare / "side")
    (bare / "side" / "side_depth_gt.h5").unlink()
    result = _eval(run, "-s", "m3ed/side", "--data-root", str(bare))
    assert result.exit_code == 2 and "needs the GT depth maps" in result.output
    assert isinstance(result.exception, SystemExit)
