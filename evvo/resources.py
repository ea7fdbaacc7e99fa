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


# the libraries whose behaviour the figures depend on: distribution name -> import name
_LIBRARIES = {
    "evvo": "evvo",
    "numpy": "numpy",
    "scipy": "scipy",
    "opencv": "cv2",
    "gtsam": "gtsam",
    "torch": "torch",
    "h5py": "h5py",
}


def library_versions() -> dict[str, str | None]:
    """Versions of Python and of the libraries that shape the results (KLT, PnP, the smoother,
    the networks), from the installed distributions, so that nothing is imported (None: not
    installed)."""
    import platform
    import sys
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name, module in _LIBRARIES.items():
        dists = ("opencv-python-headless", "opencv-python") if name == "opencv" else (name,)
        out[name] = None
        for dist in dists:
            try:
                out[name] = version(dist)
                break
            except PackageNotFoundError:
                continue
        if out[name] is None and module in sys.modules:  # e.g. a source build
            out[name] = getattr(sys.modules[module], "__version__", None)
    return out
