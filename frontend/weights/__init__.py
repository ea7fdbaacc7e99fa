"""Committed network weights and the one place they are loaded from.

``tracker_cpu.pt`` is produced by ``evvo train tracker --config configs/train_tracker_cpu.yaml``
and ``disparity_cpu.pt`` in three stages: ``evvo train disparity --config
configs/train_disparity_cpu.yaml`` (GT tracks; kept as ``disparity_cpu_tracks.pt``), then
``--config configs/train_disparity_corners_cpu.yaml`` (fine-tuning with Harris corners), then
``--config configs/train_disparity_uncertainty_cpu.yaml`` (the uncertainty head alone);
``disparity_cpu_m3ed.pt`` is that network fine-tuned on M3ED-resolution pairs downsampled 3x
(``--config configs/train_disparity_m3ed_cpu.yaml``). Their commands, data seeds, wall times and
metrics are in the ``.md`` files beside them.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from evvo.config import DisparityConfig, NetworkPreset, TrackerConfig
from evvo.errors import ConfigError

log = logging.getLogger(__name__)
WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_TRACKER = {NetworkPreset.cpu: WEIGHTS_DIR / "tracker_cpu.pt"}
DEFAULT_DISPARITY = {NetworkPreset.cpu: WEIGHTS_DIR / "disparity_cpu.pt"}
# the committed disparity weights fine-tuned on a pair downsampled by this factor (the learned
# matcher's downsample_factor: 3 at M3ED's 1280 px); other factors take DEFAULT_DISPARITY's
DEFAULT_DISPARITY_BY_FACTOR = {(NetworkPreset.cpu, 3): WEIGHTS_DIR / "disparity_cpu_m3ed.pt"}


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
    if config.num_threads is not None:  # only once the device is known to be usable
        torch.set_num_threads(config.num_threads)
    return device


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


def tracker_weights_path(config: TrackerConfig) -> Path:
    """The file :func:`load_tracker_weights` loads (``tracker.checkpoint`` or the preset's)."""
    return _weights_path(config, DEFAULT_TRACKER, "tracker")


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
    return _weights_path(config, defaults, "disparity")


def _weights_path(config, defaults: dict, what: str) -> Path:
    path = config.checkpoint or defaults.get(config.preset)
    if path is None or not Path(path).is_file():
        raise ConfigError(
            f"no {what} weights for preset '{config.preset.value}' (looked for {path}); train "
            f"them with evvo train {what} and pass --set {what}.checkpoint=FILE"
        )
    return Path(path)
