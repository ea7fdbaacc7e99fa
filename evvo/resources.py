"""Resource use of this process."""

from __future__ import annotations

import resource
from pathlib import Path


def peak_rss_mb() -> float:
    """Peak resident memory of this process image, MB.

    On Linux this is ``VmHWM`` of /proc/self/status, which starts afresh at ``exec``;
    ``getrusage``'s ``ru_maxrss`` (used elsewhere) survives ``exec`` and so reports a parent's
    memory for a child started by ``subprocess``.
    """
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
