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


# the wheels that provide cv2 (evvo asks for the headless one; a user may have another)
_OPENCV_DISTRIBUTIONS = (
    "opencv-python-headless",
    "opencv-python",
    "opencv-contrib-python-headless",
    "opencv-contrib-python",
)


def library_versions() -> dict[str, str | None]:
    """Versions of Python, of evvo (with its git commit, :func:`source_commit`) and of the
    libraries that shape the results (KLT, PnP, the smoother, the networks), from the
    installed distributions, so that nothing is imported (None: not installed)."""
    import platform
    import sys
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": platform.python_version()}
    out["evvo_commit"] = source_commit()
    for name, module in _LIBRARIES.items():
        dists = _OPENCV_DISTRIBUTIONS if name == "opencv" else (name,)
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


def source_commit() -> str | None:
    """The git commit of the evvo source that runs (``+dirty`` with uncommitted changes), or
    None outside a git checkout (an installed wheel)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5, check=True
        )
        return done.stdout.strip()

    try:
        head = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "") if head else None
