"""Sequence names: ``m3ed/<name>`` under a data root, or a path to a ``*_data.h5`` file."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from evvo.errors import SequenceError

DATA_ROOT_ENV = "EVVO_DATA_ROOT"
M3ED_PREFIX = "m3ed/"
DATA_SUFFIX = "_data.h5"


@dataclass(frozen=True)
class SequencePaths:
    """The files of one sequence in M3ED's download layout (GT files may not exist)."""

    name: str
    data: Path
    pose_gt: Path
    depth_gt: Path
    tracks_gt: Path


def default_data_root(data_root: Path | str | None = None) -> Path:
    """``data_root``, else ``$EVVO_DATA_ROOT``, else ``./data``."""
    if data_root is not None:
        return Path(data_root)
    env = os.environ.get(DATA_ROOT_ENV)
    return Path(env) if env else Path("data")


def paths_for(data_file: Path) -> SequencePaths:
    """The GT files expected beside a ``<name>_data.h5`` file."""
    name = data_file.name[: -len(DATA_SUFFIX)]
    folder = data_file.parent
    return SequencePaths(
        name=name,
        data=data_file,
        pose_gt=folder / f"{name}_pose_gt.h5",
        depth_gt=folder / f"{name}_depth_gt.h5",
        tracks_gt=folder / f"{name}_tracks_gt.h5",
    )


def resolve_sequence(spec: str, data_root: Path | str | None = None) -> SequencePaths:
    """Resolve a ``--sequence`` argument to file paths; the data file must exist.

    Accepted forms: ``m3ed/<name>`` (``<root>/<name>/<name>_data.h5``), a path to a
    ``*_data.h5`` file, or a sequence folder holding ``<folder name>_data.h5``.
    """
    spec = spec.strip()
    if spec.startswith(M3ED_PREFIX):
        name = spec[len(M3ED_PREFIX) :].strip("/")
        if not name or "/" in name:
            raise SequenceError(f"sequence '{spec}': expected m3ed/<name>")
        root = default_data_root(data_root)
        data_file = root / name / f"{name}{DATA_SUFFIX}"
        if not data_file.is_file():
            raise SequenceError(
                f"sequence '{spec}': {data_file} not found (data root {root}; set --data-root "
                f"or {DATA_ROOT_ENV})"
            )
        return paths_for(data_file)
    path = Path(spec)
    if path.is_dir() and path.name.endswith(DATA_SUFFIX):
        raise SequenceError(f"sequence '{spec}': {path} is a directory, not an HDF5 file")
    if path.is_dir():
        path = path / f"{path.resolve().name}{DATA_SUFFIX}"
    if not path.name.endswith(DATA_SUFFIX):
        raise SequenceError(
            f"sequence '{spec}': expected m3ed/<name> or a path to a *{DATA_SUFFIX} file"
        )
    if not path.is_file():
        raise SequenceError(f"sequence '{spec}': {path} not found")
    return paths_for(path)
