import pytest

from evvo.errors import SequenceError
from evvo.sequence.naming import resolve_sequence


def test_m3ed_name_under_data_root(make_sequence, tmp_path):
    data = make_sequence(name="car_urban_day_horse", root=tmp_path / "root")
    paths = resolve_sequence("m3ed/car_urban_day_horse", tmp_path / "root")
    assert paths.data == data
    assert paths.pose_gt.name == "car_urban_day_horse_pose_gt.h5"
    assert paths.depth_gt.name == "car_urban_day_horse_depth_gt.h5"
    assert paths.tracks_gt.name == "car_urban_day_horse_tracks_gt.h5"


def test_m3ed_name_from_environment(make_sequence, tmp_path, monkeypatch):
    data = make_sequence(name="a", root=tmp_path / "env_root")
    monkeypatch.setenv("EVVO_DATA_ROOT", str(tmp_path / "env_root"))
    assert resolve_sequence("m3ed/a").data == data


def test_m3ed_name_defaults_to_data_folder(make_sequence, tmp_path, monkeypatch):
    make_sequence(name="b", root=tmp_path / "data")
    monkeypatch.delenv("EVVO_DATA_ROOT", raising=False)
    monkeypatch.chdir(tmp_path)
    assert resolve_sequence("m3ed/b").data.resolve() == (tmp_path / "data/b/b_data.h5").resolve()


def test_path_and_folder(make_sequence):
    data = make_sequence(name="c")
    assert resolve_sequence(str(data)).name == "c"
    assert resolve_sequence(str(data.parent)).data.name == "c_data.h5"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("m3ed/", "expected m3ed/<name>"),
        ("m3ed/nope", "not found"),
        ("some/file.txt", "expected m3ed/<name> or a path"),
        ("missing_data.h5", "not found"),
    ],
)
def test_bad_names(spec, message, tmp_path):
    with pytest.raises(SequenceError, match=message):
        resolve_sequence(spec, tmp_path)
