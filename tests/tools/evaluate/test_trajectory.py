import pytest

from evvo.tools.evaluate.trajectory import TrajectoryError, read_tum

GOOD = "# comment\n0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 1\n", r":2: expected 8 fields .* got 7"),
        ("0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1 9\n", r":2: expected 8 fields .* got 9"),
        ("0.2 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n", r":2: unsorted timestamp"),
        ("0.1 0 0 0 0 0 0 1\n#\n0.1 1 0 0 0 0 0 1\n", r":3: duplicate timestamp .* line 1"),
        ("0.0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n", r":2: non-finite value"),
        ("0.0 0 0 0 0 0 0 1\n0.1 x 0 0 0 0 0 1\n", r":2: not a number"),
        ("0.0 0 0 0 0 0 0 0\n", r":1: zero quaternion"),
        ("# only a comment\n", r": no poses"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=message) as info:
        read_tum(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match="file not found"):
        read_tum(tmp_path / "none.tum")


def test_good_file(tmp_path):
    path = tmp_path / "ok.tum"
    path.write_text(GOOD)
    traj = read_tum(path)
    assert len(traj) == 2 and traj.path_length_m == pytest.approx(1.0)
