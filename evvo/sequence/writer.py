"""Writer of M3ED-layout files (``_data.h5``, ``_pose_gt.h5``, ``_depth_gt.h5``).

Used by the simulator, the benchmarks and the tests, so that everything evvo reads was written in
exactly the layout of the official M3ED writer: LZF-compressed events chunked (40000,),
uncompressed uint64 ``ms_map_idx``, frames ``(F, H, W, 1)`` uint8 chunked ``(1, H, W, 1)``,
calibration as datasets with byte strings, and the frame-to-event index maps.
"""

from __future__ import annotations

import datetime
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np

from evvo.errors import SequenceError
from evvo.sequence.calib import CameraCalibration, invert_se3
from evvo.sequence.events import US_PER_MS, EventStream

EVENT_CHUNK = 40_000
FORMAT_VERSION = "evvo-m3ed-1.0"


def write_calibration(group: h5py.Group, calib: CameraCalibration) -> None:
    """``<camera>/calib/*`` as the M3ED writer stores it (strings read back as bytes)."""
    g = group.require_group("calib")
    g.create_dataset("camera_model", data=np.bytes_(calib.camera_model))
    g.create_dataset("distortion_model", data=np.bytes_(calib.distortion_model))
    g.create_dataset("intrinsics", data=np.asarray(calib.intrinsics, dtype=np.float64))
    g.create_dataset("distortion_coeffs", data=np.asarray(calib.distortion, dtype=np.float64))
    g.create_dataset("resolution", data=np.asarray(calib.resolution, dtype=np.int64))
    g.create_dataset("T_to_prophesee_left", data=np.asarray(calib.T_pl_cam, dtype=np.float64))


class EventAppender:
    """Appends sorted event chunks to ``/<camera>/{x,y,t,p}`` and builds ``ms_map_idx``."""

    def __init__(self, group: h5py.Group):
        self._group = group
        spec = {"x": np.uint16, "y": np.uint16, "t": np.int64, "p": np.int8}
        self._ds = {
            key: group.create_dataset(
                key,
                shape=(0,),
                maxshape=(None,),
                dtype=dtype,
                chunks=(EVENT_CHUNK,),
                compression="lzf",
            )
            for key, dtype in spec.items()
        }
        self.num_events = 0
        self._last_t = -1
        self._ms_map: list[np.ndarray] = []
        self._next_ms = 0

    def append(self, x: np.ndarray, y: np.ndarray, t_us: np.ndarray, p: np.ndarray) -> None:
        """Append (N,) events; ``t_us`` sorted and not before the previous chunk."""
        t_us = np.asarray(t_us, dtype=np.int64)
        n = len(t_us)
        if n == 0:
            return
        if not (len(x) == len(y) == len(p) == n):
            raise SequenceError("event chunk: x, y, t, p differ in length")
        if t_us[0] < self._last_t or np.any(np.diff(t_us) < 0):
            raise SequenceError("event chunk: timestamps must be sorted across chunks")
        start = self.num_events
        for key, values in (("x", x), ("y", y), ("t", t_us), ("p", p)):
            ds = self._ds[key]
            ds.resize((start + n,))
            ds[start:] = np.asarray(values, dtype=ds.dtype)
        last_ms = int(t_us[-1]) // US_PER_MS
        if last_ms >= self._next_ms:
            bounds = np.arange(self._next_ms, last_ms + 1, dtype=np.int64) * US_PER_MS
            self._ms_map.append(start + np.searchsorted(t_us, bounds, side="left"))
            self._next_ms = last_ms + 1
        self.num_events += n
        self._last_t = int(t_us[-1])

    def finish(self, until_us: int | None = None) -> None:
        """Write ``ms_map_idx`` (uint64, uncompressed), covering up to ``until_us`` if later."""
        if until_us is not None and until_us // US_PER_MS >= self._next_ms:
            extra = until_us // US_PER_MS + 1 - self._next_ms
            self._ms_map.append(np.full(extra, self.num_events, dtype=np.int64))
            self._next_ms += extra
        ms_map = np.concatenate(self._ms_map) if self._ms_map else np.zeros(0, np.int64)
        self._group.create_dataset("ms_map_idx", data=ms_map.astype(np.uint64))


class M3EDWriter:
    """Writes ``<name>_data.h5``. Use as a context manager; index maps are written on close."""

    def __init__(self, path: Path | str, attrs: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = h5py.File(self.path, "w")
        self.file.attrs["version"] = FORMAT_VERSION
        self.file.attrs["creation_date"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        for key, value in (attrs or {}).items():
            self.file.attrs[key] = value
        self._appenders: dict[str, EventAppender] = {}

    def __enter__(self) -> M3EDWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.file.close()

    def add_event_camera(self, calib: CameraCalibration) -> EventAppender:
        group = self.file.require_group(calib.name)
        write_calibration(group, calib)
        self._appenders[calib.name] = EventAppender(group)
        return self._appenders[calib.name]

    def add_frame_camera(
        self, calib: CameraCalibration, frames: np.ndarray | None = None, channels: int = 1
    ) -> None:
        """Create ``/<camera>/data`` (F, H, W, channels) uint8 (1: grayscale, 3: BGR as
        ``/ovc/rgb``), optionally with a first batch of frames."""
        if channels not in (1, 3):
            raise SequenceError(f"{calib.name}: frames have 1 or 3 channels, not {channels}")
        group = self.file.require_group(calib.name)
        write_calibration(group, calib)
        h, w = calib.height, calib.width
        group.create_dataset(
            "data",
            shape=(0, h, w, channels),
            maxshape=(None, h, w, channels),
            dtype=np.uint8,
            chunks=(1, h, w, channels),
            compression="lzf",
        )
        if frames is not None:
            self.append_frames(calib.name, frames)

    def append_frames(self, camera: str, frames: np.ndarray) -> None:
        """Append uint8 frames to ``/<camera>/data``: (K, H, W) grayscale, (K, H, W, 3) BGR
        (or one frame without K)."""
        ds = self.file[camera]["data"]
        frames = np.asarray(frames)
        if frames.ndim == 2 or (frames.ndim == 3 and ds.shape[3] == 3):
            frames = frames[None]
        if frames.ndim == 3:
            frames = frames[..., None]
        if frames.dtype != np.uint8 or frames.shape[1:] != ds.shape[1:]:
            raise SequenceError(
                f"{camera}: frames {frames.shape} {frames.dtype} do not match {ds.shape[1:]} uint8"
            )
        start = ds.shape[0]
        ds.resize((start + len(frames), *ds.shape[1:]))
        ds[start:] = frames

    def set_frame_times(self, t_us: np.ndarray) -> None:
        self.file.create_dataset("ovc/ts", data=np.asarray(t_us, dtype=np.int64))

    def add_imu(self, t_us: np.ndarray, accel: np.ndarray, omega: np.ndarray, T_pl_imu: np.ndarray):
        g = self.file.require_group("ovc/imu")
        g.create_dataset("ts", data=np.asarray(t_us, dtype=np.int64))
        g.create_dataset("accel", data=np.asarray(accel, dtype=np.float64))
        g.create_dataset("omega", data=np.asarray(omega, dtype=np.float64))
        g.require_group("calib").create_dataset("T_to_prophesee_left", data=T_pl_imu)

    def close(self) -> None:
        until = None
        if "ovc/ts" in self.file and len(self.file["ovc/ts"]):
            until = int(self.file["ovc/ts"][-1])
        for appender in self._appenders.values():
            appender.finish(until)
        if "ovc/ts" in self.file:
            ts = self.file["ovc/ts"][()]
            for side in ("left", "right"):
                name = f"prophesee/{side}"
                if name in self._appenders:
                    idx = event_indices_at(EventStream(self.file[name], name), ts)
                    self.file.create_dataset(f"ovc/ts_map_prophesee_{side}_t", data=idx)
        self.file.close()


def event_indices_at(stream: EventStream, t_us: np.ndarray) -> np.ndarray:
    """(N,) uint64 first event index with ``t >= t_us[i]`` (M3ED's ``ts_map_prophesee_*``)."""
    if len(stream) == 0:
        return np.zeros(len(t_us), np.uint64)
    return np.array([stream.index_at(int(t)) for t in t_us], dtype=np.uint64)


def write_pose_gt(
    path: Path | str,
    t_us: np.ndarray,
    T_world_cam: np.ndarray,
    event_stream: EventStream | None = None,
    depth: np.ndarray | Iterable[np.ndarray] | None = None,
) -> Path:
    """Write a ``_pose_gt.h5`` (or, with ``depth``, a ``_depth_gt.h5``).

    ``depth``: (P, H, W) float32 m, or an iterable of P (H, W) maps written one at a time.

    ``T_world_cam`` (P, 4, 4) are camera-to-world poses, world = camera at the first pose; the file
    stores ``Cn_T_C0`` = inverse, as M3ED does.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    t_us = np.asarray(t_us, dtype=np.int64)
    with h5py.File(path, "w") as f:
        f.attrs["cam_name"] = "/prophesee/left"
        f.create_dataset("Cn_T_C0", data=invert_se3(T_world_cam))
        f.create_dataset("ts", data=t_us)
        if event_stream is not None:
            f.create_dataset("ts_map_prophesee_left", data=event_indices_at(event_stream, t_us))
        if depth is not None:
            maps = iter(depth)
            first = np.asarray(next(maps), dtype=np.float32)
            ds = f.create_dataset(
                "depth/prophesee/left",
                shape=(len(t_us), *first.shape),
                dtype=np.float32,
                chunks=(1, *first.shape),
                compression="lzf",
            )
            ds[0] = first
            for i, depth_map in enumerate(maps, start=1):
                ds[i] = depth_map
    return path
