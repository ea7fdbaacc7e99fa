"""Output folders of the evaluation commands: checked before the work, written after it.

``eval-tracks``, ``eval-tracks --pipeline`` and ``eval-disparity`` take minutes; a folder that
cannot be written must fail before that work (:func:`prepare_out_dir`), and a write that fails
at the end (a full disk) must be a one-line error, not an internal one (:func:`writing_to`),
after the caller has shown the figures.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from evvo.errors import EvvoError


class OutputError(EvvoError):
    """An output folder or file cannot be written (bad input: exit 2)."""


def prepare_out_dir(out_dir: Path | str | None) -> Path | None:
    """``out_dir`` created (with its parents) and checked writable; None stays None.

    Raises:
        OutputError: it cannot be created (a file in the way, no permission) or written.
    """
    if out_dir is None:
        return None
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder (the output folder)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(
            f"{path}: cannot create the output folder ({err.strerror or err})"
        ) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write into the output folder (permission denied)")
    return path


@contextmanager
def writing_to(out_dir: Path, what: str = "the outputs") -> Iterator[None]:
    """Turns an OSError while writing ``what`` into ``out_dir`` into a one-line
    :class:`OutputError` naming the file."""
    try:
        yield
    except OSError as err:
        where = err.filename or out_dir
        raise OutputError(f"{where}: cannot write {what} ({err.strerror or err})") from None
