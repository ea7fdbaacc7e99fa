import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from evvo.cli import app
from evvo.frontend.disparity_learned import disparity_inputs
from evvo.frontend.nets.disparity_net import PRESETS, DisparityNet, DisparityPreset
from evvo.sequence.rectify import DisparityAxis

STRIP = 62  # the cpu preset's event rows: twice its 31 px template
# the held-out, tuning and fresh sequences of docs/ (no training may use their seeds)
DOCS_SEEDS = set(range(300, 375))


@pytest.fixture(scope="module")
def seed5_cache(tmp_path_factory):
    """One cache folder for the 0.3 s demo sequence (seed 5) the sample tests simulate."""
    return tmp_path_factory.mktemp("disp_cache")


def _seed5_config(cache, **fields):
    """The training config of the 0.3 s demo sequence (seed 5) cached in ``cache``, with
    ``fields`` set at its top level."""
    from evvo.tools.train.disparity import TrainDisparityConfig

    data = {"preset": "demo", "duration_s": 0.3, "seeds": [5], "cache_dir": str(cache)}
    return TrainDisparityConfig.model_validate({**fields, "data": data})


def test_network_shapes_and_determinism():
    torch.manual_seed(0)
    net = DisparityNet.from_preset("cpu").eval()
    t, s = torch.rand(6, 3, 31, 31), torch.rand(6, 10, STRIP, 31)
    groups = torch.tensor([0, 0, 0, 1, 1, 1])
    a, b = net(t, s, groups), net(t, s, groups)
    assert a.shape == (6,) and torch.equal(a, b)
    # attention stays inside a frame: changing frame 1 leaves frame 0 alone
    s2 = s.clone()
    s2[3:] = 0
    np.testing.assert_allclose(net(t, s2, groups)[:3].detach(), a[:3].detach(), atol=1e-6)


def test_paper_preset_takes_the_papers_63x63_template():
    """The paper preset's inputs: a 63x63 template and a 126 x 63 event strip (the paper's
    rectangle is 122 x 63); the disparity range is the template side."""
    assert PRESETS[DisparityPreset.paper].patch == 63 and PRESETS[DisparityPreset.cpu].patch == 31
    torch.manual_seed(0)
    net = DisparityNet.from_preset("paper", peak_prior=True).eval()
    out = net(torch.rand(2, 3, 63, 63), torch.rand(2, 10, 126, 63))
    assert out.shape == (2,) and ((out > -30.5) & (out < 93.5)).all()
    with pytest.raises(ValueError, match="63x63 templates"):  # the cpu preset's inputs
        net(torch.rand(2, 3, 31, 31), torch.rand(2, 10, 62, 31))
    from evvo.tools.train.disparity import TrainDisparityConfig

    assert TrainDisparityConfig(preset="paper", shift_px=40).patch == 63
    with pytest.raises(ValueError, match="template side"):
        TrainDisparityConfig(preset="cpu", shift_px=31)


def test_peak_prior_follows_the_correlation_and_is_kept_in_the_checkpoint(tmp_path):
    from evvo.tools.train.checkpoints import save_checkpoint
    from evvo.tools.train.disparity import FORMAT, TrainDisparityConfig, load_disparity

    torch.manual_seed(0)
    t, s = torch.rand(4, 3, 31, 31), torch.rand(4, 10, STRIP, 31)
    plain = DisparityNet.from_preset("cpu").eval()
    # an untrained plain head predicts the middle of the range whatever the input
    torch.testing.assert_close(plain(t, s), torch.full((4,), 15.5))
    peak = DisparityNet.from_preset("cpu", peak_prior=True).eval()
    out = peak(t, s)  # untrained: the soft-argmax of the correlation, input-dependent
    assert out.std() > 0 and ((out > -14.5) & (out < 45.5)).all()
    path = tmp_path / "peak.pt"
    cfg = TrainDisparityConfig(peak_prior=True)
    save_checkpoint(path, peak, None, cfg, 0, {}, None, FORMAT)
    loaded = load_disparity(path)
    assert loaded.peak_prior
    torch.testing.assert_close(loaded(t, s), out)
    from evvo.errors import ConfigError
    from evvo.tools.train.disparity import train_disparity

    last = tmp_path / "last.pt"  # with the optimiser state: a checkpoint to resume from
    save_checkpoint(last, peak, torch.optim.Adam(peak.parameters()), cfg, 0, {}, None, FORMAT)
    with pytest.raises(ConfigError, match="peak_prior=True"):  # before any data is built
        train_disparity(TrainDisparityConfig(peak_prior=False), tmp_path / "run", resume=last)
    for wrong in ({"peak_prior": False}, {"num_bins": 4}, {"window_us": 40_000}):
        init = TrainDisparityConfig(**{"peak_prior": True, "init_checkpoint": path, **wrong})
        with pytest.raises(ConfigError, match="init_checkpoint"):
            train_disparity(init, tmp_path / "run")


@pytest.mark.parametrize(
    ("axis", "sign", "patch"),
    [
        (DisparityAxis.v, 1, 31),
        (DisparityAxis.v, -1, 31),
        (DisparityAxis.u, 1, 31),
        (DisparityAxis.u, -1, 31),
        (DisparityAxis.v, 1, 63),
        (DisparityAxis.u, -1, 63),
    ],
)
def test_strip_is_canonical(axis, sign, patch):
    """One event at disparity d lands in the strip row d - d_min + P / 2 (+-0.5) on every rig,
    for the template side P of both presets; the template's coordinate channels are the
    across-axis coordinate (varying along the columns), then the along-axis one (rows)."""
    frame = np.zeros((120, 160), np.uint8)
    f = np.array([[70.0, 50.0]])
    d, d_min = 9.0, 2.0
    e = f.copy()
    e[0, int(axis)] += sign * d
    xy = e.astype(np.float32)
    template, strip = disparity_inputs(
        frame, xy, np.array([5]), np.array([1]), 0, 10, f, axis, sign, d_min, 5, patch=patch
    )
    assert template.shape == (1, 3, patch, patch) and strip.shape == (1, 10, 2 * patch, patch)
    rows, cols = np.nonzero(strip[0].max(axis=0))
    c = patch // 2
    assert (
        len(rows) == 1 and abs(rows[0] - (d - d_min + patch / 2)) <= 0.5 and cols[0] in (c, c + 1)
    )
    across = 70.0 / 160 - 0.5 if axis == DisparityAxis.v else 50.0 / 120 - 0.5
    assert abs(template[0, 1, c, c] - across) < 1e-6
    ch1, ch2 = template[0, 1], template[0, 2]
    assert np.ptp(ch1[:, 0]) == 0 and np.ptp(ch1[0]) > 0  # across: constant down the rows
    assert np.ptp(ch2[0]) == 0 and np.ptp(ch2[:, 0]) > 0  # along the disparity axis


def test_training_lowers_the_loss_and_the_checkpoint_loads(tmp_path):
    cfg = tmp_path / "train.yaml"
    cfg.write_text(
        "data:\n  preset: tiny\n  duration_s: 0.5\n  seeds: [3, 4]\n  speeds: [2.0]\n"
        f"  cache_dir: {tmp_path / 'cache'}\n"
        "iterations: 40\nbatch_frames: 2\nlog_every: 1\ncheckpoint_every: 20\n"
    )
    out = tmp_path / "run"
    result = CliRunner().invoke(
        app, ["train", "disparity", "--config", str(cfg), "--out", str(out), "--json"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    losses = [float(line.split(",")[1]) for line in (out / "metrics.csv").read_text().split()[1:]]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    assert summary["validation"]["num_points"] > 0
    from evvo.tools.train.disparity import load_disparity

    net = load_disparity(out / "disparity.pt")
    assert net.trained_window_us == 20_000
    bad = CliRunner().invoke(app, ["train", "disparity", "--config", str(tmp_path / "no.yaml")])
    assert bad.exit_code == 2 and "not found" in bad.stderr


def test_committed_config_is_valid():
    from pathlib import Path

    from evvo.tools.train.disparity import load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_cpu.yaml")
    assert cfg.data.preset == "demo" and len(cfg.data.seeds) == 20 and cfg.shift_px == 8
    assert cfg.peak_prior  # the committed weights refine the correlation peak
    assert cfg.data.seeds[-1] == 159  # the held-out seed, as in frontend/weights/disparity_cpu.md
    assert len(set(cfg.data.seeds)) == 20 and cfg.iterations == 8000


def test_corner_samples_carry_the_gt_disparity_of_their_pixel(seed5_cache):
    """With corners_per_frame, each frame adds Harris corners whose target is the GT
    disparity of the depth maps at the corner; the GT-track samples stay the same."""
    from evvo.config import EvvoConfig
    from evvo.frontend.depth import GTDepth, GTDisparity
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.evaluate.disparity import gt_disparity_samples
    from evvo.tools.train.disparity import build_samples

    base = _seed5_config(seed5_cache)
    with_corners = base.model_copy(deep=True)
    with_corners.data.corners_per_frame = 6
    path = base.data.simulated("disp")[0]
    plain = build_samples(path, base, np.random.default_rng(0))
    mixed = build_samples(path, with_corners, np.random.default_rng(0))
    assert len(mixed.target) > len(plain.target)
    frame = plain.frame[0]
    n_tracks = int((plain.frame == frame).sum())
    rows = np.flatnonzero(mixed.frame == frame)
    np.testing.assert_array_equal(mixed.target[rows[:n_tracks]], plain.target[plain.frame == frame])
    corners = rows[n_tracks:]
    assert 0 < len(corners) <= 6
    # the corner's template centre (normalised image coordinates) gives its position back
    config = EvvoConfig()
    with Sequence.open(path) as seq:
        rect = seq.rectification()
        frames = seq.frames("ovc/left")
        tracks = TracksGroundTruth(seq.paths.tracks_gt)
        t = sorted(gt_disparity_samples(tracks, frames.ts_us))[int(frame)]  # build_samples' k
        h, w = rect.size[1], rect.size[0]
        centre = mixed.template[corners][:, 1:, 15, 15].astype(np.float64)  # (x, y) channels
        uv = np.column_stack([(centre[:, 0] + 0.5) * w, (centre[:, 1] + 0.5) * h])
        gt = GTDisparity(GTDepth(seq, config), rect, "prophesee/left", "ovc/left")
        np.testing.assert_allclose(mixed.target[corners], gt.at("frame", uv, t), atol=0.05)


def test_corner_quality_level_reaches_the_detector(seed5_cache):
    """``data.corner_quality_level`` is the Harris quality level of the training corners: a
    strict one leaves fewer corner samples; by default it is the level the committed weights
    were trained with; null takes the pipeline's rule by image width."""
    from pathlib import Path

    from evvo.tools.train.disparity import (
        TRAINING_QUALITY_LEVEL,
        build_samples,
        load_train_config,
    )

    base = _seed5_config(seed5_cache)
    assert base.data.corner_quality_level == TRAINING_QUALITY_LEVEL
    path = base.data.simulated("disp")[0]
    counts = {}
    for level in (1e-4, 0.9):
        cfg = base.model_copy(deep=True)
        cfg.data.corners_per_frame = 6
        cfg.data.corner_quality_level = level
        counts[level] = len(build_samples(path, cfg, np.random.default_rng(0)).target)
    assert counts[0.9] < counts[1e-4]
    root = Path(__file__).resolve().parents[3]
    for name in ("train_disparity_m3ed_cpu.yaml", "train_disparity_m3ed_refine_cpu.yaml"):
        assert load_train_config(root / "configs" / name).data.corner_quality_level is None


def test_downsampled_samples_are_cut_from_the_pair_the_pipeline_downsamples(seed5_cache):
    """With ``downsample`` k the samples come from the rectified pair downsampled as the
    pipeline's learned matcher does: each template sits at the track's downsampled position and
    its target is the GT disparity divided by k."""
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.evaluate.disparity import gt_disparity_samples
    from evvo.tools.train.disparity import build_samples

    k = 2
    cfg = _seed5_config(seed5_cache, downsample=k)
    path = cfg.data.simulated("disp")[0]
    samples = build_samples(path, cfg, np.random.default_rng(0))
    assert samples.template.shape[1:] == (3, 31, 31)
    with Sequence.open(path) as seq:
        rect = seq.rectification()
        tracks = TracksGroundTruth(seq.paths.tracks_gt)
        by_time = gt_disparity_samples(tracks, seq.frames("ovc/left").ts_us)
    w_k, h_k = rect.size[0] // k, rect.size[1] // k
    checked = 0
    for frame in np.unique(samples.frame)[:3]:
        uv_full, d_full = by_time[sorted(by_time)[int(frame)]]
        for i in np.flatnonzero(samples.frame == frame):
            centre = samples.template[i, 1:, 15, 15].astype(np.float64)  # (x, y) channels
            uv_k = (centre + 0.5) * np.array([w_k, h_k])
            nearest = np.argmin(np.linalg.norm((uv_full + 0.5) / k - 0.5 - uv_k, axis=1))
            assert np.linalg.norm((uv_full[nearest] + 0.5) / k - 0.5 - uv_k) < 0.1
            assert samples.target[i] == pytest.approx(d_full[nearest] / k, abs=1e-3)
            checked += 1
    assert checked >= 6


def test_training_and_the_learned_matcher_cut_the_same_downsampled_inputs(seed5_cache, monkeypatch):
    """At a factor of 2 the training samples and the pipeline's learned matcher feed
    disparity_inputs the same downsampled frame, the same downsampled event positions and the
    same feature positions (the matcher from full-resolution ones)."""
    import evvo.frontend.disparity_learned as matcher_module
    import evvo.tools.train.disparity as train_module
    from evvo.config import EvvoConfig
    from evvo.sequence.m3ed import Sequence
    from evvo.tools.train.disparity import build_samples

    k = 2
    cfg = _seed5_config(seed5_cache, downsample=k, shift_px=0)
    path = cfg.data.simulated("disp")[0]
    calls = []
    real = matcher_module.disparity_inputs

    def spy(image, xy, t_us, p, t0_us, t1_us, uv, *args, **kwargs):
        calls.append((image.copy(), np.asarray(xy, np.float64), t1_us, np.asarray(uv).copy()))
        return real(image, xy, t_us, p, t0_us, t1_us, uv, *args, **kwargs)

    monkeypatch.setattr(train_module, "disparity_inputs", spy)
    monkeypatch.setattr(matcher_module, "disparity_inputs", spy)
    build_samples(path, cfg, np.random.default_rng(0))
    image_t, xy_t, t_us, uv_t = calls[0]
    config = EvvoConfig()
    config.disparity.learned_downsample = k
    config.disparity.learned_refine = False  # the coarse pass alone: the one trained here
    with Sequence.open(path) as seq:
        rect = seq.rectification()
        frames = seq.frames(config.data.frame_camera)
        frame = frames[int(np.flatnonzero(frames.ts_us == t_us)[0])]
        matcher = matcher_module.LearnedMatcher(seq, config, rect)
        matcher(frame, (uv_t + 0.5) * k - 0.5)  # the same features at full resolution
    image_m, xy_m, _, uv_m = calls[-1]
    np.testing.assert_array_equal(image_m, image_t)
    np.testing.assert_allclose(uv_m, uv_t, atol=1e-9)
    assert xy_m.shape == xy_t.shape
    np.testing.assert_allclose(xy_m, xy_t, atol=1e-4)  # the matcher keeps float32


def test_committed_fine_tuning_config_is_valid():
    """The committed weights: configs/train_disparity_cpu.yaml (GT tracks, kept as
    disparity_cpu_tracks.pt), then this fine-tuning with Harris corners."""
    from pathlib import Path

    from evvo.tools.train.disparity import _init_weights, load_train_config

    root = Path(__file__).resolve().parents[3]
    first = load_train_config(root / "configs" / "train_disparity_cpu.yaml")
    cfg = load_train_config(root / "configs" / "train_disparity_corners_cpu.yaml")
    assert cfg.data.corners_per_frame == 12 and cfg.data.seeds == first.data.seeds
    assert cfg.init_checkpoint == Path("frontend/weights/disparity_cpu_tracks.pt")
    cfg.init_checkpoint = root / cfg.init_checkpoint
    assert _init_weights(cfg).peak_prior  # the first stage's weights fit this config


def test_uncertainty_head_trains_alone_on_frozen_weights(tmp_path):
    """Stage 3: only the error-scale head trains (Laplace NLL); every other weight stays the
    init checkpoint's; validation says how the scale ranks the errors; the pipeline's matcher
    gives sigma = learned_sigma_scale * sqrt(2) * b."""
    from evvo.tools.train.checkpoints import save_checkpoint
    from evvo.tools.train.disparity import (
        FORMAT,
        TrainDisparityConfig,
        load_disparity,
        train_disparity,
    )

    torch.manual_seed(0)
    init = DisparityNet.from_preset("cpu", peak_prior=True)
    init_path = tmp_path / "init.pt"
    save_checkpoint(
        init_path, init, None, TrainDisparityConfig(peak_prior=True), 0, {}, None, FORMAT
    )
    data = {"preset": "tiny", "duration_s": 0.5, "seeds": [3, 4], "speeds": [2.0]}
    cfg = TrainDisparityConfig.model_validate(
        {
            "data": {**data, "cache_dir": str(tmp_path / "cache")},
            "peak_prior": True,
            "init_checkpoint": init_path,
            "uncertainty": True,
            "train_only_uncertainty": True,
            "iterations": 60,
            "batch_frames": 2,
            "lr": 3e-3,
            "log_every": 1,
        }
    )
    summary = train_disparity(cfg, tmp_path / "run")
    rows = (tmp_path / "run" / "metrics.csv").read_text().split()[1:]
    nll = [float(r.split(",")[1]) for r in rows]
    assert np.mean(nll[-10:]) < np.mean(nll[:10]) - 0.1
    assert set(summary["validation"]["uncertainty"]) >= {"spearman", "mean_scale_px", "kept_50"}
    net = load_disparity(tmp_path / "run" / "disparity.pt")
    trained = net.state_dict()
    for name, value in init.state_dict().items():  # frozen, batch-norm statistics included
        torch.testing.assert_close(trained[name], value, msg=name)
    t, s = torch.rand(5, 3, 31, 31), torch.rand(5, 10, STRIP, 31)
    d, scale = net.predict(t, s)
    assert d.shape == scale.shape == (5,) and (scale > 0).all()
    torch.testing.assert_close(net(t, s), d)
    assert DisparityNet.from_preset("cpu").eval().predict(t, s)[1] is None


def test_head_only_training_needs_an_init_checkpoint_with_the_head_on():
    from pydantic import ValidationError

    from evvo.tools.train.disparity import TrainDisparityConfig

    with pytest.raises(ValidationError, match="train_only_uncertainty"):
        TrainDisparityConfig(uncertainty=True, train_only_uncertainty=True)
    with pytest.raises(ValidationError, match="train_only_uncertainty"):
        TrainDisparityConfig(train_only_uncertainty=True, init_checkpoint="x.pt")


def test_committed_uncertainty_config_is_valid():
    """Stage 3 (frontend/weights/disparity_cpu.md): the error-scale head alone, on the stage-2
    weights, from sequences neither earlier stage trained on; the committed weights have it."""
    from pathlib import Path

    from evvo.tools.train.checkpoints import read_checkpoint
    from evvo.tools.train.disparity import FORMAT, load_train_config

    root = Path(__file__).resolve().parents[3]
    second = load_train_config(root / "configs" / "train_disparity_corners_cpu.yaml")
    cfg = load_train_config(root / "configs" / "train_disparity_uncertainty_cpu.yaml")
    assert cfg.uncertainty and cfg.train_only_uncertainty
    assert cfg.init_checkpoint == Path("runs/train_disparity_corners_cpu/disparity.pt")
    assert not set(cfg.data.seeds) & set(second.data.seeds)
    for key in ("preset", "peak_prior", "num_bins", "window_us", "d_min"):
        assert getattr(cfg, key) == getattr(second, key), key
    committed = read_checkpoint(root / "frontend/weights/disparity_cpu.pt", FORMAT, "disparity")
    assert committed["config"]["uncertainty"] and committed["config"]["data"]["seeds"] == (
        cfg.data.seeds
    )


def test_uncertainty_head_never_changes_the_disparity():
    """The head reads a detached copy of the fused vector: its loss moves no other weight, and
    its scale stays within [0.1, 150] px."""
    torch.manual_seed(0)
    net = DisparityNet.from_preset("cpu", peak_prior=True, uncertainty=True).train()
    torch.nn.init.normal_(net.log_scale[-1].weight, std=0.1)  # a head that reacts to its input
    _, scale = net.predict(torch.rand(6, 3, 31, 31), torch.rand(6, 10, STRIP, 31))
    torch.log(scale).sum().backward()
    for name, param in net.named_parameters():
        if name.startswith("log_scale."):
            continue
        assert param.grad is None or not param.grad.any(), name
    assert net.log_scale[-1].weight.grad.abs().sum() > 0
    assert (scale >= 0.1 - 1e-6).all() and (scale <= 150).all()


def test_committed_m3ed_fine_tuning_config_is_valid():
    """frontend/weights/disparity_cpu_m3ed.pt: the committed network fine-tuned on
    m3ed-preset pairs downsampled 3x, from seeds no other stage and no benchmark used."""
    from pathlib import Path

    from evvo.frontend.weights import DEFAULT_DISPARITY, DEFAULT_DISPARITY_BY_FACTOR
    from evvo.tools.bench.pipeline import SEEDS
    from evvo.tools.train.checkpoints import read_checkpoint
    from evvo.tools.train.disparity import FORMAT, _init_weights, load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_m3ed_cpu.yaml")
    assert cfg.data.preset == "m3ed" and cfg.downsample == 3 and cfg.uncertainty
    assert cfg.init_checkpoint == Path("frontend/weights/disparity_cpu.pt")
    earlier = set()
    for name in ("cpu", "corners_cpu", "uncertainty_cpu"):
        earlier |= set(
            load_train_config(root / "configs" / f"train_disparity_{name}.yaml").data.seeds
        )
    benchmarks = set(SEEDS) | DOCS_SEEDS
    assert not set(cfg.data.seeds) & (earlier | benchmarks)
    cfg.init_checkpoint = root / cfg.init_checkpoint
    assert _init_weights(cfg).trained_downsample == 1  # it starts from the demo-scale weights
    committed = read_checkpoint(DEFAULT_DISPARITY_BY_FACTOR[("cpu", 3)], FORMAT, "disparity")
    assert committed["config"]["downsample"] == 3
    assert committed["config"]["data"]["seeds"] == cfg.data.seeds
    assert DEFAULT_DISPARITY["cpu"] != DEFAULT_DISPARITY_BY_FACTOR[("cpu", 3)]


def test_committed_demo_more_data_config_is_valid():
    """configs/train_disparity_demo_more_cpu.yaml: the committed demo network on the stage 1-2
    sequences plus 21 new ones that no other training and no benchmark uses, the stage 1-2
    held-out sequence (seed 159 at speed 2) held out again."""
    from pathlib import Path

    from evvo.frontend.weights import DEFAULT_DISPARITY
    from evvo.tools.bench.disparity import SEEDS as DISPARITY_SEEDS
    from evvo.tools.bench.pipeline import SEEDS
    from evvo.tools.bench.tracking import SEEDS as TRACKING_SEEDS
    from evvo.tools.train.checkpoints import read_checkpoint
    from evvo.tools.train.disparity import FORMAT, load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_demo_more_cpu.yaml")
    stage2 = load_train_config(root / "configs" / "train_disparity_corners_cpu.yaml")
    assert cfg.init_checkpoint == Path("frontend/weights/disparity_cpu.pt") and cfg.uncertainty
    assert cfg.data.preset == "demo" and cfg.data.speeds == stage2.data.speeds
    assert cfg.data.seeds[:19] == stage2.data.seeds[:19]
    speed = cfg.data.speeds[(len(cfg.data.seeds) - 1) % len(cfg.data.speeds)]
    assert cfg.data.seeds[-1] == stage2.data.seeds[-1] == 159 and speed == 2.0
    new = set(cfg.data.seeds) - set(stage2.data.seeds)
    others = set()
    for name in ("uncertainty_cpu", "m3ed_cpu", "m3ed_refine_cpu"):
        others |= set(
            load_train_config(root / "configs" / f"train_disparity_{name}.yaml").data.seeds
        )
    benchmarks = set(SEEDS) | set(DISPARITY_SEEDS) | set(TRACKING_SEEDS) | DOCS_SEEDS
    assert len(new) == 21 and not new & (others | benchmarks)
    committed = read_checkpoint(DEFAULT_DISPARITY["cpu"], FORMAT, "disparity")
    assert committed["config"]["data"]["seeds"] == cfg.data.seeds  # the default at 1x


def test_refining_samples_put_the_gt_disparity_near_the_trained_centre(seed5_cache, monkeypatch):
    """With ``refine_centre_px`` each strip starts at max(0, d - centre + u), u uniform in
    [-jitter, jitter] per sample, for the GT disparity d of the track, and the target is d
    from that start."""
    import evvo.tools.train.disparity as train_module
    from evvo.sequence.m3ed import Sequence
    from evvo.sequence.tracks_gt import TracksGroundTruth
    from evvo.tools.evaluate.disparity import gt_disparity_samples
    from evvo.tools.train.disparity import build_samples

    centre, jitter = 2.0, 1.0  # the seed-5 scene lies at 2-4 px
    cfg = _seed5_config(seed5_cache, refine_centre_px=centre, refine_jitter_px=jitter)
    path = cfg.data.simulated("disp")[0]
    calls = []
    real = train_module.disparity_inputs

    def spy(*args, **kwargs):  # (t1_us, feature positions, d_min per feature)
        uv = np.asarray(args[6]).copy()
        calls.append((args[5], uv, np.broadcast_to(args[9], (len(uv),)).copy()))
        return real(*args, **kwargs)

    monkeypatch.setattr(train_module, "disparity_inputs", spy)
    samples = build_samples(path, cfg, np.random.default_rng(0))
    with Sequence.open(path) as seq:
        by_time = gt_disparity_samples(
            TracksGroundTruth(seq.paths.tracks_gt), seq.frames("ovc/left").ts_us
        )
    gt, d_min = [], []
    for t, uv, start in calls:
        uv_all, d_all = by_time[t]
        nearest = np.argmin(np.linalg.norm(uv_all[None] - uv[:, None], axis=2), axis=1)
        assert np.allclose(uv_all[nearest], uv)
        gt.append(d_all[nearest])
        d_min.append(start)
    gt, d_min = np.concatenate(gt), np.concatenate(d_min)
    assert len(gt) > 20 and (d_min > 0).any() and d_min.min() >= 0
    np.testing.assert_allclose(samples.target, gt - d_min, atol=1e-4)
    away = d_min > 0  # not clipped at the image's own disparity 0
    u = d_min[away] - (gt[away] - centre)
    assert np.all(np.abs(u) <= jitter + 1e-6) and u.std() > 0.5 * jitter / np.sqrt(3)
    assert np.allclose(d_min[~away], 0) and np.all(gt[~away] - centre - jitter <= 1e-6)


def test_training_and_the_refining_pass_cut_the_same_inputs(seed5_cache, monkeypatch, tmp_path):
    """Without jitter or shift, a refining sample and the matcher's refining pass (the coarse
    answer stubbed to the GT disparity) feed disparity_inputs the same full-resolution frame,
    events, feature positions and strip starts."""
    import evvo.frontend.disparity_learned as matcher_module
    import evvo.tools.train.disparity as train_module
    from evvo.config import EvvoConfig
    from evvo.sequence.m3ed import Sequence
    from evvo.tools.train.checkpoints import save_checkpoint
    from evvo.tools.train.disparity import FORMAT, TrainDisparityConfig, build_samples

    centre = 2.0
    cfg = _seed5_config(seed5_cache, refine_centre_px=centre, refine_jitter_px=0.0, shift_px=0)
    path = cfg.data.simulated("disp")[0]
    calls = []
    real = matcher_module.disparity_inputs

    def spy(image, xy, t_us, p, t0_us, t1_us, uv, axis, sign, d_min, *args, **kwargs):
        start = np.broadcast_to(d_min, (len(uv),)).copy()
        calls.append((image.copy(), np.asarray(xy, np.float64), t1_us, np.array(uv), start))
        return real(image, xy, t_us, p, t0_us, t1_us, uv, axis, sign, d_min, *args, **kwargs)

    monkeypatch.setattr(train_module, "disparity_inputs", spy)
    monkeypatch.setattr(matcher_module, "disparity_inputs", spy)
    samples = build_samples(path, cfg, np.random.default_rng(0))
    image_t, xy_t, t_us, uv_t, start_t = calls[0]
    gt = samples.target[: len(uv_t)].astype(np.float64) + start_t
    refiner = tmp_path / "refine.pt"
    net_cfg = TrainDisparityConfig(peak_prior=True, refine_centre_px=centre, refine_jitter_px=0)
    net = DisparityNet.from_preset("cpu", peak_prior=True)
    save_checkpoint(refiner, net, None, net_cfg, 0, {}, None, FORMAT)
    config = EvvoConfig()
    config.disparity.learned_downsample = 2  # a coarse pass, then the refining one
    config.disparity.refine_checkpoint = refiner
    with Sequence.open(path) as seq:
        rect = seq.rectification()
        frames = seq.frames(config.data.frame_camera)
        frame = frames[int(np.flatnonzero(frames.ts_us == t_us)[0])]
        matcher = matcher_module.LearnedMatcher(seq, config, rect)
        assert matcher.refine_net is not None
        answer = torch.from_numpy(gt / 2 - matcher.d_min).float()  # the coarse pass: exact
        matcher.net.predict = lambda template, strip: (answer, None)
        matcher(frame, uv_t)
    image_m, xy_m, _, uv_m, start_m = calls[-1]
    np.testing.assert_array_equal(image_m, image_t)
    np.testing.assert_allclose(uv_m, uv_t, atol=1e-9)
    np.testing.assert_array_equal(xy_m, xy_t)
    np.testing.assert_allclose(start_m, start_t, atol=1e-5)


def test_refine_centre_must_leave_the_jitter_inside_the_range():
    from evvo.tools.train.disparity import TrainDisparityConfig

    with pytest.raises(ValueError, match="below 30"):
        TrainDisparityConfig(refine_centre_px=26.0, refine_jitter_px=6.0)
    with pytest.raises(ValueError, match="d_min 0"):
        TrainDisparityConfig(refine_centre_px=15.0, d_min=2.0)
    with pytest.raises(ValueError, match="full resolution"):
        TrainDisparityConfig(refine_centre_px=15.0, downsample=3)
    assert TrainDisparityConfig(refine_centre_px=15.0).refine_jitter_px == 6.0


def test_committed_refine_config_is_valid():
    """configs/train_disparity_m3ed_refine_cpu.yaml: full resolution, strips centred on the
    GT disparity, the m3ed training seeds (no benchmark's)."""
    from pathlib import Path

    from evvo.frontend.weights import DEFAULT_DISPARITY_REFINE
    from evvo.tools.bench.pipeline import SEEDS
    from evvo.tools.train.checkpoints import read_checkpoint
    from evvo.tools.train.disparity import FORMAT, _init_weights, load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_m3ed_refine_cpu.yaml")
    coarse = load_train_config(root / "configs" / "train_disparity_m3ed_cpu.yaml")
    assert cfg.data.preset == "m3ed" and cfg.downsample == 1 and cfg.uncertainty
    assert cfg.refine_centre_px is not None and cfg.data.seeds == coarse.data.seeds
    assert not set(cfg.data.seeds) & (set(SEEDS) | DOCS_SEEDS)
    cfg.init_checkpoint = root / cfg.init_checkpoint
    assert _init_weights(cfg).trained_refine_centre_px is None  # from a coarse network
    committed = read_checkpoint(DEFAULT_DISPARITY_REFINE["cpu"], FORMAT, "disparity")["config"]
    assert committed["refine_centre_px"] == cfg.refine_centre_px and committed["downsample"] == 1
    assert committed["window_us"] == 20_000 and committed["data"]["seeds"] == cfg.data.seeds


def test_a_refining_checkpoint_keeps_its_centre_and_resumes_only_as_one(tmp_path):
    from evvo.errors import ConfigError
    from evvo.tools.train.checkpoints import save_checkpoint
    from evvo.tools.train.disparity import (
        FORMAT,
        TrainDisparityConfig,
        load_disparity,
        train_disparity,
    )

    cfg = TrainDisparityConfig(peak_prior=True, refine_centre_px=15.0)
    path = tmp_path / "refine.pt"
    net = DisparityNet.from_preset("cpu", peak_prior=True)
    opt = torch.optim.Adam(net.parameters())  # a checkpoint to resume from, not final weights
    save_checkpoint(path, net, opt, cfg, 0, {}, None, FORMAT)
    assert load_disparity(path).trained_refine_centre_px == 15.0
    with pytest.raises(ConfigError, match="refine_centre_px=15.0"):  # before any data is built
        train_disparity(TrainDisparityConfig(peak_prior=True), tmp_path / "run", resume=path)


def test_near_objects_fine_tuning_config_is_valid():
    """configs/train_disparity_m3ed_near_cpu.yaml (tried, not kept): the M3ED network on scenes
    with near objects, from seeds no other disparity stage and no pipeline benchmark or
    documented run uses."""
    from pathlib import Path

    from evvo.tools.bench.pipeline import SEEDS
    from evvo.tools.train.disparity import load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_m3ed_near_cpu.yaml")
    assert cfg.init_checkpoint == Path("frontend/weights/disparity_cpu_m3ed.pt")
    assert (root / cfg.init_checkpoint).is_file()
    assert cfg.data.preset == "m3ed" and cfg.downsample == 3 and cfg.data.near_objects == 2
    others = set()
    for path in (root / "configs").glob("train_disparity_*.yaml"):
        if path.name != "train_disparity_m3ed_near_cpu.yaml":
            others |= set(load_train_config(path).data.seeds)
    assert not set(cfg.data.seeds) & (others | set(SEEDS) | DOCS_SEEDS)


def test_resuming_midway_matches_an_uninterrupted_run(tmp_path):
    """Two iterations, then two more from their last.pt: the weights of four in one go, bit for
    bit, each iteration once in metrics.csv; a checkpoint trained with other settings or past
    the config's iterations, or final weights, is refused before any data is built."""
    from evvo.errors import ConfigError
    from evvo.tools.train.disparity import TrainDisparityConfig, train_disparity

    data = {"preset": "tiny", "duration_s": 0.5, "seeds": [3, 4], "speeds": [2.0]}
    cfg = TrainDisparityConfig.model_validate(
        {
            "data": {**data, "cache_dir": str(tmp_path / "cache")},
            "iterations": 4,
            "batch_frames": 2,
            "log_every": 1,
            "checkpoint_every": 2,
            "threads": 1,
        }
    )
    full = tmp_path / "full"
    train_disparity(cfg, full)
    weights = torch.load(full / "disparity.pt", weights_only=False)["model"]
    train_disparity(cfg.model_copy(update={"iterations": 2}), tmp_path / "part")
    part = tmp_path / "part" / "last.pt"
    part_wall = torch.load(part, weights_only=False)["wall_s"]
    summary = train_disparity(cfg, full, resume=part)  # over the full run's metrics rows 2, 3
    again = torch.load(full / "disparity.pt", weights_only=False)["model"]
    assert weights.keys() == again.keys()
    assert all(torch.equal(weights[k], again[k]) for k in weights)
    rows = (full / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]
    assert summary["wall_s"] > part_wall > 0
    with pytest.raises(ConfigError, match=r"lr=0\.001 \(the config says 0\.01\)"):
        train_disparity(cfg.model_copy(update={"lr": 0.01}), tmp_path / "x", resume=part)
    with pytest.raises(ConfigError, match="iteration 2, past the config's iterations: 1"):
        train_disparity(cfg.model_copy(update={"iterations": 1}), tmp_path / "x", resume=part)
    with pytest.raises(ConfigError, match="final weights"):
        train_disparity(cfg, tmp_path / "x", resume=full / "disparity.pt")
    assert not (tmp_path / "x").exists()


def test_training_data_needs_a_seed(tmp_path):
    from evvo.errors import ConfigError
    from evvo.tools.train.disparity import load_train_config

    path = tmp_path / "bad.yaml"
    for text, key in (
        ("data: {seeds: []}\n", "data.seeds"),
        ("data: {speeds: []}\n", "data.speeds"),
        ("data: {preset: foo}\n", "data.preset"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=f"config key '{key}'"):
            load_train_config(path)


def test_the_relative_l1_weighs_a_small_disparitys_error_as_its_depth_error():
    """relative_floor_px: the same 1 px error costs more on a 2 px (far) disparity than on a
    20 px (near) one; the reported L1 stays plain px."""
    import torch

    from evvo.tools.train.disparity import _Loss

    class Fixed(torch.nn.Module):
        def __init__(self, out):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.out = out

        def predict(self, template, strip, groups):
            return self.out + 0 * self.w, None

    target = torch.tensor([2.0, 20.0])
    far_off = Fixed(torch.tensor([3.0, 20.0]))  # 1 px off on the far point
    near_off = Fixed(torch.tensor([2.0, 21.0]))  # 1 px off on the near point
    none = torch.zeros(2)
    for net in (far_off, near_off):
        fit, l1 = _Loss(net, 0.0)(none, none, target, none, none)
        assert float(fit.detach()) == float(l1.detach()) == 0.5
    relative = {"relative_floor_px": 1.0}
    fit_far, l1_far = _Loss(far_off, 0.0, **relative)(none, none, target, none, none)
    fit_near, _ = _Loss(near_off, 0.0, **relative)(none, none, target, none, none)
    assert float(l1_far.detach()) == 0.5
    # weights 1/2 and 1/20, normalised to mean 1: 20/11 and 2/11
    assert float(fit_far.detach()) == pytest.approx(10 / 11) and float(
        fit_near.detach()
    ) == pytest.approx(1 / 11)
    # a crop shifted by k = -1 shows the far point at target 2 - 1: still weighted as 2 px
    shifted = Fixed(torch.tensor([2.0, 20.0]))  # 1 px off the shifted target 1
    fit, _ = _Loss(shifted, 0.0, **relative)(
        none, none, torch.tensor([1.0, 20.0]), none, torch.tensor([1.0, 0.0])
    )
    assert float(fit.detach()) == pytest.approx(10 / 11)


def test_a_fine_tune_may_move_the_strip_start_but_not_under_a_frozen_network():
    """configs/train_disparity_demo_low_strip_cpu.yaml starts the demo network's strip 4 px
    below zero disparity, on the demo network's own data; a frozen network cannot move it."""
    from pathlib import Path

    from pydantic import ValidationError

    from evvo.errors import ConfigError
    from evvo.tools.train.disparity import TrainDisparityConfig, _init_weights, load_train_config

    root = Path(__file__).resolve().parents[3]
    cfg = load_train_config(root / "configs" / "train_disparity_demo_low_strip_cpu.yaml")
    demo = load_train_config(root / "configs" / "train_disparity_demo_more_cpu.yaml")
    assert cfg.d_min == -4.0 and demo.d_min == 0.0
    assert cfg.data == demo.data  # the data the demo network was trained on
    assert _init_weights(cfg).trained_d_min == 0.0  # from the d_min 0 weights: allowed
    frozen = cfg.model_copy(update={"train_only_uncertainty": True})
    with pytest.raises(ConfigError, match="trained with d_min=0.0, the config says -4.0"):
        _init_weights(frozen)
    with pytest.raises(ValidationError, match="d_min must be at least -29"):
        TrainDisparityConfig(d_min=-30)
