import hashlib
import json

import h5py
import numpy as np
from typer.testing import CliRunner

from evvo.cli import app
from evvo.tools.simulate.batch import _finished
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import SIMULATOR_VERSION
from evvo.tools.simulate.scene import NEAR_DEPTH_M, random_scene
from evvo.tools.train.disparity import DisparityDataConfig


def _centre(quad) -> np.ndarray:
    return quad.origin + (quad.edge_a + quad.edge_b) / 2


def test_near_objects_come_after_the_usual_scene_and_lie_near():
    usual = random_scene(np.random.default_rng(5), 5)
    near = random_scene(np.random.default_rng(5), 5, near_objects=3)
    assert len(near.quads) == len(usual.quads) + 5 + 1 + 5  # box, plane, box
    for a, b in zip(usual.quads, near.quads, strict=False):
        np.testing.assert_array_equal(a.origin, b.origin)
    z = np.array([_centre(q)[2] for q in near.quads[len(usual.quads) :]])
    assert NEAR_DEPTH_M[0] - 0.2 <= z.min() and z.max() <= NEAR_DEPTH_M[1] + 0.2


def test_cache_key_of_a_scene_without_near_objects_is_unchanged():
    cfg = build_config("tiny", name="c", seed=0)
    earlier = json.loads(cfg.model_dump_json())
    del earlier["near_objects"]
    assert json.loads(cfg.identity_json()) == earlier
    # the key the simulator gave this config before near_objects existed (2026-12-21)
    key = hashlib.sha256((SIMULATOR_VERSION + cfg.identity_json()).encode()).hexdigest()[:12]
    assert key == "099e6f798216"
    near = build_config("tiny", name="c", seed=0, near_objects=2)
    assert json.loads(near.identity_json())["near_objects"] == 2


def test_a_sequence_simulated_before_near_objects_is_reused_by_the_batch(tmp_path):
    cfg = build_config("tiny", name="old", seed=1)
    saved = json.loads(cfg.model_dump_json())
    del saved["near_objects"]
    (tmp_path / "old").mkdir()
    record = {"config": saved, "simulator_version": SIMULATOR_VERSION, "num_events": 7}
    (tmp_path / "old" / "old_simulation.json").write_text(json.dumps(record))
    for part in ("data", "pose_gt", "depth_gt", "tracks_gt"):  # the files it describes
        (tmp_path / "old" / f"old_{part}.h5").touch()
    assert _finished(cfg, tmp_path)["reused"] is True
    assert _finished(build_config("tiny", name="old", seed=1, near_objects=1), tmp_path) is None


def test_cli_near_objects_put_large_disparities_in_the_depth(tmp_path):
    runner = CliRunner()
    base = ["simulate", "--preset", "tiny", "--duration", "0.1", "--seed", "4", "--json"]
    min_depth = {}
    for n in (0, 2):
        out = tmp_path / f"near{n}"
        result = runner.invoke(app, [*base, "--out", str(out), "--near-objects", str(n)])
        assert result.exit_code == 0, result.output
        record = json.loads((out / "tiny" / "tiny_simulation.json").read_text())
        assert record["config"]["near_objects"] == n
        with h5py.File(out / "tiny" / "tiny_depth_gt.h5") as h5:
            depth = h5["depth/prophesee/left"][0]
        min_depth[n] = float(depth[np.isfinite(depth) & (depth > 0)].min())
    assert min_depth[2] < NEAR_DEPTH_M[1] < min_depth[0]
    bad = runner.invoke(app, [*base, "--out", str(tmp_path / "bad"), "--near-objects", "9"])
    assert bad.exit_code == 2 and "near_objects" in bad.stderr


def test_training_data_simulates_the_near_objects(tmp_path):
    data = DisparityDataConfig(
        preset="tiny", seeds=[3], speeds=[1.0], duration_s=0.1, near_objects=1, cache_dir=tmp_path
    )
    (path,) = data.simulated("disp")
    record = json.loads(
        path.with_name(path.name.replace("_data.h5", "_simulation.json")).read_text()
    )
    assert record["config"]["near_objects"] == 1


def test_simulate_batch_passes_the_near_objects_on(tmp_path):
    args = ["simulate-batch", "--preset", "tiny", "--duration", "0.1", "--count", "1"]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path), "--near-objects", "1"])
    assert result.exit_code == 0, result.output
    record = json.loads((tmp_path / "tiny_s0" / "tiny_s0_simulation.json").read_text())
    assert record["config"]["near_objects"] == 1
