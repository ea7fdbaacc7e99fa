"""Small h5py helpers that turn HDF5 failures into one-line :class:`SequenceError` messages.

Every message names the file and the HDF5 path, so a user can find the problem with ``h5ls``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from evvo.errors import SequenceError

# Chunk cache per dataset: a few event chunks (40000 x 8 bytes) stay decoded, so
# consecutive time windows that share a boundary chunk decompress it once.
_CACHE_BYTES = 8 * 1024 * 1024
_CACHE_SLOTS = 10007


def open_h5(path: Path | str) -> h5py.File:
    """Open an HDF5 file read-only, or raise a one-line SequenceError (missing, truncated, ...)."""
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: file not found")
    if not path.is_file():
        raise SequenceError(f"{path}: not a file")
    try:
        return h5py.File(path, "r", rdcc_nbytes=_CACHE_BYTES, rdcc_nslots=_CACHE_SLOTS)
    except OSError as err:
        reason = str(err).split("(", 1)[-1].rstrip(")") if "(" in str(err) else str(err)
        raise SequenceError(f"{path}: not a readable HDF5 file ({reason})") from None


def describe(obj: h5py.HLObject, child: str | None = None) -> str:
    """``file.h5:/group/dataset`` (or ``.../child``) for messages."""
    path = obj.name if child is None else f"{obj.name.rstrip('/')}/{child}"
    return f"{Path(obj.file.filename).name}:{path}"


def require_group(parent: h5py.Group, name: str) -> h5py.Group:
    obj = parent.get(name)
    if obj is None:
        raise SequenceError(f"{describe(parent)}: missing group '{name}'")
    if not isinstance(obj, h5py.Group):
        raise SequenceError(f"{describe(parent, name)}: expected a group, found a dataset")
    return obj


def require_dataset(
    parent: h5py.Group,
    name: str,
    kinds: str,
    shape: Sequence[int | None] | None = None,
) -> h5py.Dataset:
    """Fetch a dataset and check its dtype kind and shape.

    Args:
        kinds: accepted numpy dtype kinds, e.g. ``"iu"`` for integers, ``"f"`` for floats,
            ``"S"`` / ``"O"`` for strings.
        shape: expected shape; ``None`` entries match any size.
    """
    obj = parent.get(name)
    if obj is None:
        raise SequenceError(f"{describe(parent)}: missing dataset '{name}'")
    if not isinstance(obj, h5py.Dataset):
        raise SequenceError(f"{describe(parent, name)}: expected a dataset, found a group")
    if obj.dtype.kind not in kinds:
        raise SequenceError(f"{describe(obj)}: unexpected dtype {obj.dtype}")
    if shape is not None:
        ok = len(obj.shape) == len(shape) and all(
            want is None or want == got for want, got in zip(shape, obj.shape, strict=False)
        )
        if not ok:
            want_text = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise SequenceError(f"{describe(obj)}: shape {obj.shape}, expected {want_text}")
    return obj


def read(dataset: h5py.Dataset, selection: slice | tuple | None = None) -> np.ndarray:
    """Read (part of) a dataset; a corrupt chunk gives a SequenceError naming the dataset."""
    try:
        return dataset[()] if selection is None else dataset[selection]
    except (OSError, ValueError, TypeError) as err:
        raise SequenceError(f"{describe(dataset)}: cannot read data ({err})") from None


def read_into(dataset: h5py.Dataset, out: np.ndarray, start: int, stop: int) -> None:
    """Read ``dataset[start:stop]`` into the first ``stop - start`` entries of ``out`` (no copy)."""
    if stop <= start:
        return
    try:
        dataset.read_direct(out, np.s_[start:stop], np.s_[0 : stop - start])
    except (OSError, ValueError, TypeError) as err:
        raise SequenceError(f"{describe(dataset)}: cannot read data ({err})") from None


def read_string(parent: h5py.Group, name: str) -> str:
    """A scalar string dataset or attribute value; M3ED's come back as bytes."""
    obj = require_dataset(parent, name, "SOUa", None)
    return decode(read(obj))


def check_non_decreasing(
    values: np.ndarray, where: str, offset: int = 0, strict: bool = False
) -> None:
    """Raise a SequenceError naming the first index where ``values`` decreases (or repeats)."""
    if len(values) < 2:
        return
    bad = values[1:] <= values[:-1] if strict else values[1:] < values[:-1]
    if np.any(bad):
        first = offset + int(np.argmax(bad)) + 1
        what = "are not strictly increasing" if strict else "decrease"
        raise SequenceError(f"{where}: timestamps {what} at index {first}")


def decode(value: object) -> str:
    if isinstance(value, np.ndarray):
        value = value.item() if value.size == 1 else value.tolist()
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return str(value)
