"""Loading the committed networks: device and CPU threads come from the tracker config."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from evvo.config import EvvoConfig, TrackMode
from evvo.errors import ConfigError
from evvo.frontend.weights import (
    inference_device,
    load_disparity_weights,
    load_tracker_weights,
    native_bfloat16,
)


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_num_threads_is_applied_when_the_tracker_loads(restore_threads):
    config = EvvoConfig().tracker
    config.num_threads = 1 if torch.get_num_threads() != 1 else 2
    net = load_tracker_weights(config)
    assert torch.get_num_threads() == config.num_threads
    assert {p.device.type for p in net.parameters()} == {"cpu"}


def test_a_bad_device_leaves_the_threads_alone(restore_threads):
    before = torch.get_num_threads()
    config = EvvoConfig().tracker
    config.device, config.num_threads = "cuda:99", before + 1
    with pytest.raises(ConfigError):
        inference_device(config)
    assert torch.get_num_threads() == before


def test_no_num_threads_keeps_what_a_batch_worker_set(restore_threads):
    torch.set_num_threads(1)  # as tools/distributed/executors.py gives a worker its share
    config = EvvoConfig().tracker
    assert config.num_threads is None
    load_tracker_weights(config)
    assert torch.get_num_threads() == 1


def test_disparity_weights_go_to_the_given_device():
    net = load_disparity_weights(EvvoConfig().disparity, torch.device("cpu"))
    assert {p.device.type for p in net.parameters()} == {"cpu"}


def test_the_disparity_weights_follow_the_downsampling_factor(tmp_path):
    """At M3ED's factor (3) the committed weights fine-tuned on pairs downsampled 3x load; at
    any other factor the preset's; an explicit checkpoint wins over both."""
    from evvo.frontend.weights import DEFAULT_DISPARITY, DEFAULT_DISPARITY_BY_FACTOR

    config = EvvoConfig().disparity
    m3ed = DEFAULT_DISPARITY_BY_FACTOR[(config.preset, 3)]
    assert m3ed.is_file() and m3ed != DEFAULT_DISPARITY[config.preset]
    assert load_disparity_weights(config, "cpu", downsample=3).trained_downsample == 3
    for factor in (1, 2, 4):
        assert load_disparity_weights(config, "cpu", downsample=factor).trained_downsample == 1
    config.checkpoint = DEFAULT_DISPARITY[config.preset]
    assert load_disparity_weights(config, "cpu", downsample=3).trained_downsample == 1


def test_the_refining_pass_needs_a_refining_network(tmp_path):
    """A coarse network given as the refining one, or no refining weights at all, is a
    one-line error that says how to turn the pass off."""
    from evvo.frontend.weights import DEFAULT_DISPARITY, load_refine_weights

    config = EvvoConfig().disparity
    config.refine_checkpoint = DEFAULT_DISPARITY[config.preset]
    with pytest.raises(ConfigError, match="not a refining network") as caught:
        load_refine_weights(config)
    assert "\n" not in str(caught.value) and "learned_refine=false" in str(caught.value)
    config.refine_checkpoint = tmp_path / "missing.pt"
    with pytest.raises(ConfigError, match="no refining disparity weights"):
        load_refine_weights(config)
    config.refine_checkpoint = None  # the committed refiner, but not for another window
    assert load_refine_weights(config, window_us=20_000).trained_refine_centre_px == 15.0
    with pytest.raises(ConfigError, match="20000 us event windows"):
        load_refine_weights(config, window_us=10_000)


@pytest.mark.parametrize("device", ["not-a-device", "cuda:99", "mps", "meta"])
def test_an_unusable_device_is_a_one_line_config_error(device):
    if device == "mps" and torch.backends.mps.is_available():
        pytest.skip("this machine has MPS")
    config = EvvoConfig().tracker
    config.device = device
    with pytest.raises(ConfigError, match=f"tracker.device={device}") as caught:
        inference_device(config)
    assert "\n" not in str(caught.value)


def test_the_learned_matcher_puts_its_network_on_the_tracker_device(monkeypatch):
    import evvo.frontend.weights as weights
    from evvo.frontend.disparity_learned import LearnedMatcher

    asked = {}
    real = weights.load_disparity_weights

    def spy(config, device="cpu", downsample=1):
        asked["device"] = device
        return real(config, device, downsample)

    monkeypatch.setattr(weights, "load_disparity_weights", spy)

    class Seq:
        def events(self, camera):
            return None

    LearnedMatcher(Seq(), EvvoConfig(), rect=SimpleNamespace(focal_px=280.0, size=(320, 240)))
    assert asked["device"] == torch.device("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_tracker_runs_on_cuda():
    assert np.isfinite(_tracker_step("float32", device="cuda")).all()


def _tracker_step(precision: str, device: str = "cpu") -> np.ndarray:
    """Two tracks of the committed network after one step on random events, (2, 2) px."""
    from evvo.frontend.tracker import HybridTracker

    config = EvvoConfig().tracker
    config.mode, config.precision, config.device = TrackMode.events, precision, device
    tracker = HybridTracker(load_tracker_weights(config), config, (64, 64))
    frame = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    tracker.add(np.array([0, 1]), np.array([[20.0, 20.0], [40.0, 40.0]]), frame, 0)
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 64, 4000), rng.integers(0, 64, 4000)
    t, p = np.sort(rng.integers(0, 10_000, 4000)), rng.integers(0, 2, 4000)
    tracker.step(x, y, t, p, 0, 10_000)
    return tracker.tracks.uv.copy()


@pytest.mark.skipif(not native_bfloat16("cpu"), reason="needs a CPU with native bfloat16")
def test_bfloat16_tracker_steps_stay_near_float32():
    exact, fast = _tracker_step("float32"), _tracker_step("bfloat16")
    assert fast.dtype == np.float64 and np.isfinite(fast).all()
    assert np.abs(fast - exact).max() < 0.1  # px; ~0.005 px per step on average
    assert not np.array_equal(fast, exact)  # it did run in bfloat16


def test_bfloat16_without_native_support_is_a_one_line_config_error(monkeypatch):
    from evvo.frontend import weights

    monkeypatch.setattr(weights, "native_bfloat16", lambda device: False)
    config = EvvoConfig().tracker
    config.precision = "bfloat16"
    with pytest.raises(ConfigError, match="tracker.precision=bfloat16: no native") as caught:
        inference_device(config)
    assert "\n" not in str(caught.value) and "AVX512-BF16" in str(caught.value)


def test_an_avx512_cpu_without_bf16_has_no_native_bfloat16(monkeypatch):
    """AVX512 alone (Skylake to Ice Lake) emulates bfloat16: only AVX512-BF16, AMX or
    aarch64's BF16 count."""
    from evvo.frontend import weights

    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.setattr(torch.cpu, name, lambda: False, raising=False)
    monkeypatch.setattr(weights, "_cpu_flags", lambda: {"avx512f", "avx512bw", "avx512vl"})
    assert not weights.native_bfloat16("cpu")
    monkeypatch.setattr(weights, "_cpu_flags", lambda: {"fp", "asimd", "bf16"})  # aarch64
    assert weights.native_bfloat16("cpu")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
    monkeypatch.setattr(weights, "_cpu_flags", set)
    assert weights.native_bfloat16("cpu")
    assert not weights.native_bfloat16("meta")  # neither cpu nor cuda
