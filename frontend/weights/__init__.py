"""Committed network weights and the one place they are loaded from.

``tracker_cpu.pt`` is produced by ``evvo train tracker --config configs/train_tracker_cpu.yaml``
and ``disparity_cpu.pt`` in three stages: ``evvo train disparity --config
configs/train_disparity_cpu.yaml`` (GT tracks; kept as ``disparity_cpu_tracks.pt``), then
``--config configs/train_disparity_corners_cpu.yaml`` (fine-tuning with Harris corners), then
``--config configs/train_disparity_uncertainty_cpu.yaml`` (the uncertainty head alone); their
commands, data seeds, wall times and metrics are in the ``.md`` files beside them.
"""

from __future__ import annotations

from pathlib import Path

from evvo.config import DisparityConfig, NetworkPreset, TrackerConfig
from evvo.errors import ConfigError

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_TRACKER = {NetworkPreset.cpu: WEIGHTS_DIR / "tracker_cpu.pt"}
DEFAULT_DISPARITY = {NetworkPreset.cpu: WEIGHTS_DIR / "disparity_cpu.pt"}


def load_tracker_weights(config: TrackerConfig):
    """The tracker network of ``config.checkpoint``, else the committed weights of its preset."""
    from evvo.frontend.nets.blocks import for_inference
    from evvo.tools.train.tracker import load_tracker

    return for_inference(load_tracker(_weights_path(config, DEFAULT_TRACKER, "tracker")))


def load_disparity_weights(config: DisparityConfig):
    """The disparity network of ``config.checkpoint``, else the committed weights of its
    preset."""
    from evvo.frontend.nets.blocks import for_inference
    from evvo.tools.train.disparity import load_disparity

    return for_inference(load_disparity(_weights_path(config, DEFAULT_DISPARITY, "disparity")))


def _weights_path(config, defaults: dict, what: str) -> Path:
    path = config.checkpoint or defaults.get(config.preset)
    if path is None or not Path(path).is_file():
        raise ConfigError(
            f"no {what} weights for preset '{config.preset.value}' (looked for {path}); train "
            f"them with evvo train {what} and pass --set {what}.checkpoint=FILE"
        )
    return Path(path)
