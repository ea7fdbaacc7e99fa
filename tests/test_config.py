from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from evvo.cli import app
from evvo.config import EvvoConfig, TrackMode, config_to_dict, load_config, save_config
from evvo.errors import ConfigError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def test_default_yaml_mirrors_model_defaults():
    assert yaml.safe_load((CONFIGS / "default.yaml").read_text()) == config_to_dict(EvvoConfig())
    assert load_config(CONFIGS / "default.yaml") == EvvoConfig()


def test_every_preset_in_configs_loads():
    for path in CONFIGS.glob("*.yaml"):
        if not path.name.startswith("train_"):  # training configs: tests/tools/train
            load_config(path)


def test_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("tracker:\n  mode: klt\nfeatures:\n  max_features: 100\n")
    cfg = load_config(path, ["features.max_features=200", "data.t0_s=1.5", "data.t1_s=3"])
    assert cfg.tracker.mode is TrackMode.klt
    assert cfg.features.max_features == 200
    assert cfg.data.t0_s == 1.5 and cfg.data.t1_s == 3.0


def test_exponent_floats_are_numbers_in_files_and_overrides(tmp_path):
    # YAML 1.1 (PyYAML's default) reads 1e9 as a string, and the strict model refused it
    path = tmp_path / "c.yaml"
    path.write_text("disparity:\n  first_frame_max_rel_sigma: 2.5E-1\n")
    assert load_config(path).disparity.first_frame_max_rel_sigma == 0.25
    cfg = load_config(overrides=["disparity.first_frame_max_rel_sigma=1e9", "data.t0_s=1.5e0"])
    assert cfg.disparity.first_frame_max_rel_sigma == 1e9 and cfg.data.t0_s == 1.5
    with pytest.raises(ConfigError, match="features.max_features"):
        load_config(overrides=["features.max_features=1e2"])  # an integer key stays an integer
    assert load_config(overrides=["tracker.mode=klt"]).tracker.mode is TrackMode.klt


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("tracker.mod=klt", "config key 'tracker.mod': unknown key"),
        ("nope.key=1", "config key 'nope': unknown key"),
        ("features.max_features=many", "config key 'features.max_features': .*integer"),
        ("data.window_us=-5", "config key 'data.window_us': .*greater than 0"),
        ("tracker.mode=fast", "config key 'tracker.mode'"),
        ("backend.keyframe_min_tracked_fraction=1.5", "keyframe_min_tracked_fraction"),
        ("data.t0_s=5", None),
        ("tracker", "expected section.key=value"),
        ("tracker.mode.x=1", "config key 'tracker.mode'"),
        ("disparity.near_check_search_px=30", "near_check_search_px must reach"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    if message is None:
        assert load_config(overrides=[override]).data.t0_s == 5
        return
    with pytest.raises(ConfigError, match=message) as info:
        load_config(overrides=[override])
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("data:\n  window_us: '10000'\n", "data.window_us"),
        ("data:\n  window_us: 1.0\n", "data.window_us"),
        ("data:\n  fast_io: 'yes'\n", "data.fast_io"),
        ("data:\n  t0_s: true\n", "data.t0_s"),
    ],
)
def test_wrong_types_are_not_coerced(tmp_path, text, key):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=key):
        load_config(path)


def test_integers_are_accepted_for_floats():
    assert load_config(overrides=["data.t0_s=2"]).data.t0_s == 2.0


def test_non_utf8_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="not a UTF-8 text file"):
        load_config(path)


def test_cross_field_check():
    with pytest.raises(ConfigError, match="t1_s .* must be greater than t0_s"):
        load_config(overrides=["data.t0_s=5", "data.t1_s=2"])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("tracker: [1, 2", "invalid YAML at line"),
        ("- a\n- b\n", "must hold a mapping"),
        ("tracker:\n  patch_size_px: 2\n", "tracker.patch_size_px"),
        ("tracker:\n  patch_size_px: 15\n", "tracker.patch_size_px.*31"),
        ("data:\n  rectify_alpha: -1\n", "data.rectify_alpha"),
    ],
)
def test_bad_files(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.yaml")


def test_empty_file_gives_defaults(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    assert load_config(path) == EvvoConfig()


def test_saved_config_round_trips(tmp_path):
    cfg = load_config(overrides=["tracker.mode=events", "tracker.checkpoint=/w/x.pt"])
    path = save_config(cfg, tmp_path / "out" / "config.yaml")
    assert load_config(path) == cfg


def test_cli_prints_resolved_config_and_rejects_bad_keys():
    runner = CliRunner()
    ok = runner.invoke(app, ["config", "--set", "features.max_features=7"])
    assert ok.exit_code == 0
    assert yaml.safe_load(ok.stdout)["features"]["max_features"] == 7
    bad = runner.invoke(app, ["config", "--set", "features.max_featurs=7"])
    assert bad.exit_code == 2
    assert "features.max_featurs" in bad.stderr and "Traceback" not in bad.output


def test_a_window_shorter_than_the_keyframe_gap_is_refused():
    with pytest.raises(ConfigError, match="lag_s .* must be longer than keyframe_max_interval_s"):
        load_config(None, ["backend.lag_s=0.4"])
    assert load_config(None, ["backend.lag_s=0.4", "backend.keyframe_max_interval_s=0.3"])
