"""Committed network weights and the one place they are loaded from.

``tracker_cpu.pt`` is produced by ``evvo train tracker --config configs/train_tracker_cpu.yaml``
and ``disparity_cpu.pt`` in three stages: ``evvo train disparity --config
configs/train_disparity_cpu.yaml`` (GT tracks; kept as ``disparity_cpu_tracks.pt``), then
``--config configs/train_disparity_corners_cpu.yaml`` (fine-tuning with Harris corners), then
``--config configs/train_disparity_uncertainty_cpu.yaml`` (the uncertainty head alone);
``disparity_cpu_m3ed.pt`` is that network fine-tuned on M3ED-resolution pairs downsampled 3x
(``--config configs/train_disparity_m3ed_cpu.yaml``), and ``disparity_cpu_refine.pt`` the
network of the refining pass at full resolution
(``--config configs/train_disparity_m3ed_refine_cpu.yaml``); ``disparity_cpu_demo.pt``, the
default at 1x (the demo preset's 320 px), is ``disparity_cpu.pt`` fine-tuned on twice its data
(``--config configs/train_disparity_demo_more_cpu.yaml``), while the M3ED stages start from
``disparity_cpu.pt``. Their commands, data seeds, wall times and metrics are in the ``.md``
files beside them.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import torch

from evvo.config import DisparityConfig, NetworkPreset, Precision, TrackerConfig
from evvo.errors import ConfigError

log = logging.getLogger(__name__)
WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_TRACKER = {NetworkPreset.cpu: WEIGHTS_DIR / "tracker_cpu.pt"}
DEFAULT_DISPARITY = {NetworkPreset.cpu: WEIGHTS_DIR / "disparity_cpu_demo.pt"}
# the committed disparity weights fine-tuned on a pair downsampled by this factor (the learned
# matcher's downsample_factor: 3 at M3ED's 1280 px); other factors take DEFAULT_DISPARITY's
DEFAULT_DISPARITY_BY_FACTOR = {(NetworkPreset.cpu, 3): WEIGHTS_DIR / "disparity_cpu_m3ed.pt"}
# the committed refining networks (full resolution, strip centred on the coarse answer)
DEFAULT_DISPARITY_REFINE = {NetworkPreset.cpu: WEIGHTS_DIR / "disparity_cpu_refine.pt"}


def inference_device(config: TrackerConfig) -> torch.device:
    """The torch device both networks run on (``tracker.device``); then torch's CPU threads
    are set to ``tracker.num_threads`` when it is given (None keeps torch's own: one per core,
    or the share a batch worker was given). A device this torch cannot use is a one-line
    :class:`ConfigError` here, before any weights load, not a failure at the first forward."""
    supported = "evvo takes cpu, cuda, cuda:N, mps"
    try:
        device = torch.device(config.device)
    except (RuntimeError, ValueError) as err:
        raise ConfigError(
            f"tracker.device={config.device}: not a torch device; {supported}"
        ) from err
    checks = {
        "cpu": lambda: True,
        "cuda": torch.cuda.is_available,
        "mps": torch.backends.mps.is_available,
    }
    if device.type not in checks:
        raise ConfigError(f"tracker.device={config.device}: {supported}")
    if not checks[device.type]():
        raise ConfigError(
            f"tracker.device={config.device}: torch cannot use it here ({device.type} "
            f"available: False); {supported}"
        )
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ConfigError(
            f"tracker.device={config.device}: torch sees {torch.cuda.device_count()} CUDA device(s)"
        )
    _check_precision(config, device)
    if config.num_threads is not None:  # only once the device is known to be usable
        torch.set_num_threads(config.num_threads)
    return device


def inference_precision(precision: Precision | str, device: torch.device):
    """A context manager that runs a network's forward in ``precision`` (``tracker.precision``)
    on ``device`` (torch autocast; float32 runs as it is): a new one per call."""
    if Precision(precision) == Precision.float32:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def native_bfloat16(device: torch.device | str) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CPU with AVX512-BF16 or AMX (x86) or
    the BF16 extension (aarch64), a CUDA device of compute capability 8 or more (Ampere on);
    elsewhere torch emulates it, several times slower than float32."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_capability(device)[0] >= 8
    if device.type != "cpu":
        return False
    x86 = any(
        getattr(torch.cpu, name, lambda: False)()
        for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    )
    return x86 or "bf16" in _cpu_flags()


def _cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (Linux; empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags.update(value.split())
    return flags


def _check_precision(config: TrackerConfig, device: torch.device) -> None:
    """bfloat16 where this device computes it natively, else a one-line :class:`ConfigError`
    (emulated bfloat16 is several times slower than float32)."""
    if config.precision == Precision.float32:
        return
    if not native_bfloat16(device):
        needs = {
            "cpu": "a CPU needs AVX512-BF16 or AMX (x86) or BF16 (aarch64)",
            "cuda": "a CUDA device needs compute capability 8.0 or more",
        }.get(device.type, f"evvo runs it on cpu and cuda only, not {device.type}")
        raise ConfigError(
            f"tracker.precision=bfloat16: no native bfloat16 on {device} here ({needs}); use "
            "tracker.precision=float32"
        )


def load_tracker_weights(config: TrackerConfig):
    """The tracker network of ``config.checkpoint``, else the committed weights of its preset,
    on :func:`inference_device`."""
    from evvo.frontend.nets.blocks import for_inference
    from evvo.tools.train.tracker import load_tracker

    device = inference_device(config)
    net = load_tracker(tracker_weights_path(config))
    return for_inference(net).to(device)


def load_disparity_weights(
    config: DisparityConfig, device: torch.device | str = "cpu", downsample: int = 1
):
    """The disparity network of ``config.checkpoint``, else the committed weights of its
    preset for a pair downsampled by ``downsample`` (:data:`DEFAULT_DISPARITY_BY_FACTOR`, else
    :data:`DEFAULT_DISPARITY`), on ``device``."""
    from evvo.frontend.nets.blocks import for_inference
    from evvo.tools.train.disparity import load_disparity

    net = load_disparity(disparity_weights_path(config, downsample))
    return for_inference(net).to(device)


def load_refine_weights(
    config: DisparityConfig, device: torch.device | str = "cpu", window_us: int | None = None
):
    """The refining disparity network (``disparity.refine_checkpoint``, else the preset's
    :data:`DEFAULT_DISPARITY_REFINE`) on ``device``; a one-line :class:`ConfigError` if it was
    not trained to refine (``refine_centre_px``) or on another event window than ``window_us``
    (the coarse network's)."""
    from evvo.frontend.nets.blocks import for_inference
    from evvo.tools.train.disparity import load_disparity

    path = refine_weights_path(config)
    net = load_disparity(path)
    if net.trained_downsample != 1:
        raise ConfigError(
            f"{path} was trained on a pair downsampled {net.trained_downsample}x; the refining "
            "pass looks at full resolution"
        )
    if net.trained_refine_centre_px is None:
        raise ConfigError(
            f"disparity.refine_checkpoint={path}: not a refining network (trained without "
            "refine_centre_px); set disparity.learned_refine=false or give one"
        )
    if window_us is not None and net.trained_window_us != window_us:
        raise ConfigError(
            f"{path} was trained on {net.trained_window_us} us event windows, the coarse "
            f"disparity network on {window_us} us"
        )
    return for_inference(net).to(device)


def refine_weights_path(config: DisparityConfig) -> Path:
    """The file :func:`load_refine_weights` loads (``disparity.refine_checkpoint`` or the
    preset's)."""
    hint = (
        "train them with configs/train_disparity_m3ed_refine_cpu.yaml and pass --set "
        "disparity.refine_checkpoint=FILE, or set disparity.learned_refine=false"
    )
    return _weights_path(
        config.refine_checkpoint,
        DEFAULT_DISPARITY_REFINE,
        config.preset,
        "refining disparity",
        hint,
    )


def refines(config: DisparityConfig, downsample: int) -> bool:
    """Whether the learned matcher runs its refining pass on a pair downsampled by
    ``downsample`` (only a downsampled pair has a finer level to look at)."""
    return config.learned_refine and downsample > 1


def tracker_weights_path(config: TrackerConfig) -> Path:
    """The file :func:`load_tracker_weights` loads (``tracker.checkpoint`` or the preset's)."""
    return _weights_path(config.checkpoint, DEFAULT_TRACKER, config.preset, "tracker")


def disparity_weights_path(config: DisparityConfig, downsample: int = 1) -> Path:
    """The file :func:`load_disparity_weights` loads for a pair downsampled by ``downsample``:
    ``disparity.checkpoint``, else :data:`DEFAULT_DISPARITY_BY_FACTOR`'s file where it exists,
    else the preset's."""
    defaults = DEFAULT_DISPARITY
    by_factor = DEFAULT_DISPARITY_BY_FACTOR.get((config.preset, downsample))
    if by_factor is not None and by_factor.is_file():
        defaults = {config.preset: by_factor}
    elif by_factor is not None and config.checkpoint is None:
        log.warning(
            "%s is missing: the %dx pair gets %s",
            by_factor,
            downsample,
            DEFAULT_DISPARITY.get(config.preset),
        )
    return _weights_path(config.checkpoint, defaults, config.preset, "disparity")


def _weights_path(
    explicit: Path | None, defaults: dict, preset: NetworkPreset, what: str, hint: str | None = None
) -> Path:
    """``explicit`` (the config's checkpoint), else the preset's file in ``defaults``; a
    one-line :class:`ConfigError` if there is none."""
    path = explicit or defaults.get(preset)
    if path is None or not Path(path).is_file():
        hint = hint or f"train them with evvo train {what} and pass --set {what}.checkpoint=FILE"
        raise ConfigError(
            f"no {what} weights for preset '{preset.value}' (looked for {path}); {hint}"
        )
    return Path(path)
