"""End to end: `evvo run` on simulated sequences writes every output, and they evaluate."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.outputs import read_ply_points
from evvo.tools.evaluate.trajectory import read_tum

runner = CliRunner()
RUN_KEYS = (
    "sequence",
    "config",
    "timings_s",
    "realtime_factor",
    "counts",
    "failures",
    "num_poses",
    "num_keyframes",
    "num_landmarks",
    "status",
)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("runsim")
    simulate(build_config("tiny", name="side", seed=5, duration_s=0.6, pose_rate_hz=50), root)
    simulate(build_config("tiny", name="aligned", seed=6, duration_s=0.4, rig="aligned"), root)
    return root


def _run(sim_root, out, *args):
    result = runner.invoke(
        app, ["run", "-s", "m3ed/side", "--data-root", str(sim_root), "--out", str(out), *args]
    )
    return result


@pytest.mark.parametrize(
    ("tracks", "disparity"), [("gt", "gt"), ("klt", "gt"), ("hybrid", "gt"), ("klt", "classical")]
)
def test_run_writes_outputs_that_evaluate(sim_root, tmp_path, tracks, disparity):
    out = tmp_path / tracks
    result = _run(sim_root, out, "--tracks", tracks, "--disparity", disparity, "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert all(k in info for k in RUN_KEYS)
    assert info["status"] == "ok" and info["tracks"] == tracks
    assert json.loads((out / "run.json").read_text()) == info
    traj = read_tum(out / "trajectory.tum")
    assert len(traj) == info["num_poses"] > 10
    assert np.allclose(traj.T_world_cam[0], np.eye(4))  # world = the first processed pose
    assert len(read_tum(out / "keyframes.tum")) == info["num_keyframes"] >= 1
    points = read_ply_points(out / "landmarks.ply")
    assert len(points) == info["num_landmarks"] > 10 and np.isfinite(points).all()
    assert info["realtime_factor"] > 0  # measured, not asserted: no timed tests
    import cv2

    # the libraries that shape the numbers, as installed (cv2 reports its version shorter)
    assert info["versions"]["opencv"].startswith(cv2.__version__), info["versions"]
    assert info["versions"]["numpy"] == np.__version__ and info["versions"]["gtsam"]
    # the weights files the networks loaded (none without a network)
    assert set(info["weights"]) == ({"tracker"} if tracks == "hybrid" else set())
    # only the event network's steps between frames are fused with the motion prediction
    assert (info["counts"]["poses_fused"] > 0) == (tracks == "hybrid"), info["counts"]
    # the values the image-width defaults took: the narrow ones on tiny's 128 px images
    narrow = {"features.max_features": 64, "features.quality_level": 0.01}
    if tracks == "hybrid":
        narrow |= {"tracker.max_step_motion_px": 0.0, "tracker.max_patch_shift_px": 0.0}
    narrow = {} if tracks == "gt" else narrow
    if disparity == "classical":
        narrow |= {"disparity.event_window_us": 20000}
    assert info["effective"] == narrow, info["effective"]
    ev = runner.invoke(
        app,
        [
            "eval",
            "--est",
            str(out / "trajectory.tum"),
            "-s",
            "m3ed/side",
            "--data-root",
            str(sim_root),
            "--json",
        ],
    )
    assert ev.exit_code == 0, ev.output
    report = json.loads(ev.stdout)
    # loose bounds: 0.6 s of a tiny 128x96 sequence at slow motion, where the committed
    # network drifts (docs/benchmarks.md); a broken pipeline gives errors of the path's size
    # hybrid on 128x96 images keeps ~11 tracks: PnP is poor; the bound says "no explosion"
    bound = {"gt": 0.05, "klt": 0.3, "hybrid": 1.0}[tracks] * (2 if disparity != "gt" else 1)
    assert report["ate_trans_rmse_m"] < bound * report["path_length_m"], report


def test_hybrid_learned_run_shares_one_matcher_and_counts_the_near_check(
    sim_root, tmp_path, monkeypatch
):
    """On the side-by-side rig the tracker and the depth measure with one learned matcher (one
    set of networks), and run.json counts what its near check saw and left out; with the check
    off there is nothing to count."""
    from evvo.frontend import disparity_learned

    built = []
    init = disparity_learned.LearnedMatcher.__init__

    def counting_init(self, *args, **kwargs):
        built.append(self)
        init(self, *args, **kwargs)

    monkeypatch.setattr(disparity_learned.LearnedMatcher, "__init__", counting_init)
    for near_check, name in (("45", "on"), ("null", "off")):
        built.clear()
        out = tmp_path / name
        args = ["--tracks", "hybrid", "--disparity", "learned", "--json"]
        result = _run(sim_root, out, *args, "--set", f"disparity.near_check_min_px={near_check}")
        assert result.exit_code == 0, result.output
        counts = json.loads(result.stdout)["counts"]
        assert len(built) == 1
        if name == "on":
            # every track's disparity is measured at each frame: more than one per frame
            assert counts["near_check_measured"] == built[0].num_checked > 10, counts
            assert counts["near_check_left_out"] == built[0].num_vetoed <= built[0].num_checked
        else:
            assert "near_check_measured" not in counts and "near_check_left_out" not in counts


def test_run_part_and_rerun_recording(sim_root, tmp_path):
    rrd = tmp_path / "rec.rrd"
    out = tmp_path / "part"
    result = _run(
        sim_root, out, "--tracks", "gt", "--t0", "0.1", "--t1", "0.4", "--rerun", str(rrd)
    )
    assert result.exit_code == 0, result.output
    assert "real time" in result.stdout and "wrote" in result.stdout
    traj = read_tum(out / "trajectory.tum")
    assert 0.1 - 1e-6 <= traj.t_s[0] and traj.t_s[-1] < 0.4
    assert rrd.stat().st_size > 1000
    if shutil.which("rerun"):
        env = {**os.environ, "HOME": str(tmp_path)}  # the rerun CLI writes config under $HOME
        verify = subprocess.run(
            ["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env
        )
        assert verify.returncode == 0, verify.stderr


def test_run_events_mode_on_the_aligned_rig(sim_root, tmp_path):
    out = tmp_path / "ev"
    result = runner.invoke(
        app,
        [
            "run",
            "-s",
            "m3ed/aligned",
            "--data-root",
            str(sim_root),
            "--out",
            str(out),
            "--tracks",
            "hybrid",
            "--disparity",
            "gt",
            "--set",
            "tracker.min_patch_events=0",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    # without the event threshold the network steps at every 10 ms window, not only at frames
    assert info["num_poses"] > 30 and info["counts"]["keyframes"] >= 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--t0", "5", "--t1", "6"], "nothing to process"),
        (["--tracks", "klt", "--t0", "0.101", "--t1", "0.102"], "no tracker step"),
        (["--disparity", "learned", "--set", "disparity.checkpoint=no.pt"], "no disparity weights"),
        (["--tracks", "warp"], "config key 'tracker.mode'"),
        (["--rerun", "x.txt"], "must end in .rrd"),
    ],
)
def test_run_bad_input(sim_root, tmp_path, args, message):
    result = _run(sim_root, tmp_path / "o", *args)
    assert result.exit_code == 2, result.output
    assert message in result.stderr and "Traceback" not in result.output


def test_run_on_untrackable_frames_finishes_and_reports(make_sequence, tmp_path):
    """Frames of pure noise: KLT loses everything at every frame; the run still finishes,
    with finite poses, and run.json says where it struggled."""
    data = make_sequence(depth_gt=True, duration_us=600_000)
    out = tmp_path / "noise"
    result = runner.invoke(app, ["run", "-s", str(data), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    traj = read_tum(out / "trajectory.tum")
    assert np.isfinite(traj.T_world_cam).all() and len(traj) == info["num_poses"] > 5
    assert info["num_failures"] > 0 or info["counts"]["pnp_failed"] > 0
    assert json.loads((out / "run.json").read_text())["status"] == "ok"


def test_network_frame_steps_carry_the_trackers_disparity(sim_root):
    """Side-by-side network tracking measures each track's disparity at every frame; the depth
    module reuses it instead of matching again, and it is what matching again would give."""
    from evvo.config import load_config
    from evvo.frontend.depth import depth_source
    from evvo.frontend.track_sources import track_steps
    from evvo.pipeline import time_span_us
    from evvo.sequence.m3ed import Sequence

    cfg = load_config(None, ["tracker.mode=hybrid", "disparity.method=classical"])
    frames = 0
    with Sequence.open("m3ed/side", sim_root) as seq:
        depth = depth_source(seq, cfg)
        for step in track_steps(seq, cfg, *time_span_us(seq, cfg)):
            if step.frame is None:
                assert step.disparity_px is None
                continue
            if not len(step.ids):
                continue
            assert step.disparity_px is not None and step.disparity_px.shape == step.ids.shape
            again, sigma = depth._measure(step, np.ones(len(step.ids), bool))
            reused = depth._valid(step.disparity_px)
            assert np.array_equal(np.isfinite(again), np.isfinite(reused))
            assert np.allclose(again[np.isfinite(again)], reused[np.isfinite(reused)], atol=0.05)
            assert np.array_equal(step.disparity_sigma_px, sigma)  # classical: the constant
            frames += 1
    assert frames >= 3


def test_depth_weights_and_rejects_by_each_disparitys_sigma(sim_root):
    """A matcher's per-feature sigma sets the depth's sigma (dZ = Z dd / d), and above
    disparity.max_sigma_px the depth is rejected."""
    from evvo.config import load_config
    from evvo.frontend.depth import DisparityDepth
    from evvo.frontend.track_sources import TrackStep
    from evvo.sequence.m3ed import Sequence

    class Matcher:  # disparity 5 px everywhere, sigma 0.5 / 1 / 3 px in turn
        def __call__(self, frame, uv):
            return np.full(len(uv), 5.0), np.resize([0.5, 1.0, 3.0], len(uv))

    cfg = load_config(None, ["disparity.method=learned", "disparity.max_sigma_px=2.0"])
    with Sequence.open("m3ed/side", sim_root) as seq:
        depth = DisparityDepth(seq, cfg, Matcher())
        frames = seq.frames("ovc/left")
        uv = np.array([[40.0, 40.0], [60.0, 50.0], [80.0, 60.0]])
        ids = np.arange(3)
        for k in (2, 3):  # a track's depth needs two consistent frames
            step = TrackStep(int(frames.ts_us[k]), "ovc/left", ids, uv, frames.at(frames.ts_us[k]))
            z, sigma = depth(step, np.ones(3, bool))
    assert np.isfinite(z[:2]).all() and np.isnan(z[2])
    np.testing.assert_allclose(sigma[:2] / z[:2], [0.5 / 5.0, 1.0 / 5.0])


def test_first_frame_starts_the_map_where_its_disparity_is_precise(sim_root):
    """disparity.first_frame_max_rel_sigma: a track of the run's first frame gets a depth from
    that frame alone where its sigma is at most that fraction of its disparity; a track that
    starts later still needs min_track_frames consistent frames; null: the first frame waits
    like any other."""
    from evvo.config import load_config
    from evvo.frontend.depth import DisparityDepth
    from evvo.frontend.track_sources import TrackStep
    from evvo.sequence.m3ed import Sequence

    class Matcher:  # 5 px everywhere; sigma 0.25 px (5 %), then 1 px (20 %), then 0.25 px
        def __call__(self, frame, uv):
            return np.full(len(uv), 5.0), np.resize([0.25, 1.0, 0.25], len(uv))

    def depths(rel_sigma: str) -> list[np.ndarray]:
        cfg = load_config(
            None, ["disparity.method=learned", f"disparity.first_frame_max_rel_sigma={rel_sigma}"]
        )
        out = []
        with Sequence.open("m3ed/side", sim_root) as seq:
            depth = DisparityDepth(seq, cfg, Matcher())
            frames = seq.frames("ovc/left")
            uv = np.array([[40.0, 40.0], [60.0, 50.0], [80.0, 60.0]])
            for k, ids in ((0, np.arange(2)), (1, np.arange(3)), (2, np.arange(3))):
                t = int(frames.ts_us[k])
                step = TrackStep(t, "ovc/left", ids, uv[: len(ids)], frames.at(t))
                out.append(depth(step, np.ones(len(ids), bool))[0])
        return out

    first, second, third = depths("0.1")
    assert np.isfinite(first[0]) and np.isnan(first[1])  # the precise one alone
    assert np.isfinite(second[:2]).all() and np.isnan(second[2])  # track 2 started later
    assert np.isfinite(third).all()
    first, second, _ = depths("null")
    assert np.isnan(first).all() and np.isfinite(second[:2]).all()


def test_gt_depth_with_disparity_noise_is_repeatable_and_has_the_asked_spread(sim_root):
    """disparity.gt_noise_px: the GT disparity (f b / Z) plus zero-mean noise of that sigma,
    the same for a track at a time however often it is asked, its sigma consistent with it."""
    from evvo.config import load_config
    from evvo.errors import ConfigError
    from evvo.frontend.depth import GTDepth, NoisyGTDepth, depth_source
    from evvo.frontend.track_sources import TrackStep
    from evvo.sequence.m3ed import Sequence

    with Sequence.open("m3ed/side", sim_root) as seq:
        cfg = load_config(None, ["disparity.method=gt"])
        assert isinstance(depth_source(seq, cfg), GTDepth)
        noisy_cfg = load_config(None, ["disparity.method=gt", "disparity.gt_noise_px=0.5"])
        noisy = depth_source(seq, noisy_cfg)
        assert isinstance(noisy, NoisyGTDepth)
        fb = noisy.focal_baseline_px_m
        n = 4000
        ids = np.arange(n)
        z_true = np.full(n, fb / 6.0)  # 6 px of disparity
        step = TrackStep(10_000, "ovc/left", ids, np.zeros((n, 2)), None, depth_m=z_true)
        z, sigma = noisy(step, np.ones(n, bool))
        z2, _ = noisy(step, np.ones(n, bool))
        np.testing.assert_array_equal(z, z2)
        err_px = fb / z - 6.0
        assert abs(err_px.mean()) < 0.03 and abs(err_px.std() - 0.5) < 0.03
        np.testing.assert_allclose(sigma, z * 0.5 / (fb / z))
        later = TrackStep(20_000, "ovc/left", ids, np.zeros((n, 2)), None, depth_m=z_true)
        assert abs(np.corrcoef(fb / noisy(later, np.ones(n, bool))[0] - 6.0, err_px)[0, 1]) < 0.1
        # a track's value does not depend on which others are asked with it
        some = ids % 3 == 0
        np.testing.assert_array_equal(noisy(step, some)[0], z[some])
        # no depth in, or a disparity <= 0.5 px after the noise: no depth out
        odd = TrackStep(
            10_000,
            "ovc/left",
            np.arange(3),
            np.zeros((3, 2)),
            None,
            depth_m=np.array([np.nan, -fb / 5.0, fb / 6.0]),  # none, d = -5 px, d = 6 px
        )
        z_odd, _ = noisy(odd, np.ones(3, bool))
        assert np.isnan(z_odd[:2]).all() and np.isfinite(z_odd[2])
        # the tracker's disparity (placing event tracks on the rig) stays exact
        from evvo.frontend.depth import disparity_source

        exact = disparity_source(seq, noisy_cfg, seq.rectification())
        frame = seq.frames("ovc/left").at(int(seq.frames("ovc/left").ts_us[2]))
        uv = np.array([[40.0, 40.0], [60.0, 50.0]])
        d, sigma = exact(frame, uv)
        np.testing.assert_array_equal(sigma, 0.0)
        np.testing.assert_array_equal(
            d, disparity_source(seq, cfg, seq.rectification())(frame, uv)[0]
        )
    with pytest.raises(ConfigError, match="gt_noise_px needs method gt"):
        load_config(None, ["disparity.method=learned", "disparity.gt_noise_px=0.5"])
    with Sequence.open("m3ed/aligned", sim_root) as seq:
        with pytest.raises(ConfigError, match="side-by-side"):
            depth_source(seq, noisy_cfg)


def test_keyframes_wait_for_frames_when_depth_or_tracks_are_best_there():
    """A disparity depth is measured at frames only, and hybrid tracks are KLT-refined there:
    then keyframes (which create landmarks) wait for a frame, unless the config says."""
    from evvo.config import EvvoConfig
    from evvo.pipeline import keyframes_at_frames_only

    def config(tracks, disparity, override=None):
        c = EvvoConfig()
        c.tracker.mode, c.disparity.method = tracks, disparity
        c.backend.keyframes_at_frames_only = override
        return c

    assert keyframes_at_frames_only(config("hybrid", "gt"))
    assert keyframes_at_frames_only(config("gt", "learned"))
    assert keyframes_at_frames_only(config("events", "classical"))
    assert not keyframes_at_frames_only(config("gt", "gt"))
    assert not keyframes_at_frames_only(config("events", "gt"))
    assert not keyframes_at_frames_only(config("gt", "learned", override=False))
    assert keyframes_at_frames_only(config("gt", "gt", override=True))


def test_only_hybrid_steps_between_frames_carry_a_pixel_sigma():
    """Those steps' PnP poses are fused with the motion prediction (backend): hybrid tracks
    between frames."""
    from evvo.config import EvvoConfig
    from evvo.pipeline import network_pixel_sigma_px

    c = EvvoConfig()
    c.tracker.event_pixel_sigma_px = 2.5
    expected = {
        ("hybrid", False): 2.5,
        ("hybrid", True): None,  # KLT refined them at the frame
        ("events", False): None,  # not tuned: left to PnP
        ("events", True): None,
        ("klt", True): None,
        ("gt", False): None,
    }
    for (mode, at_frame), sigma in expected.items():
        c.tracker.mode = mode
        assert network_pixel_sigma_px(c, at_frame) == sigma, (mode, at_frame)


def test_run_json_names_the_disparity_weights_of_the_downsampling_factor(sim_root):
    """The learned disparity's weights follow the matcher's downsampling factor: the preset's
    at 1x, the committed fine-tuned file at 3x (and the refining network's, unless the refining
    pass is off), an explicit checkpoint whatever the factor."""
    from evvo.config import load_config
    from evvo.frontend.weights import (
        DEFAULT_DISPARITY,
        DEFAULT_DISPARITY_BY_FACTOR,
        DEFAULT_DISPARITY_REFINE,
    )
    from evvo.pipeline import network_weights
    from evvo.sequence.m3ed import Sequence

    def weights(*overrides):
        config = load_config(None, ["disparity.method=learned", *overrides])
        with Sequence.open("m3ed/side", sim_root) as seq:
            return network_weights(seq, config)

    assert weights() == {"disparity": str(DEFAULT_DISPARITY["cpu"])}
    m3ed = str(DEFAULT_DISPARITY_BY_FACTOR[("cpu", 3)])
    refine = str(DEFAULT_DISPARITY_REFINE["cpu"])
    at_3x = "disparity.learned_downsample=3"
    assert weights(at_3x) == {"disparity": m3ed, "disparity_refine": refine}
    assert weights(at_3x, "disparity.learned_refine=false") == {"disparity": m3ed}
    explicit = f"disparity.checkpoint={DEFAULT_DISPARITY['cpu']}"
    assert weights("disparity.learned_downsample=3", explicit)["disparity"] == str(
        DEFAULT_DISPARITY["cpu"]
    )


def test_width_defaults_are_the_values_used_at_each_image_width():
    """run.json's ``effective``: the wide values from 640 px, the narrow ones below, a set value
    as set; the width is that of the image features are detected in: the frame camera's for
    klt and on an aligned rig, the rectified pair's on a side-by-side one; gt tracks detect
    nothing."""
    from types import SimpleNamespace

    from evvo.config import load_config
    from evvo.pipeline import width_defaults

    class Rig:
        def __init__(self, frame_px, event_px, rectified_px=None):
            self.width_px = {"ovc/left": frame_px, "prophesee/left": event_px}
            self.rectified_px = rectified_px

        def is_aligned_rig(self, event_camera, frame_camera):
            return self.rectified_px is None

        def calibration(self, name):
            return SimpleNamespace(resolution=(self.width_px[name], 400))

        def rectification(self, event_camera, frame_camera, alpha):
            return SimpleNamespace(size=(self.rectified_px, 400))

    wide = {
        "features.max_features": 96,
        "features.quality_level": 1e-4,
        "tracker.max_step_motion_px": 1.5,
        "tracker.max_patch_shift_px": 7.0,
    }
    narrow = {
        "features.max_features": 64,
        "features.quality_level": 0.01,
        "tracker.max_step_motion_px": 0.0,
        "tracker.max_patch_shift_px": 0.0,
    }
    hybrid = load_config(None, ["tracker.mode=hybrid", "disparity.method=learned"])
    assert width_defaults(Rig(1280, 320), hybrid) == wide  # aligned: the frame camera's plane
    assert width_defaults(Rig(639, 1280), hybrid) == narrow
    assert width_defaults(Rig(320, 320, rectified_px=1280), hybrid) == wide  # side by side
    assert width_defaults(Rig(1280, 1280, rectified_px=600), hybrid) == narrow
    sets = ["tracker.mode=events", "tracker.max_patch_shift_px=3", "features.max_features=10"]
    chosen = width_defaults(
        Rig(1280, 1280), load_config(None, [*sets, "features.quality_level=0.02"])
    )
    assert chosen["tracker.max_patch_shift_px"] == 3.0 and chosen["features.max_features"] == 10
    assert chosen["features.quality_level"] == 0.02
    klt = load_config(None, ["tracker.mode=klt", "disparity.method=learned"])
    assert width_defaults(Rig(1280, 320, rectified_px=320), klt) == {
        "features.max_features": 96,
        "features.quality_level": 1e-4,
    }
    assert width_defaults(Rig(320, 1280), klt) == {
        "features.max_features": 64,
        "features.quality_level": 0.01,
    }
    assert width_defaults(Rig(1280, 1280), load_config(None, ["tracker.mode=gt"])) == {}
    # the classical matcher's event window follows the rectified pair's width (side by side)
    classical = load_config(None, ["tracker.mode=gt", "disparity.method=classical"])
    assert width_defaults(Rig(320, 320, rectified_px=1280), classical) == {
        "disparity.event_window_us": 2000
    }
    assert width_defaults(Rig(1280, 1280, rectified_px=600), classical) == {
        "disparity.event_window_us": 20000
    }
    assert width_defaults(Rig(1280, 1280), classical) == {}  # aligned: no disparity
    chosen = width_defaults(
        Rig(320, 320, rectified_px=1280), load_config(None, ["disparity.event_window_us=7000"])
    )
    assert chosen == {
        "features.max_features": 64,
        "features.quality_level": 0.01,
        "disparity.event_window_us": 7000,
    }


def test_a_second_run_into_the_same_folder_is_refused(sim_root, tmp_path):
    """Two runs writing one --out at once would interleave their streamed files: while a live
    process holds the folder's lock the run is a one-line error (nothing written); a lock left
    by a process that is gone is taken over, and released at the end."""
    import subprocess
    import sys

    from evvo.outputs import LOCK

    out = tmp_path / "o"
    out.mkdir()
    (out / LOCK).write_text(f"{os.getpid()}\n")  # this test's process: alive
    result = _run(sim_root, out, "--tracks", "gt", "--disparity", "gt")
    assert result.exit_code == 2, result.output
    assert "another evvo run" in result.stderr and "Traceback" not in result.output
    assert not (out / "trajectory.tum").exists()
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    ).stdout.strip()
    (out / LOCK).write_text(f"{gone}\n")  # a process that has exited
    result = _run(sim_root, out, "--tracks", "gt", "--disparity", "gt")
    assert result.exit_code == 0, result.output
    assert (out / "trajectory.tum").exists() and not (out / LOCK).exists()


def test_outputs_switched_off_are_not_written(sim_root, tmp_path):
    out = tmp_path / "lean"
    out.mkdir()
    (out / "landmarks.ply").write_text("an earlier run's")  # not left to look like this run's
    result = _run(
        sim_root,
        out,
        "--tracks",
        "gt",
        "--disparity",
        "gt",
        "--set",
        "output.write_landmarks=false",
        "--set",
        "output.write_keyframes=false",
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "trajectory.tum"]
    info = json.loads((out / "run.json").read_text())
    assert info["outputs"] == {"trajectory": "trajectory.tum"} and info["num_landmarks"] > 0
    assert "(trajectory.tum, run.json)" in result.stdout


def test_an_interrupted_run_keeps_what_it_wrote(sim_root, tmp_path, monkeypatch):
    """Ctrl-C mid-run: the poses so far are in trajectory.tum, run.json says interrupted."""
    from evvo.backend.odometry import Odometry

    process = Odometry.process
    calls = []

    def interrupting(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 8:
            raise KeyboardInterrupt
        return process(self, *args, **kwargs)

    monkeypatch.setattr(Odometry, "process", interrupting)
    out = tmp_path / "stopped"
    result = _run(sim_root, out, "--tracks", "gt", "--disparity", "gt")
    assert result.exit_code != 0
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted" and info["num_poses"] == 7
    assert len(read_tum(out / "trajectory.tum")) == 7
    assert (out / "landmarks.ply").is_file() and not list(out.glob("*.partial"))


def test_ctrl_c_while_closing_the_outputs_still_closes_the_others(sim_root, tmp_path, monkeypatch):
    from evvo.outputs import KeyframeSink

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(KeyframeSink, "close", interrupted)
    out = tmp_path / "late"
    result = _run(sim_root, out, "--tracks", "gt", "--disparity", "gt")
    assert result.exit_code != 0
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted" and info["num_poses"] > 0
    assert (out / "landmarks.ply").is_file() and not list(out.glob("*.partial"))


def test_an_error_while_closing_keeps_the_runs_own_error(sim_root, tmp_path, monkeypatch):
    """The run failed (a sequence error mid-run); closing fails too: run.json and the exit
    code are the run's error, not the closing one."""
    from evvo.backend.odometry import Odometry
    from evvo.errors import SequenceError
    from evvo.outputs import KeyframeSink

    def failing(self, *args, **kwargs):
        raise SequenceError("the real cause")

    def broken_close(self):
        raise ValueError("secondary")

    monkeypatch.setattr(Odometry, "process", failing)
    monkeypatch.setattr(KeyframeSink, "close", broken_close)
    out = tmp_path / "failed"
    result = _run(sim_root, out, "--tracks", "gt", "--disparity", "gt")
    assert result.exit_code == 2 and "the real cause" in result.stderr
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and info["error"] == "the real cause"
    assert (out / "landmarks.ply").is_file()
