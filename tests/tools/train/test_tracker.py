import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from evvo.cli import app
from evvo.errors import ConfigError
from evvo.frontend.nets.tracker_net import TrackerNet, TrackerPreset
from evvo.tools.train.tracker import (
    TrainDataConfig,
    TrainTrackerConfig,
    build_sequences,
    load_tracker,
    load_train_config,
    unroll_loss,
)


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    cache = tmp_path_factory.mktemp("traincache")
    return TrainTrackerConfig(
        data=TrainDataConfig(seeds=[2, 0], speeds=[2.0], duration_s=0.6, cache_dir=cache),
        iterations=6,
        unroll_schedule=[(0, 2), (3, 3)],
        checkpoint_every=3,
        log_every=1,
        batch_tracks=8,
    )


def test_a_few_training_steps_lower_the_loss_on_a_tiny_sequence(tiny_config):
    torch.manual_seed(0)
    seq = build_sequences(tiny_config)[0]
    net = TrackerNet.from_preset("cpu")
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    start = max(range(len(seq.starts)), key=lambda i: len(seq.starts[i].gt_uv))
    assert len(seq.starts[start].gt_uv) > 1
    ids = np.arange(min(8, len(seq.starts[start].gt_uv)))
    losses = []
    for _ in range(25):
        loss, _ = unroll_loss(net, seq, start, ids, 2, tiny_config, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_train_command_writes_checkpoints_metrics_and_resumes(tiny_config, tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text(json.dumps(json.loads(tiny_config.model_dump_json())))  # JSON is YAML
    out = tmp_path / "run"
    runner = CliRunner()
    result = runner.invoke(
        app, ["train", "tracker", "--config", str(path), "--out", str(out), "--json"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["iterations"] == 6 and summary["parameters"] > 0
    assert "median_endpoint_px" in summary["validation"]
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("iteration,unroll,loss") and len(rows) == 7
    net = load_tracker(out / "tracker.pt")
    assert isinstance(net, TrackerNet) and not net.training
    ckpt = torch.load(out / "last.pt", weights_only=False)
    assert ckpt["iteration"] == 6 and ckpt["config"]["iterations"] == 6
    # resume from the last checkpoint: nothing left to do, the run still finishes cleanly
    again = runner.invoke(
        app,
        [
            "train",
            "tracker",
            "--config",
            str(path),
            "--out",
            str(out),
            "--resume",
            str(out / "last.pt"),
            "--json",
        ],
    )
    assert again.exit_code == 0, again.output
    # the final weights hold no optimiser state; another preset is another config: one line
    resume = ["train", "tracker", "--out", str(tmp_path / "more"), "--resume"]
    final = runner.invoke(app, [*resume, str(out / "tracker.pt"), "--config", str(path)])
    assert final.exit_code == 2 and "init_checkpoint" in final.stderr, final.output
    paper = tmp_path / "paper.yaml"
    paper.write_text(json.dumps({**json.loads(path.read_text()), "preset": "paper"}))
    other = runner.invoke(app, [*resume, str(out / "last.pt"), "--config", str(paper)])
    assert other.exit_code == 2 and "preset=cpu (the config says paper)" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1
    # --validate: the same held-out figure for the same weights, without training
    checked = runner.invoke(
        app,
        ["train", "tracker", "-c", str(path), "--validate", str(out / "tracker.pt"), "--json"],
    )
    assert checked.exit_code == 0, checked.output
    v = json.loads(checked.stdout)
    assert v["median_endpoint_px"] == pytest.approx(summary["validation"]["median_endpoint_px"])
    bad = runner.invoke(
        app, ["train", "tracker", "-c", str(path), "--validate", str(tmp_path / "none.pt")]
    )
    assert bad.exit_code == 2 and "not found" in bad.output
    both = runner.invoke(
        app,
        ["train", "tracker", "-c", str(path), "--validate", str(out / "tracker.pt"), "--ddp", "2"],
    )
    assert both.exit_code == 2 and "--validate" in both.output
    both = runner.invoke(
        app,
        [
            "train",
            "tracker",
            "-c",
            str(path),
            "--validate",
            str(out / "tracker.pt"),
            "--resume",
            str(out / "last.pt"),
        ],
    )
    assert both.exit_code == 2 and "--validate" in both.output
    ranked = runner.invoke(
        app,
        ["train", "tracker", "-c", str(path), "--validate", str(out / "tracker.pt")],
        env={"WORLD_SIZE": "2"},
    )
    assert ranked.exit_code == 2 and "torchrun" in ranked.output
    # validation leaves out frames in the unroll: the same figure with frame_every_steps set
    framed = tmp_path / "framed.yaml"
    framed.write_text(json.dumps({**json.loads(path.read_text()), "frame_every_steps": 1}))
    same = runner.invoke(
        app,
        ["train", "tracker", "-c", str(framed), "--validate", str(out / "tracker.pt"), "--json"],
    )
    assert json.loads(same.stdout)["median_endpoint_px"] == pytest.approx(v["median_endpoint_px"])


def test_bad_training_configs(tmp_path):
    path = tmp_path / "bad.yaml"
    for text, message in (
        ("iterations: -1\n", "iterations"),
        ("unknown: 1\n", "unknown"),
        ("data: {rigs: [beside]}\n", "rigs"),
        ("supervision: pose\ndata: {rigs: [aligned, m3ed]}\n", "aligned"),
        ("supervision: pose\nframe_every_steps: 4\n", "frame_every_steps"),
        ("data: {speeds: []}\n", "data.speeds"),
        ("data: {speeds: [0.0]}\n", "data.speeds.0"),
        ("data: {seeds: []}\n", "data.seeds"),
        ("unroll_schedule: []\n", "unroll_schedule"),
        ("unroll_schedule: [[0, 0]]\n", "unroll_schedule.0.1"),
        ("data: {preset: foo}\n", r"'data.preset': .*choose from tiny, demo, m3ed"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            load_train_config(path)
    with pytest.raises(ConfigError, match="not found"):
        load_tracker(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="checkpoint"):
        load_tracker(tmp_path / "junk.pt")


def test_committed_config_is_valid():
    from pathlib import Path

    cfg = load_train_config(
        Path(__file__).resolve().parents[3] / "configs" / "train_tracker_cpu.yaml"
    )
    assert cfg.preset.value == "cpu" and len(cfg.data.seeds) == 15


def test_pose_supervision_is_consistent_and_trains(tiny_config):
    from evvo.tools.train.tracker import pose_supervised_loss
    from evvo.tools.train.triangulate import reproject, triangulate_dlt

    seq = build_sequences(tiny_config)[0]
    start = max(range(len(seq.starts)), key=lambda i: len(seq.starts[i].gt_uv))
    gt = seq.starts[start].gt_uv
    # GT tracks triangulate to points that reproject onto themselves: poses and calibration agree
    # (to about 0.1 px: the 10 Hz GT poses are interpolated to the 10 ms steps)
    times = seq.starts[start].t_us + seq.step_us * np.arange(gt.shape[1])
    poses = seq.pose_gt.interpolate(times)
    xy = seq.calib.unproject(gt[0])
    np.testing.assert_allclose(reproject(triangulate_dlt(xy, poses), poses), xy, atol=3e-3)
    torch.manual_seed(0)
    net = TrackerNet.from_preset("cpu")
    # lr 1e-3: the targets come from the predictions' own triangulation, and from random
    # weights at 3e-3 the loss falls for ten steps, then diverges (0.23 -> 0.08 -> 0.42)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    ids = np.arange(min(8, len(gt)))
    losses = []
    for _ in range(20):
        loss, info = pose_supervised_loss(net, seq, start, ids, 3, tiny_config, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all() and np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    assert "endpoint_px" in info


def test_frames_in_the_unroll_move_the_estimate_to_the_gt(tiny_config):
    from evvo.tools.train.tracker import _unroll

    seq = build_sequences(tiny_config)[0]
    start = max(range(len(seq.starts)), key=lambda i: len(seq.starts[i].gt_uv))
    gt = seq.starts[start].gt_uv
    ids = np.arange(min(8, len(gt)))
    net = TrackerNet.from_preset("cpu").eval()
    cfg = tiny_config.model_copy(update={"frame_every_steps": 2})

    def run(config, rng=None):
        with torch.no_grad():
            return [(c, p.numpy()) for _, c, p in _unroll(net, seq, start, ids, 3, config, rng)]

    plain, framed = run(tiny_config), run(cfg)
    # steps 1 and 2 as without frames; the patch of step 3 is cut at the GT of step 2
    for (c0, p0), (c1, p1) in zip(plain[:2], framed[:2], strict=True):
        np.testing.assert_array_equal(c0, c1)
        np.testing.assert_allclose(p0, p1, atol=1e-6)
    np.testing.assert_allclose(framed[2][0], gt[ids, 2], atol=1e-5)
    np.testing.assert_allclose(plain[2][0], plain[1][0] + plain[1][1], atol=1e-5)
    assert not np.allclose(plain[2][0], framed[2][0])
    noisy = cfg.model_copy(update={"rotation_deg": 0.0, "scale": 0.0, "translation_px": 0.0})
    centres = [c for c, _ in run(noisy, np.random.default_rng(0))]
    offset = np.linalg.norm(centres[2] - gt[ids, 2], axis=1)
    assert 0 < np.median(offset) < 4 * noisy.frame_noise_px
    # the snap moves the estimate only: the recurrent state of step 2 goes into step 3
    states = []
    forward = net.forward

    def spy(template, patches, state):
        out = forward(template, patches, state)
        states.append((state, out[1]))
        return out

    net.forward = spy
    run(cfg)
    assert states[0][0] is None and states[2][0] is states[1][1]


def test_committed_demo_fine_tuning_configs_are_valid():
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_tracker_demo_cpu.yaml")
    assert cfg.data.preset == "demo" and cfg.frame_every_steps is None
    frames = load_train_config(root / "configs" / "train_tracker_demo_frames_cpu.yaml")
    assert frames.data == cfg.data and frames.frame_every_steps == 4
    assert frames.init_checkpoint == Path("runs/train_tracker_demo_cpu/tracker.pt")


def test_committed_fine_tuning_config_is_valid():
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_tracker_pose_cpu.yaml")
    assert cfg.supervision == "pose" and cfg.lr == 1e-6 and cfg.iterations == 700


def test_side_by_side_samples_lie_in_the_rectified_planes(tmp_path):
    """On the M3ED-like rig, a training track's template comes from the rectified frame at its
    frame position and its GT lies in the rectified event image (frame position + disparity),
    where the rectified events are: the planes the rig tracker works in."""
    from evvo.frontend.tracker import inside_image, templates_from_frame
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.train.tracker_data import TrackSequence

    data = TrainDataConfig(seeds=[3], speeds=[2.0], duration_s=0.4, rigs=["m3ed"])
    data.cache_dir = tmp_path
    path = data.simulated("train")[0]
    assert path.name.endswith("_m3ed_data.h5")
    seq = TrackSequence(path, 10_000, 3)
    assert not seq.aligned and seq.starts
    start = seq.starts[0]
    with Sequence.open(path) as s:
        rect = s.rectification("prophesee/left", "ovc/left")
        frame = rect.frame.rectify_image(s.frames("ovc/left")[start.frame_index].image)
        gt = TracksGroundTruth(s.paths.tracks_gt)
        events = s.events().read(start.t_us, start.t_us + 10_000)
    first = [gt.track(k) for k in range(len(gt)) if gt.track(k).t_start_us == start.t_us]
    by_event_uv = {tuple(np.round(t.uv_rect["prophesee/left"][0], 3)): t for t in first}
    for k in range(len(start.gt_uv)):
        track = by_event_uv[tuple(np.round(start.gt_uv[k, 0], 3))]
        expected = templates_from_frame(frame, track.uv_rect["ovc/left"][:1]).numpy()[0, 0]
        assert np.allclose(start.templates[k], expected, atol=1e-6)
        moved = start.gt_uv[k, 0] - track.uv_rect["ovc/left"][0]  # along the disparity axis only
        assert abs(moved[1 - int(rect.axis)]) < 1e-3
        assert abs(abs(moved[int(rect.axis)]) - track.disparity_px[0]) < 1e-3
    # every target lies where the event camera sees it, inside its image
    gt = np.concatenate([s.gt_uv.reshape(-1, 2) for s in seq.starts])
    assert inside_image(gt, rect.size).all()
    xy = rect.event.rectify_events(events.x, events.y)
    lo, hi = np.searchsorted(seq.t_us, [start.t_us, start.t_us + 10_000])
    assert np.allclose(np.column_stack([seq.x[lo:hi], seq.y[lo:hi]]), xy, atol=1e-4)


def _resume_config(tiny_config, **fields):
    """Four iterations of one unroll length, a checkpoint every two, one thread."""
    base = {"iterations": 4, "unroll_schedule": [(0, 2)], "checkpoint_every": 2, "threads": 1}
    return tiny_config.model_copy(update={**base, **fields})


def test_resuming_midway_matches_an_uninterrupted_run(tiny_config, tmp_path):
    """Two iterations, then two more from their last.pt: the weights of four iterations in one
    go, bit for bit; metrics.csv holds each iteration once (the rows a run wrote after the
    checkpoint it resumes from are dropped) and the wall time covers the whole run."""
    import shutil

    from evvo.tools.train.tracker import train_tracker

    cfg = _resume_config(tiny_config)
    full = train_tracker(cfg, tmp_path / "full")
    weights = torch.load(tmp_path / "full" / "tracker.pt", weights_only=False)["model"]
    train_tracker(cfg.model_copy(update={"iterations": 2}), tmp_path / "part")
    part = tmp_path / "part2.pt"
    shutil.copy(tmp_path / "part" / "last.pt", part)
    part_wall = torch.load(part, weights_only=False)["wall_s"]
    assert part_wall > 0
    # into the full run's folder: its metrics rows of iterations 2 and 3 are written again
    resumed = train_tracker(cfg, tmp_path / "full", resume=part)
    again = torch.load(tmp_path / "full" / "tracker.pt", weights_only=False)["model"]
    assert weights.keys() == again.keys()
    assert all(torch.equal(weights[k], again[k]) for k in weights)
    assert resumed["validation"] == full["validation"]
    rows = (tmp_path / "full" / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]
    assert resumed["wall_s"] > part_wall
    walls = [float(r.split(",")[-1]) for r in rows[1:]]
    assert walls[2] >= round(part_wall, 1) - 0.05  # the resumed rows go on from its time
    last = torch.load(tmp_path / "full" / "last.pt", weights_only=False)
    assert last["iteration"] == 4 and last["wall_s"] > part_wall


def test_resume_refuses_another_config_final_weights_and_a_later_iteration(tiny_config, tmp_path):
    """A resume restores the optimiser (its learning rate too) and the new checkpoints record
    the config: only bookkeeping keys may change, before any data is built."""
    from evvo.tools.train.checkpoints import read_resume_checkpoint
    from evvo.tools.train.tracker import FORMAT, save_checkpoint, train_tracker

    cfg = _resume_config(tiny_config)
    net = TrackerNet.from_preset("cpu")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    path = tmp_path / "last.pt"
    save_checkpoint(path, net, opt, cfg, 2, {}, np.random.default_rng(0), 1.0)
    bookkeeping = cfg.model_copy(
        update={
            "iterations": 9,
            "checkpoint_every": 1,
            "log_every": 5,
            "threads": 2,
            "data": cfg.data.model_copy(update={"cache_dir": tmp_path / "elsewhere"}),
        }
    )
    assert read_resume_checkpoint(path, bookkeeping, FORMAT, "tracker")["iteration"] == 2
    out = tmp_path / "run"
    lr = cfg.model_copy(update={"lr": 0.5})
    with pytest.raises(ConfigError, match=r"lr=0\.001 \(the config says 0\.5\)"):
        train_tracker(lr, out, resume=path)
    other = cfg.model_copy(
        update={"lr": 0.5, "data": cfg.data.model_copy(update={"seeds": [2, 1]})}
    )
    with pytest.raises(ConfigError, match=r"data\.seeds=\[2, 0\] .*, lr=0\.001") as err:
        train_tracker(other, out, resume=path)
    assert "init_checkpoint" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="iteration 2, past the config's iterations: 1"):
        train_tracker(cfg.model_copy(update={"iterations": 1}), out, resume=path)
    final = tmp_path / "tracker.pt"
    save_checkpoint(final, net, None, cfg, 4, {})
    with pytest.raises(ConfigError, match=f"final weights.*init_checkpoint: {final}"):
        train_tracker(cfg, out, resume=final)
    # weights of another network under a checkpoint that claims this config
    paper = tmp_path / "paper.pt"
    save_checkpoint(paper, TrackerNet.from_preset("paper"), opt, cfg, 2, {})
    with pytest.raises(ConfigError, match=f"{paper}: its weights do not fit"):
        train_tracker(cfg, out, resume=paper)
    # a fine-tuning run from the weights of another preset
    trained = tmp_path / "paper_final.pt"
    paper_cfg = cfg.model_copy(update={"preset": TrackerPreset.paper})
    save_checkpoint(trained, TrackerNet.from_preset("paper"), None, paper_cfg, 4, {})
    init = cfg.model_copy(update={"init_checkpoint": trained})
    with pytest.raises(ConfigError, match=f"init_checkpoint {trained}: its weights do not fit"):
        train_tracker(init, out)
