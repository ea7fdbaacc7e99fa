"""The one exception family of evvo; the CLI maps it to exit codes.

Exit codes (documented in ``evvo --help``):

- 0: success
- 1: runtime failure (tracking or optimisation failed, an internal error)
- 2: bad input: a missing or corrupt file, a missing HDF5 dataset, a bad config key or value
"""

from __future__ import annotations


class EvvoError(Exception):
    """Root of every error evvo raises on purpose; ``str(err)`` is one line."""

    exit_code: int = 2


class ConfigError(EvvoError):
    """A configuration file or override is invalid; the message names the key."""


class SequenceError(EvvoError):
    """A sequence file is missing, unreadable or not M3ED-layout; names file and HDF5 path."""


class CalibrationError(SequenceError):
    """Calibration data is missing or inconsistent (bad shape, non-rigid transform, ...)."""


class GroundTruthError(SequenceError):
    """Ground truth is missing or cannot serve the request (e.g. a time outside its range)."""


class OutputError(EvvoError):
    """An output folder or file cannot be written (a file in the way, no permission, a full
    disk), or a run's record cannot be read back; names the path."""


class TrackingError(EvvoError):
    """The frontend could not track (runtime failure)."""

    exit_code = 1


class BackendError(EvvoError):
    """The backend could not estimate a pose (runtime failure)."""

    exit_code = 1


class DistributedError(EvvoError):
    """A rank of a distributed training run, or a cluster task runner, failed (runtime)."""

    exit_code = 1
