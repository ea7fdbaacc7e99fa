"""Output sinks: keyframes.tum written as keyframes leave the window, landmarks.ply."""

import numpy as np
import pytest

from evvo.backend.geometry import se3_exp
from evvo.backend.odometry import StepPose
from evvo.errors import OutputError
from evvo.outputs import KeyframeSink
from evvo.tools.evaluate.trajectory import read_tum


def test_keyframes_made_while_the_first_map_waited_get_their_localised_pose(tmp_path):
    sink = KeyframeSink(tmp_path / "keyframes.tum")
    identity = np.eye(4)
    times = {0: 0, 1: 40_000, 2: 80_000}
    sink.update({0: 0}, {0: identity})
    sink.update({0: 0, 1: 40_000}, {0: identity, 1: identity})  # waiting: at the prediction
    localised = se3_exp(np.array([0.0, 0.01, 0.0, 0.03, 0.0, 0.05]))
    optimised = se3_exp(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.1]))
    sink.localised(
        [
            StepPose(40_000, localised, "pnp", 10, 10, True),
            StepPose(50_000, optimised, "pnp", 10, 10, False),  # not a keyframe: ignored
        ]
    )
    sink.update(times, {0: identity, 1: identity, 2: optimised})
    sink.update(times, {2: optimised})  # 0 and 1 leave the window: written
    sink.close()
    written = read_tum(tmp_path / "keyframes.tum")
    assert np.allclose(written.t_s, [0.0, 0.04, 0.08])
    assert np.allclose(written.T_world_cam[0], identity)
    assert np.allclose(written.T_world_cam[1], localised, atol=1e-6)  # not the window's
    assert np.allclose(written.T_world_cam[2], optimised, atol=1e-6)  # the window's


def test_rejected_landmarks_are_not_written_as_final(tmp_path):
    """A landmark that leaves the window as an outlier (or behind a camera) is dropped; one
    the window marginalises, and those live at the end, are written."""
    from evvo.outputs import LandmarkSink, read_ply_points

    sink = LandmarkSink(tmp_path / "landmarks.ply")
    sink.update({1: np.array([1.0, 0, 5]), 2: np.array([2.0, 0, 5]), 3: np.array([3.0, 0, 5])})
    sink.update({3: np.array([3.5, 0, 5])}, rejected={2})  # 1 marginalised, 2 an outlier
    sink.close()
    points = read_ply_points(tmp_path / "landmarks.ply")
    np.testing.assert_allclose(points, [[1.0, 0, 5], [3.5, 0, 5]])
    assert sink.count == 2


def test_landmarks_carry_their_birth_and_old_files_still_read(tmp_path):
    """Each written landmark keeps the keyframe time, camera and pixel it was born with; a
    PLY with x y z only (an older evvo's) reads with NaN births."""
    from evvo.outputs import LandmarkSink, read_ply_landmarks, read_ply_points

    sink = LandmarkSink(tmp_path / "landmarks.ply", cameras=["prophesee/left", "ovc/left"])
    births = {1: (1_000_000, "ovc/left", 10.5, 20.25), 2: (1_500_000, "prophesee/left", 3.0, 4.0)}
    sink.update({1: np.array([1.0, 0, 5]), 2: np.array([2.0, 0, 5])}, births=births)
    sink.update({2: np.array([2.5, 0, 5])})  # 1 final
    sink.close()
    rows, cameras = read_ply_landmarks(tmp_path / "landmarks.ply")
    assert cameras == ["prophesee/left", "ovc/left"]
    np.testing.assert_allclose(rows["t_s"], [1.0, 1.5])
    assert rows["camera"].tolist() == [1, 0]
    np.testing.assert_allclose(np.column_stack([rows["u"], rows["v"]]), [[10.5, 20.25], [3, 4]])
    np.testing.assert_allclose(
        read_ply_points(tmp_path / "landmarks.ply"), [[1, 0, 5], [2.5, 0, 5]]
    )
    old = tmp_path / "old.ply"
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    old.write_bytes(header.encode() + np.array([[1, 2, 3]], "<f4").tobytes())
    rows, cameras = read_ply_landmarks(old)
    assert cameras == [] and np.isnan(rows["t_s"]).all()
    np.testing.assert_allclose(read_ply_points(old), [[1, 2, 3]])
    old.write_bytes(b"not a ply")
    with pytest.raises(OutputError, match="not a landmarks PLY"):
        read_ply_landmarks(old)


def test_run_info_reader_checks_the_keys_readers_use(tmp_path):
    import json

    import pytest

    from evvo.errors import OutputError
    from evvo.outputs import read_run_info

    with pytest.raises(OutputError, match="run folder not found"):
        read_run_info(tmp_path / "none")
    with pytest.raises(OutputError, match="run.json: not found"):
        read_run_info(tmp_path)
    path = tmp_path / "run.json"
    for text, message in (
        ("{", "not valid JSON"),
        ("[1]", "no JSON object"),
        ("{}", "missing key 'sequence'"),
        ('{"sequence": 3}', "'sequence' must be a string"),
        ('{"sequence": "s", "realtime_factor": true}', "'realtime_factor' must be a number"),
        ('{"sequence": "s", "data_root": 1}', "'data_root' must be a string"),
        ('{"sequence": "s", "status": 0}', "'status' must be a string"),
    ):
        path.write_text(text)
        with pytest.raises(OutputError, match=message):
            read_run_info(tmp_path)
    path.write_text(json.dumps({"status": "ok", "realtime_factor": 2}))
    assert read_run_info(tmp_path, need_sequence=False)["realtime_factor"] == 2
    path.write_text(json.dumps({"sequence": "m3ed/x", "data_root": None, "realtime_factor": 1.5}))
    assert read_run_info(tmp_path)["sequence"] == "m3ed/x"
