import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app

runner = CliRunner()


def _info(*args):
    return runner.invoke(app, ["info", *args])


def test_info_json_keys_and_values(make_sequence, rig):
    path = make_sequence(num_events=12_345, duration_us=400_000, depth_gt=True)
    result = _info("--sequence", str(path), "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    for key in ("duration_s", "cameras", "has_pose_gt", "has_depth_gt", "pose_gt_rate_hz"):
        assert key in info
    event, frame = rig
    ev = info["cameras"]["prophesee/left"]
    fr = info["cameras"]["ovc/left"]
    assert ev["num_events"] == 12_345 and "num_frames" not in ev
    assert fr["num_frames"] == 10 and "num_events" not in fr
    assert ev["resolution"] == list(event.resolution) and fr["resolution"] == list(frame.resolution)
    np.testing.assert_allclose(fr["intrinsics"], frame.intrinsics)
    np.testing.assert_allclose(fr["distortion"], frame.distortion)
    np.testing.assert_allclose(fr["T_to_prophesee_left"], frame.T_pl_cam)
    np.testing.assert_allclose(ev["T_to_prophesee_left"], np.eye(4))
    with h5py.File(path, "r") as f:
        t = f["prophesee/left/t"][()]
        ts = f["ovc/ts"][()]
    assert info["duration_s"] == pytest.approx((max(t[-1], ts[-1]) - min(t[0], ts[0])) / 1e6)
    assert info["has_pose_gt"] is True and info["has_depth_gt"] is True
    assert info["pose_gt_rate_hz"] == pytest.approx(10.0)
    assert info["attributes"]["raw_bag_name"] == "seq.bag"


def test_info_by_m3ed_name_and_text_output(make_sequence, tmp_path):
    make_sequence(name="falcon_indoor_flight_1", root=tmp_path / "root")
    result = _info("-s", "m3ed/falcon_indoor_flight_1", "--data-root", str(tmp_path / "root"))
    assert result.exit_code == 0, result.output
    assert "prophesee/left" in result.stdout and "20,000 events" in result.stdout
    assert "poses at 10.0 Hz" in result.stdout


def test_info_without_gt(make_sequence):
    result = _info("-s", str(make_sequence(pose_gt=False)), "--json")
    assert result.exit_code == 0
    info = json.loads(result.stdout)
    assert info["has_pose_gt"] is False and info["pose_gt_rate_hz"] is None


def test_info_with_empty_event_array(make_sequence):
    result = _info("-s", str(make_sequence(num_events=0)), "--json")
    assert result.exit_code == 0
    assert json.loads(result.stdout)["cameras"]["prophesee/left"]["num_events"] == 0


def _replace(f, name, data):
    del f[name]
    f.create_dataset(name, data=data)


def _corrupt_first_chunk(path, dataset):
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * min(info.size, 64))


BAD_EDITS = {
    "missing dataset": (
        lambda f: f.__delitem__("prophesee/left/ms_map_idx"),
        "missing dataset 'ms_map_idx'",
    ),
    "missing group": (lambda f: f.__delitem__("ovc/left/calib"), "missing group 'calib'"),
    "no cameras": (
        lambda f: (f.__delitem__("prophesee"), f.__delitem__("ovc")),
        "no /prophesee/left group",
    ),
    "no event camera": (lambda f: f.__delitem__("prophesee"), "no /prophesee/left group"),
    "corrupt ms_map entry": (
        lambda f: f["prophesee/left/ms_map_idx"].__setitem__(slice(100, 101), 3),
        "ms_map_idx: entry 100 decreases",
    ),
    "ms_map entry past the end": (
        lambda f: f["prophesee/left/ms_map_idx"].__setitem__(slice(100, 101), 2**63),
        "ms_map_idx: entry 100 points past",
    ),
    "camera_model is a group": (
        lambda f: (
            f["ovc/left/calib"].__delitem__("camera_model"),
            f["ovc/left/calib"].create_group("camera_model"),
        ),
        "calib/camera_model: expected a dataset, found a group",
    ),
    "imu is a dataset": (
        lambda f: (f.__delitem__("ovc/imu"), f.create_dataset("ovc/imu", data=[1.0])),
        "ovc/imu: expected a group",
    ),
    "nan distortion": (
        lambda f: f["ovc/left/calib/distortion_coeffs"].__setitem__(slice(0, 1), np.nan),
        "distortion_coeffs: non-finite",
    ),
    "huge resolution": (
        lambda f: f["ovc/left/calib/resolution"].__setitem__(slice(0, 1), 2**40),
        "resolution .* outside",
    ),
    "wrong dtype": (
        lambda f: _replace(f, "prophesee/left/t", f["prophesee/left/t"][()].astype(np.float64)),
        "prophesee/left/t: unexpected dtype float64",
    ),
    "wrong shape": (
        lambda f: _replace(f, "prophesee/left/x", np.zeros((5, 2), np.uint16)),
        r"prophesee/left/x: shape \(5, 2\), expected \(N\)",
    ),
    "frame stamps decrease": (
        lambda f: f["ovc/ts"].__setitem__(slice(3, 4), 0),
        "seq_data.h5:/ovc/ts: timestamps decrease",
    ),
    "event stamps decrease": (
        lambda f: f["prophesee/left/t"].__setitem__(slice(5000, 15000), 0),
        "ms_map_idx: entry .* does not match",
    ),
    "frame count": (lambda f: _replace(f, "ovc/ts", f["ovc/ts"][:-2]), "8 stamps for 10 frames"),
}


@pytest.mark.parametrize("case", sorted(BAD_EDITS))
def test_bad_input_gives_one_line_and_exit_2(make_sequence, edit_h5, case):
    edit, message = BAD_EDITS[case]
    path = make_sequence()
    edit_h5(path, edit)
    result = _info("-s", str(path))
    assert result.exit_code == 2, result.output
    _assert_one_line(result, message)


def _assert_one_line(result, message):
    import re

    err = result.stderr.strip()
    assert "\n" not in err, err
    assert err.startswith("error: ")
    assert re.search(message, err), err
    assert "Traceback" not in result.output


def test_one_event_file(make_sequence):
    path = make_sequence(num_events=1)
    result = _info("-s", str(path), "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["cameras"]["prophesee/left"]["num_events"] == 1


def test_reflected_gt_pose(make_sequence, edit_h5):
    path = make_sequence()
    edit_h5(path.parent / "seq_pose_gt.h5", lambda f: f["Cn_T_C0"].__setitem__((3, 0, 0), -1.0))
    result = _info("-s", str(path))
    assert result.exit_code == 2
    _assert_one_line(result, r"Cn_T_C0: not a rigid transform \(pose 3\)")


def test_directory_named_like_a_data_file(tmp_path):
    (tmp_path / "x_data.h5").mkdir()
    result = _info("-s", str(tmp_path / "x_data.h5"))
    assert result.exit_code == 2
    _assert_one_line(result, "is a directory")


def test_missing_file(tmp_path):
    result = _info("-s", str(tmp_path / "x_data.h5"))
    assert result.exit_code == 2
    _assert_one_line(result, "not found")


def test_truncated_file(make_sequence):
    path = make_sequence()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    result = _info("-s", str(path))
    assert result.exit_code == 2
    _assert_one_line(result, "x_data.h5|seq_data.h5")


def test_garbage_file(tmp_path):
    path = tmp_path / "g_data.h5"
    path.write_bytes(b"not hdf5 at all" * 100)
    result = _info("-s", str(path))
    assert result.exit_code == 2
    _assert_one_line(result, "g_data.h5: not a readable HDF5 file")


def test_corrupt_chunk(make_sequence):
    path = make_sequence()
    _corrupt_first_chunk(path, "prophesee/left/t")
    result = _info("-s", str(path))
    assert result.exit_code == 2
    _assert_one_line(result, "seq_data.h5:/prophesee/left/t: cannot read data")


def test_corrupt_gt_file(make_sequence):
    path = make_sequence()
    (path.parent / "seq_pose_gt.h5").write_bytes(b"broken")
    result = _info("-s", str(path))
    assert result.exit_code == 2
    _assert_one_line(result, "seq_pose_gt.h5: not a readable HDF5 file")


def test_debug_shows_traceback(tmp_path):
    result = runner.invoke(app, ["--debug", "info", "-s", str(tmp_path / "x_data.h5")])
    assert result.exit_code == 2
    assert "Traceback" in result.output


def test_help_documents_exit_codes():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0 and "Exit codes" in result.stdout


def test_run_summary_without_sequence_time_and_with_failures_past_the_listed_ones(tmp_path):
    """One step at t0 processes no sequence time (no real-time factor); the failure summary
    counts from ``failures_by_kind``, not from the (bounded) list."""
    from evvo.cli.run import format_run

    result = {
        "processed_s": 0.0,
        "sequence": "m3ed/x",
        "tracks": "klt",
        "disparity": "classical",
        "num_poses": 1,
        "num_keyframes": 1,
        "num_landmarks": 0,
        "timings_s": {"frontend": 0.1, "total": 0.2},
        "realtime_factor": None,
        "peak_rss_mb": 100.0,
        "num_failures": 1003,
        "failures_by_kind": {"pnp": 1003},
        "failures": [{"t_s": 0.0, "kind": "pnp", "detail": "3 inliers"}],
        "outputs": {"trajectory": "trajectory.tum"},
    }
    text = format_run(result, tmp_path)
    assert "no sequence time processed" in text and "struggled: 1003 pnp" in text
    assert "(trajectory.tum, run.json)" in text


def test_a_reader_that_closes_the_pipe_ends_the_command_quietly():
    """`evvo ... | head`: the reader goes away before the output ends; the command stops with
    141 (as for SIGPIPE) and no 'internal error' line."""
    import subprocess
    import sys

    script = (
        "import typer\n"
        "from evvo.cli.base import handle_errors\n"
        "app = typer.Typer()\n"
        "@app.command()\n"
        "@handle_errors\n"
        "def speak():\n"
        "    while True:\n"
        "        typer.echo('x' * 1000)\n"
        "app()\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.readline()
    proc.stdout.close()  # as head does after its lines
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 141, err
    assert b"internal error" not in err and b"Traceback" not in err, err
