"""What a run writes, streamed so memory stays bounded and a crash keeps what was written.

- ``trajectory.tum``: every step's pose (:class:`~evvo.tools.evaluate.trajectory.TumWriter`);
- ``keyframes.tum``: each keyframe's final estimate, written when it leaves the window;
- ``landmarks.ply``: each landmark's final position and its birth (the keyframe time, the
  camera and the undistorted pixel of the track it was made for: ``evvo eval-landmarks`` looks
  its GT point up there), kept in a side file while the run goes on and turned into a binary
  PLY at the end (:data:`LANDMARK_DTYPE`; viewers read x y z and skip the rest).

:func:`output_lock` keeps a second run from writing into the same folder at the same time (the
two would interleave their streamed files). :func:`prepare_out_dir` creates and checks an
output folder before long work, :func:`writing_to` turns a failed write into a one-line
:class:`~evvo.errors.OutputError` (the evaluation and simulation commands use both).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from evvo.errors import ConfigError, OutputError
from evvo.tools.evaluate.trajectory import TumWriter

# the files of a run folder
RUN_INFO = "run.json"  # the run's record: config, counts, timings, status
TRAJECTORY = "trajectory.tum"
KEYFRAMES = "keyframes.tum"
LANDMARKS = "landmarks.ply"

LOCK = ".evvo-run.lock"
# one landmarks.ply vertex: the final world point (m), the birth time (s, as the TUM files), the
# birth camera (an index into the header's "comment cameras:" line) and the undistorted pixel
# there (px, the camera's K)
_LANDMARK_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t_s", "<f8"), ("u", "<f4")]
LANDMARK_DTYPE = np.dtype([*_LANDMARK_FIELDS, ("v", "<f4"), ("camera", "u1")])
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"} | {
    "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
}  # fmt: skip


@contextmanager
def output_lock(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir`` for one run: a lock file with this process's id, removed at the end. A
    folder another live run holds is a one-line :class:`ConfigError`; a lock whose process is
    gone (a run that was killed) is taken over."""
    path = out_dir / LOCK
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            holder = _lock_holder(path)
            if holder is not None:
                raise ConfigError(
                    f"{out_dir}: another evvo run (pid {holder}) is writing there; "
                    f"use another --out, or remove {LOCK} if no run is"
                ) from None
            path.unlink(missing_ok=True)  # its run is gone
            continue
        os.write(fd, f"{os.getpid()}\n".encode())
        os.close(fd)
        break
    else:
        raise ConfigError(f"{out_dir}: cannot take {LOCK}")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _lock_holder(path: Path) -> int | str | None:
    """The live process holding a lock file (its id, or "unknown" while it is being written),
    None when its process is gone."""
    try:
        pid = int(path.read_text().strip())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return "unknown"  # just created, not yet written
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    return pid


class LandmarkSink:
    """Collects landmark estimates; those that leave the window go to disk for good, except
    the ones the backend rejected (``write=False``: only counted, no file). ``cameras``: the
    rig's camera names, in the order the births' camera indices refer to."""

    def __init__(self, path: Path, write: bool = True, cameras=()):
        self.path = path
        self.cameras = list(cameras)
        self._side = path.with_name(path.name + ".partial")
        self._file = self._side.open("wb") if write else None
        if not write:
            path.unlink(missing_ok=True)  # an earlier run's file in this folder is not ours
        self._live: dict[int, np.ndarray] = {}
        self._births: dict[int, tuple[float, int, float, float]] = {}
        self.count = 0

    def update(self, live: dict[int, np.ndarray], rejected=frozenset(), births=None) -> None:
        """``live``: the window's landmarks now; the ones no longer there are final, unless
        ``rejected`` (ids whose estimate the backend says is not final since the last call:
        :meth:`SlidingWindow.take_rejected`; they are dropped). ``births``: id -> (t_us,
        camera name, u, v) of the landmarks made since the last call
        (:meth:`Odometry.take_births`)."""
        for j, (t_us, camera, u, v) in (births or {}).items():
            self._births[j] = (t_us * 1e-6, self._camera_index(camera), u, v)
        gone = {j: self._live.pop(j) for j in [j for j in self._live if j not in live]}
        self._dump({j: p for j, p in gone.items() if j not in rejected})
        self._live.update({j: p.copy() for j, p in live.items()})
        self._births = {j: b for j, b in self._births.items() if j in self._live}

    def close(self) -> Path | None:
        """Write ``landmarks.ply`` (:func:`write_ply_landmarks`); None without a file."""
        self._dump(self._live)
        self._live.clear()
        if self._file is None:
            return None
        self._file.close()
        rows = np.fromfile(self._side, dtype=LANDMARK_DTYPE)
        write_ply_landmarks(self.path, rows, self.cameras)
        self._side.unlink()
        return self.path

    def _camera_index(self, camera: str) -> int:
        if camera not in self.cameras:
            self.cameras.append(camera)
        return self.cameras.index(camera)

    def _dump(self, points: dict[int, np.ndarray]) -> None:
        finite = [j for j, p in points.items() if np.all(np.isfinite(p))]
        if not finite:
            return
        if self._file is not None:
            rows = np.zeros(len(finite), LANDMARK_DTYPE)
            p = np.array([points[j] for j in finite])
            rows["x"], rows["y"], rows["z"] = p[:, 0], p[:, 1], p[:, 2]
            no_birth = (np.nan, 0, np.nan, np.nan)
            birth = [self._births.pop(j, no_birth) for j in finite]
            rows["t_s"], rows["camera"], rows["u"], rows["v"] = zip(*birth, strict=True)
            self._file.write(rows.tobytes())
        self.count += len(finite)


def write_ply_landmarks(path: Path, rows: np.ndarray, cameras) -> Path:
    """A binary little-endian PLY of ``rows`` (:data:`LANDMARK_DTYPE`), the camera names in a
    ``comment cameras:`` line."""
    rows = np.asarray(rows, LANDMARK_DTYPE)
    kinds = {"<f4": "float", "<f8": "double", "|u1": "uchar"}
    properties = "".join(
        f"property {kinds[LANDMARK_DTYPE[name].str]} {name}\n" for name in LANDMARK_DTYPE.names
    )
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment evvo landmarks, world frame = the "
        "left event camera at the first processed time, m; t_s: birth time, s; u v: undistorted "
        "pixel at birth in camera (index into cameras)\n"
        f"comment cameras: {' '.join(cameras)}\nelement vertex {len(rows)}\n{properties}"
        "end_header\n"
    )
    with Path(path).open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())
    return Path(path)


class KeyframeSink:
    """Keyframe poses: written to ``keyframes.tum`` once they leave the window (final;
    ``write=False``: no file)."""

    def __init__(self, path: Path, write: bool = True):
        header = "keyframes: timestamp tx ty tz qx qy qz qw"
        self._writer = TumWriter(path, header) if write else None
        if not write:
            path.unlink(missing_ok=True)  # an earlier run's file in this folder is not ours
        self._pending: dict[int, tuple[int, np.ndarray]] = {}
        self._localised: dict[int, np.ndarray] = {}  # t_us -> the pose written instead

    def localised(self, poses) -> None:
        """Keyframes (:class:`StepPose`, ``is_keyframe``) that the backend made while the run's
        first map waited: the window holds them at the prediction, their pose is the one they
        got once the map came (``Odometry.settled``)."""
        for pose in poses:
            if pose.is_keyframe:
                self._localised[pose.t_us] = pose.T_world_body.copy()

    def update(self, keyframe_times: dict[int, int], poses: dict[int, np.ndarray]) -> None:
        """``poses``: keyframe index -> pose in the window now (times from ``keyframe_times``)."""
        for k in sorted(self._pending):
            if k not in poses:
                self._write(k)
        for k, T in poses.items():
            self._pending[k] = (keyframe_times[k], T.copy())

    def close(self) -> None:
        for k in sorted(self._pending):
            self._write(k)
        if self._writer is not None:
            self._writer.close()

    def _write(self, k: int) -> None:
        t_us, T = self._pending.pop(k)
        T = self._localised.pop(t_us, T)
        if self._writer is not None:
            self._writer.write(t_us * 1e-6, T)


def read_ply_points(path: Path) -> np.ndarray:
    """(N, 3) float32 points of a binary PLY written by :class:`LandmarkSink`."""
    rows, _ = read_ply_landmarks(path)
    return np.column_stack([rows["x"], rows["y"], rows["z"]]).astype(np.float32)


def read_ply_landmarks(path: Path) -> tuple[np.ndarray, list[str]]:
    """(N,) :data:`LANDMARK_DTYPE` rows of a binary little-endian PLY with float x y z (the
    births NaN where the file has none: an older evvo's), and the camera names.

    Raises:
        OutputError: not such a PLY (one line naming the file).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
        end = data.index(b"end_header\n") + len(b"end_header\n")
        header = data[:end].decode("ascii").splitlines()
        if header[0] != "ply" or "binary_little_endian" not in header[1]:
            raise ValueError("not a binary little-endian PLY")
        count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
        fields = [line.split()[1:] for line in header if line.startswith("property ")]
        dtype = np.dtype([(name, _PLY_TYPES[kind]) for kind, name in fields])
        stored = np.frombuffer(data[end : end + count * dtype.itemsize], dtype)
        if len(stored) != count or not {"x", "y", "z"} <= set(dtype.names):
            raise ValueError(f"{count} vertices with x y z expected")
    except (OSError, ValueError, KeyError, IndexError, StopIteration, UnicodeDecodeError) as err:
        raise OutputError(f"{path}: not a landmarks PLY ({err})") from None
    rows = np.zeros(count, LANDMARK_DTYPE)
    rows["t_s"] = rows["u"] = rows["v"] = np.nan
    for name in LANDMARK_DTYPE.names:
        if name in dtype.names:
            rows[name] = stored[name]
    cameras = next((line.split()[2:] for line in header if line.startswith("comment cameras:")), [])
    return rows, cameras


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


def read_run_info(run_dir: Path, need_sequence: bool = True) -> dict:
    """The ``run.json`` of the run folder ``run_dir``, its keys that readers use checked:
    ``sequence`` (a string, required with ``need_sequence``), ``data_root`` (a string or
    null), ``status`` (a string), ``realtime_factor`` (a number or null).

    Raises:
        OutputError: no such folder or file, not JSON, or a key of the wrong type (one line).
    """
    run_dir = Path(run_dir)
    path = run_dir / RUN_INFO
    if not run_dir.is_dir():
        raise OutputError(f"{run_dir}: run folder not found")
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise OutputError(f"{path}: not found (a run folder holds run.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        what = "not valid JSON" if isinstance(err, ValueError) else f"cannot be read ({err})"
        raise OutputError(f"{path}: {what}") from None
    if not isinstance(info, dict):
        raise OutputError(f"{path}: not a run record (no JSON object)")
    if need_sequence and "sequence" not in info:
        raise OutputError(f"{path}: missing key 'sequence'")
    for key, kind, what in (
        ("sequence", str, "a string"),
        ("data_root", str, "a string"),
        ("status", str, "a string"),
        ("realtime_factor", int | float, "a number"),
    ):
        value = info.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, kind)):
            raise OutputError(f"{path}: '{key}' must be {what}")
    return info
