import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.sequence.m3ed import Sequence
from evvo.sequence.rectify import rectify_pair
from evvo.sequence.tracks_gt import TracksGroundTruth
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.esim import log_intensity
from evvo.tools.simulate.run import _Simulation, cached_sequence


def test_simulated_file_passes_the_reader(tiny_noisy):
    _, result, root = tiny_noisy
    out = CliRunner().invoke(
        app, ["info", "-s", "m3ed/tiny_noisy", "--data-root", str(root), "--json"]
    )
    assert out.exit_code == 0, out.output
    info = json.loads(out.stdout)
    ev, fr = info["cameras"]["prophesee/left"], info["cameras"]["ovc/left"]
    assert ev["num_events"] == result.num_events > 1000
    assert fr["num_frames"] == result.num_frames == 11
    assert ev["resolution"] == [128, 96] and fr["resolution"] == [128, 104]
    np.testing.assert_allclose(np.array(fr["T_to_prophesee_left"])[:3, 3], [0.0015, -0.07, 0.001])
    assert info["duration_s"] == pytest.approx(0.4, abs=1e-3)
    assert info["has_pose_gt"] and info["has_depth_gt"] and info["has_tracks_gt"]
    assert info["pose_gt_rate_hz"] == pytest.approx(10.0)
    with Sequence.open(result.data_path) as seq:
        frame = seq.frames().at(200_000)
        assert frame.image.std() > 5, "frames must show texture"
        assert seq.rectification().axis.name == "v"


def test_events_agree_with_the_model(tiny_clean):
    """Sum of signed events x C equals the log-intensity change within one C (ideal sensor)."""
    cfg, result, _ = tiny_clean
    sim = _Simulation(cfg)
    c = float(sim.sensor.threshold_on.mean())
    L0 = log_intensity(sim.event_renderer.render(sim.pose(sim.event_calib, 0.0)))
    L1 = log_intensity(sim.event_renderer.render(sim.pose(sim.event_calib, float(sim.duration_us))))
    with Sequence.open(result.data_path) as seq:
        w = seq.events().read(0, sim.duration_us + 1)
    signed = np.zeros(L0.shape)
    np.add.at(signed, (w.y, w.x), np.where(w.p == 1, 1.0, -1.0))
    err = np.abs(signed * c - (L1 - L0))
    assert err.max() < c * 1.001
    assert np.abs(signed).max() >= 3, "the motion must produce several events per pixel"


def test_events_between_intermediate_times(tiny_clean):
    """Between any two times the reference level of a pixel is within one C of L at both ends,
    so the signed event count matches the log change within 2 C."""
    cfg, result, _ = tiny_clean
    sim = _Simulation(cfg)
    c = float(sim.sensor.threshold_on.mean())
    for t_a, t_b in ((123_457, 287_653), (50_000, 350_000)):
        L_a = log_intensity(sim.event_renderer.render(sim.pose(sim.event_calib, t_a)))
        L_b = log_intensity(sim.event_renderer.render(sim.pose(sim.event_calib, t_b)))
        with Sequence.open(result.data_path) as seq:
            w = seq.events().read(t_a, t_b)
        signed = np.zeros(L_a.shape)
        np.add.at(signed, (w.y, w.x), np.where(w.p == 1, 1.0, -1.0))
        err = np.abs(signed * c - (L_b - L_a)) / c
        assert err.max() < 2.05
        assert np.mean(err > 1) < 0.05


def test_static_scene_fires_no_events_with_a_real_sensor():
    """The initial reference of a non-ideal sensor (OFF != ON, mismatch) never fires by itself."""
    from evvo.tools.simulate.config import EventSensorSpec
    from evvo.tools.simulate.esim import EventGenerator, draw_sensor

    spec = EventSensorSpec(
        off_ratio=(1.4, 1.4),
        leak_hz=(0, 0),
        shot_hz=(0, 0),
        hot_pixel_fraction=(0, 0),
        lowpass_hz=(300, 300),
    )
    sensor = draw_sensor(np.random.default_rng(0), spec, (40, 50), clean=False)
    image = np.random.default_rng(1).uniform(0.05, 0.95, (40, 50)).astype(np.float32)
    gen = EventGenerator(sensor, image, 0.0, seed=3)
    for k in range(1, 5):
        x, _, _, _ = gen.step(image, k * 1000.0)
        assert len(x) == 0


def test_depth_and_geometry_agree_with_the_renderer(tiny_clean):
    """A depth pixel back-projected at one GT pose and projected at another lands on the same
    surface point as the renderer's ray through that pixel."""
    cfg, result, _ = tiny_clean
    sim = _Simulation(cfg)
    with Sequence.open(result.data_path) as seq:
        calib = seq.calibration("prophesee/left")
        gt = seq.pose_gt
        depth = seq.depth_gt
        z = depth[0]
        T_a, T_b = gt.T_world_cam[0], gt.T_world_cam[-1]
    v, u = np.mgrid[2 : calib.height - 2 : 5, 2 : calib.width - 2 : 5]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    zz = z[v.ravel(), u.ravel()].astype(float)
    ok = np.isfinite(zz)
    xy = calib.unproject(uv[ok])
    p_world = (np.column_stack([xy, np.ones(len(xy))]) * zz[ok, None]) @ T_a[:3, :3].T + T_a[:3, 3]
    T_b_inv = np.linalg.inv(T_b)
    p_b = p_world @ T_b_inv[:3, :3].T + T_b_inv[:3, 3]
    uv_b = calib.project(p_b)
    inside = (
        (uv_b[:, 0] > 0)
        & (uv_b[:, 0] < calib.width - 1)
        & (uv_b[:, 1] > 0)
        & (uv_b[:, 1] < calib.height - 1)
    )
    xy_b = calib.unproject(uv_b[inside])
    hits = sim.event_renderer.intersect(
        T_b, np.column_stack([xy_b, np.ones(len(xy_b))]).astype(np.float32)
    )
    p_hit = (np.column_stack([xy_b, np.ones(len(xy_b))]) * hits.z_m[:, None]) @ T_b[:3, :3].T + T_b[
        :3, 3
    ]
    dist = np.linalg.norm(p_hit - p_world[inside], axis=1)
    same = dist < 2e-3 * zz[ok][inside]
    assert inside.sum() > 100
    assert same.mean() > 0.85, "apart from occlusions, the renderer sees the same point"


def test_gt_tracks_agree_with_projection_and_depth(tiny_clean):
    _, result, _ = tiny_clean
    with Sequence.open(result.data_path) as seq:
        ev_cal, fr_cal = seq.calibration("prophesee/left"), seq.calibration("ovc/left")
        gt = seq.pose_gt
        rect = rectify_pair(ev_cal, fr_cal)
        tracks = TracksGroundTruth(seq.paths.tracks_gt)
    assert len(tracks) == result.num_tracks > 10
    assert tracks.disparity_axis == "v"
    checked = 0
    for k in range(len(tracks)):
        tr = tracks.track(k)
        assert tr.t_end_us > tr.t_start_us and tr.t_us[0] == tr.t_start_us
        assert np.all(np.diff(tr.t_us) > 0)
        assert tr.visible["prophesee/left"][0] and tr.visible["ovc/left"][0]
        alive = tr.t_us < tr.t_end_us
        assert tr.visible["prophesee/left"][alive].all()
        for j in np.flatnonzero(np.isin(tr.t_us, gt.t_us) & tr.visible["prophesee/left"]):
            T = gt.T_world_cam[np.searchsorted(gt.t_us, tr.t_us[j])]
            T_inv = np.linalg.inv(T)
            p_cam = T_inv[:3, :3] @ tracks.p_world[k] + T_inv[:3, 3]
            np.testing.assert_allclose(
                ev_cal.project(p_cam)[0], tr.uv["prophesee/left"][j], atol=1e-3
            )
            T_f = np.linalg.inv(fr_cal.T_pl_cam) @ T_inv
            p_f = T_f[:3, :3] @ tracks.p_world[k] + T_f[:3, 3]
            np.testing.assert_allclose(fr_cal.project(p_f)[0], tr.uv["ovc/left"][j], atol=1e-3)
            z_rect = (rect.event.R_rect_cam @ p_cam)[2]
            assert tr.disparity_px[j] == pytest.approx(rect.depth_to_disparity(z_rect), rel=1e-3)
            checked += 1
    assert checked > 20


def test_disparity_agrees_with_the_gt_depth_maps(tiny_clean):
    """Rectified GT disparity of the tracks equals f * b / Z with Z read from _depth_gt.h5."""
    _, result, _ = tiny_clean
    with Sequence.open(result.data_path) as seq:
        calib = seq.calibration("prophesee/left")
        rect = seq.rectification()
        depth = seq.depth_gt
        tracks = TracksGroundTruth(seq.paths.tracks_gt)
        maps = {int(t): depth[i] for i, t in enumerate(depth.t_us)}
    ratios = []
    for k in range(len(tracks)):
        tr = tracks.track(k)
        for j in np.flatnonzero(np.isin(tr.t_us, list(maps)) & tr.visible["prophesee/left"]):
            u, v = np.round(tr.uv["prophesee/left"][j]).astype(int)
            z = float(maps[int(tr.t_us[j])][v, u])
            xy = calib.unproject(tr.uv["prophesee/left"][j : j + 1])[0]
            z_rect = (rect.event.R_rect_cam @ np.array([xy[0] * z, xy[1] * z, z]))[2]
            ratios.append(tr.disparity_px[j] / rect.depth_to_disparity(z_rect))
    ratios = np.array(ratios)
    assert len(ratios) > 20
    # the depth map is sampled at the nearest pixel centre: agreement within 1 % on surfaces
    assert np.median(np.abs(ratios - 1)) < 0.01 and np.mean(np.abs(ratios - 1) < 0.03) > 0.9


def test_rates_must_fit_the_microsecond_grid():
    from evvo.errors import ConfigError

    with pytest.raises(ConfigError, match="integer number of us"):
        build_config("tiny", pose_rate_hz=30)
    with pytest.raises(ConfigError, match="multiple of"):
        build_config("tiny", track_rate_hz=40)
    assert build_config("tiny", pose_rate_hz=100).pose_rate_hz == 100


def test_same_seed_same_contents(tmp_path):
    cfg = build_config("tiny", name="a", seed=5, duration_s=0.2)
    from evvo.tools.simulate.run import simulate

    simulate(cfg, tmp_path / "1")
    simulate(cfg, tmp_path / "2")
    for suffix in ("data", "pose_gt", "depth_gt", "tracks_gt"):
        with (
            h5py.File(tmp_path / f"1/a/a_{suffix}.h5") as f1,
            h5py.File(tmp_path / f"2/a/a_{suffix}.h5") as f2,
        ):
            names = []
            f1.visit(
                lambda n, names=names: names.append(n) if isinstance(f1[n], h5py.Dataset) else None
            )
            assert names
            for n in names:
                np.testing.assert_array_equal(f1[n][()], f2[n][()], err_msg=f"{suffix}:{n}")
    other = build_config("tiny", name="a", seed=6, duration_s=0.2)
    simulate(other, tmp_path / "3")
    with h5py.File(tmp_path / "1/a/a_data.h5") as f1, h5py.File(tmp_path / "3/a/a_data.h5") as f3:
        assert len(f1["prophesee/left/t"]) != len(f3["prophesee/left/t"])


def test_aligned_rig(tmp_path):
    from evvo.tools.simulate.run import simulate

    cfg = build_config("tiny", name="al", seed=1, duration_s=0.2, rig="aligned")
    result = simulate(cfg, tmp_path)
    with Sequence.open(result.data_path) as seq:
        ev, fr = seq.calibration("prophesee/left"), seq.calibration("ovc/left")
        np.testing.assert_array_equal(fr.T_pl_cam, np.eye(4))
        np.testing.assert_array_equal(fr.intrinsics, ev.intrinsics)
        assert fr.resolution == ev.resolution
    tracks = TracksGroundTruth(seq.paths.tracks_gt)
    assert tracks.attrs["rig"] == "aligned" and tracks.disparity_axis == ""
    tr = tracks.track(0)
    assert tr.disparity_px is None
    np.testing.assert_allclose(tr.uv["prophesee/left"], tr.uv["ovc/left"], atol=1e-4)


def test_speed_factor_makes_motion_faster(tmp_path):
    slow = _Simulation(build_config("tiny", speed=1.0))
    fast = _Simulation(build_config("tiny", speed=8.0))
    assert fast.flow_bound_px_per_s(100_000) > 4 * slow.flow_bound_px_per_s(100_000 * 8)


def test_cached_sequence_is_built_once(tmp_path):
    cfg = build_config("tiny", name="c", duration_s=0.1)
    first = cached_sequence(cfg, tmp_path)
    mtime = first.stat().st_mtime_ns
    assert cached_sequence(cfg, tmp_path) == first and first.stat().st_mtime_ns == mtime
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_simulate_and_errors(tmp_path):
    runner = CliRunner()
    ok = runner.invoke(
        app, ["simulate", "--out", str(tmp_path), "--preset", "tiny", "--duration", "0.1", "--json"]
    )
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["num_frames"] == 3
    bad = runner.invoke(app, ["simulate", "--out", str(tmp_path), "--preset", "huge"])
    assert bad.exit_code == 2 and "--preset 'huge'" in bad.stderr


def test_demo_runs_the_pipeline_and_prints_the_ate_table(tmp_path, monkeypatch):
    import evvo.tools.simulate.config as sim_config

    real = sim_config.preset
    monkeypatch.setattr(
        sim_config, "preset", lambda name: real("tiny").model_copy(update={"name": "demo"})
    )
    runner = CliRunner()
    args = ["demo", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["ate_trans_rmse_m"] < 0.5 * report["path_length_m"]  # tiny: classical is weak
    modes = [(r["tracks"], r["disparity"]) for r in report["runs"]]
    assert modes == [("gt", "gt"), ("klt", "gt"), ("klt", "classical")]
    for row in report["runs"]:
        assert (Path(row["run_dir"]) / "trajectory.tum").is_file()
        assert (Path(row["run_dir"]) / "eval" / "report.md").is_file()
    text = runner.invoke(app, args)
    assert text.exit_code == 0 and "| klt | classical |" in text.stdout


def test_right_cameras(tmp_path):
    from evvo.tools.simulate.run import simulate

    cfg = build_config("tiny", name="lr", seed=4, duration_s=0.12, right_cameras=True)
    simulate(cfg, tmp_path)
    out = CliRunner().invoke(app, ["info", "-s", str(tmp_path / "lr/lr_data.h5"), "--json"])
    info = json.loads(out.stdout)
    assert set(info["cameras"]) == {"prophesee/left", "prophesee/right", "ovc/left", "ovc/right"}
    assert info["cameras"]["prophesee/right"]["num_events"] > 0
    assert info["cameras"]["ovc/right"]["num_frames"] == info["cameras"]["ovc/left"]["num_frames"]
    with Sequence.open(tmp_path / "lr/lr_data.h5") as seq:
        np.testing.assert_allclose(
            seq.transform("prophesee/left", "prophesee/right")[:3, 3], [0.12, 0, 0]
        )
        T = seq.transform("ovc/left", "ovc/right")
        np.testing.assert_allclose(T[:3, 3], [0.12, 0, 0], atol=1e-12)
    with h5py.File(tmp_path / "lr/lr_data.h5") as f:
        assert "ovc/ts_map_prophesee_right_t" in f


def test_cli_simulate_takes_a_plain_name_and_an_output_folder_it_can_create(tmp_path):
    runner = CliRunner()
    base = ["simulate", "--preset", "tiny", "--duration", "0.05"]
    out = tmp_path / "root"
    for name in ("..", "a/b", "", ".", "/abs"):
        result = runner.invoke(app, [*base, "--out", str(out), "--name", name])
        assert result.exit_code == 2, (name, result.output)
        assert "--name" in result.stderr and "plain name" in result.stderr
        assert "internal error" not in result.stderr
    assert not out.exists() and not list(tmp_path.iterdir())  # nothing written anywhere
    from evvo.errors import ConfigError
    from evvo.tools.simulate.config import SimulationConfig

    with pytest.raises(ValueError, match="plain name"):  # the model too, not only the CLI
        SimulationConfig.model_validate({**build_config("tiny").model_dump(), "name": "x/.."})
    with pytest.raises(ConfigError, match="--name 'a/b'"):
        from evvo.tools.simulate.batch import batch_configs

        batch_configs(1, 0, "a/b", {"preset_name": "tiny"})
    (tmp_path / "file").write_text("in the way")
    for where in (tmp_path / "file", tmp_path / "file" / "deeper", Path("/proc/evvo_x")):
        result = runner.invoke(app, [*base, "--out", str(where)])
        assert result.exit_code == 2, (where, result.output)
        assert "cannot create the output folder" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
