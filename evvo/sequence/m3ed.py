"""An M3ED sequence: lazy access to events, frames, IMU, calibration and ground truth.

Usage::

    with Sequence.open("m3ed/car_urban_day_horse") as seq:
        events = seq.events("prophesee/left")
        for window in events.windows(10_000):
            ...
"""

from __future__ import annotations

import logging
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from evvo.errors import SequenceError
from evvo.sequence import h5
from evvo.sequence.calib import CameraCalibration, invert_se3, read_camera_calibration
from evvo.sequence.events import EventStream
from evvo.sequence.frames import FrameStream, ImuData, read_imu, read_times_us
from evvo.sequence.groundtruth import DepthGroundTruth, PoseGroundTruth, read_pose_gt
from evvo.sequence.naming import SequencePaths, resolve_sequence
from evvo.sequence.rectify import StereoRectification, rectify_pair

log = logging.getLogger(__name__)

EVENT_CAMERAS = ("prophesee/left", "prophesee/right")
FRAME_CAMERAS = ("ovc/left", "ovc/right", "ovc/rgb")
FRAME_TS = "ovc/ts"


class Sequence:
    """One sequence in M3ED's layout. Open with :meth:`open`; use as a context manager."""

    def __init__(
        self, paths: SequencePaths, max_events_per_window: int = 20_000_000, fast_io: bool = True
    ):
        self.paths = paths
        self.name = paths.name
        self.max_events_per_window = max_events_per_window
        self.fast_io = fast_io
        self._file = h5.open_h5(paths.data)
        self._depth: DepthGroundTruth | None = None
        self._event_streams: dict[str, EventStream] = {}
        self._frame_streams: dict[str, FrameStream] = {}
        self._rectifications: dict[tuple[str, str, float], StereoRectification] = {}
        self.event_cameras = [c for c in EVENT_CAMERAS if c in self._file]
        self.frame_cameras = [c for c in FRAME_CAMERAS if c in self._file]
        if "prophesee/left" not in self.event_cameras or not isinstance(
            self._file.get("prophesee/left"), h5py.Group
        ):
            self._file.close()
            raise SequenceError(
                f"{paths.data}: no /prophesee/left group (the reference camera): "
                "not an M3ED data file"
            )

    @classmethod
    def open(
        cls, spec: str | Path, data_root: Path | str | None = None, **kwargs: int | bool
    ) -> Sequence:
        """Open ``m3ed/<name>`` or a path to ``*_data.h5`` (see :func:`resolve_sequence`)."""
        return cls(resolve_sequence(str(spec), data_root), **kwargs)

    def __enter__(self) -> Sequence:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._depth is not None:
            self._depth.close()
        self._file.close()

    # --- file metadata ------------------------------------------------------------------------

    @property
    def attributes(self) -> dict[str, str]:
        """Root attributes (``version``, ``creation_date``, ...) decoded to strings."""
        return {key: h5.decode(value) for key, value in self._file.attrs.items()}

    # --- sensors ------------------------------------------------------------------------------

    @cached_property
    def cameras(self) -> dict[str, CameraCalibration]:
        """Calibration of every camera in the file, keyed by sensor path."""
        return {
            name: read_camera_calibration(h5.require_group(self._file, name), name)
            for name in self.event_cameras + self.frame_cameras
        }

    def calibration(self, camera: str) -> CameraCalibration:
        if camera not in self.cameras:
            raise SequenceError(f"{self.paths.data}: no camera '{camera}' in the file")
        return self.cameras[camera]

    def T_pl_sensor(self, sensor: str) -> np.ndarray:
        """(4, 4) transform of ``sensor`` points into the left event camera (cameras, ovc/imu)."""
        if sensor == "ovc/imu":
            imu = self.imu()
            if imu is None or imu.T_pl_imu is None:
                raise SequenceError(f"{self.paths.data}: no /ovc/imu/calib/T_to_prophesee_left")
            return imu.T_pl_imu
        return self.calibration(sensor).T_pl_cam

    def transform(self, to_sensor: str, from_sensor: str) -> np.ndarray:
        """(4, 4) ``T_to_from``: maps points of ``from_sensor`` into ``to_sensor``."""
        return invert_se3(self.T_pl_sensor(to_sensor)) @ self.T_pl_sensor(from_sensor)

    def events(self, camera: str = "prophesee/left") -> EventStream:
        if camera not in self.event_cameras:
            raise SequenceError(f"{self.paths.data}: missing event camera group '/{camera}'")
        return self._event_stream(camera)

    def _event_stream(self, camera: str) -> EventStream:
        cache = self._event_streams
        if camera not in cache:
            cache[camera] = EventStream(
                self._file[camera], camera, self.max_events_per_window, self.fast_io
            )
        return cache[camera]

    def frames(self, camera: str = "ovc/left") -> FrameStream:
        if camera not in self.frame_cameras:
            raise SequenceError(f"{self.paths.data}: missing frame camera group '/{camera}'")
        cache = self._frame_streams
        if camera not in cache:
            ts = h5.require_dataset(self._file, FRAME_TS, "iuf", (None,))
            stream = FrameStream(self._file[camera], ts, camera)
            calib = self.calibration(camera)
            if (stream.width, stream.height) != calib.resolution:
                raise SequenceError(
                    f"{h5.describe(self._file[camera], 'data')}: frames are {stream.width}x"
                    f"{stream.height} but calib/resolution says {calib.resolution[0]}x"
                    f"{calib.resolution[1]}"
                )
            cache[camera] = stream
        return cache[camera]

    def imu(self) -> ImuData | None:
        """IMU samples, or None when the file has no ``/ovc/imu``."""
        if "ovc/imu" not in self._file:
            return None
        return read_imu(h5.require_group(self._file, "ovc/imu"))

    def is_aligned_rig(
        self, event_camera: str = "prophesee/left", frame_camera: str = "ovc/left"
    ) -> bool:
        """True when the frame camera shares the event camera's optics (DAVIS, beam splitter):
        identity extrinsics and the same intrinsics, distortion and resolution."""
        ev, fr = self.calibration(event_camera), self.calibration(frame_camera)
        return (
            np.allclose(ev.T_this_other(fr), np.eye(4), atol=1e-9)
            and np.allclose(ev.intrinsics, fr.intrinsics)
            and np.allclose(ev.distortion, fr.distortion)
            and ev.resolution == fr.resolution
        )

    def rectification(
        self, event_camera: str = "prophesee/left", frame_camera: str = "ovc/left", alpha: float = 0
    ) -> StereoRectification:
        """The rectified pair, computed once per (cameras, alpha): the stages of a run share it
        and its lazily built remap tables."""
        key = (event_camera, frame_camera, float(alpha))
        if key not in self._rectifications:
            self._rectifications[key] = rectify_pair(
                self.calibration(event_camera), self.calibration(frame_camera), alpha
            )
        return self._rectifications[key]

    # --- ground truth -------------------------------------------------------------------------

    @property
    def has_pose_gt(self) -> bool:
        return self.paths.pose_gt.is_file() or self.paths.depth_gt.is_file()

    @property
    def has_depth_gt(self) -> bool:
        return self.paths.depth_gt.is_file()

    @cached_property
    def pose_gt(self) -> PoseGroundTruth | None:
        """GT poses from ``_pose_gt.h5`` (else ``_depth_gt.h5``); None for test sequences."""
        for path in (self.paths.pose_gt, self.paths.depth_gt):
            if path.is_file():
                return read_pose_gt(path)
        log.info("%s: no pose ground truth beside the data file", self.name)
        return None

    @property
    def depth_gt(self) -> DepthGroundTruth | None:
        if self._depth is None and self.has_depth_gt:
            self._depth = DepthGroundTruth(self.paths.depth_gt)
        return self._depth

    # --- summary ------------------------------------------------------------------------------

    def time_range_us(self) -> tuple[int, int]:
        """(first, last) stamp over the event cameras and frames, us."""
        starts, ends = [], []
        for camera in self.event_cameras:
            stream = self._event_stream(camera)
            if len(stream):
                starts.append(stream.t_first_us)
                ends.append(stream.t_last_us)
        if self.frame_cameras:
            ts = read_times_us(h5.require_dataset(self._file, FRAME_TS, "iuf", (None,)))
            if len(ts):
                starts.append(int(ts[0]))
                ends.append(int(ts[-1]))
        if not starts:
            raise SequenceError(f"{self.paths.data}: no events and no frames")
        return min(starts), max(ends)

    @property
    def duration_s(self) -> float:
        t0, t1 = self.time_range_us()
        return (t1 - t0) / 1e6

    def info(self) -> dict:
        """The summary printed by ``evvo info`` (keys fixed by the CLI contract)."""
        cameras: dict[str, dict] = {}
        for name, calib in self.cameras.items():
            entry = calib.to_dict()
            if name in self.event_cameras:
                stream = self._event_stream(name)
                stream.check_index()
                entry["num_events"] = len(stream)
                if len(stream) == 0:
                    log.warning("%s: /%s holds no events", self.paths.data.name, name)
            else:
                entry["num_frames"] = len(self.frames(name))
            cameras[name] = entry
        pose_gt = self.pose_gt
        t0, t1 = self.time_range_us()
        imu = self.imu()
        return {
            "name": self.name,
            "data_file": str(self.paths.data),
            "duration_s": (t1 - t0) / 1e6,
            "t_start_us": t0,
            "t_end_us": t1,
            "cameras": cameras,
            "has_imu": imu is not None,
            "num_imu_samples": 0 if imu is None else len(imu.t_us),
            "has_pose_gt": pose_gt is not None,
            "has_depth_gt": self.has_depth_gt,
            "has_tracks_gt": self.paths.tracks_gt.is_file(),
            "pose_gt_rate_hz": None if pose_gt is None else round(pose_gt.rate_hz, 6),
            "num_pose_gt": 0 if pose_gt is None else len(pose_gt),
            "attributes": self.attributes,
        }
