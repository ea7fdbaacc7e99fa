"""A rerun recording of a run (``evvo run --rerun FILE.rrd``), viewable with ``rerun FILE.rrd``.

Entities: ``world/event_camera`` (pose, pinhole, the event image of the last window with the
tracked features), ``world/frame_camera`` (frames), ``world/landmarks``, ``world/trajectory``
(estimated) and ``world/ground_truth`` when the sequence has GT poses. Timeline ``t`` is the
sequence time in seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from evvo.errors import ConfigError
from evvo.sequence.calib import invert_se3

EVENT_IMAGE_US = 10_000


class RunRecorder:
    """Streams one run into a ``.rrd`` file; :meth:`attach` is called when the sequence opens."""

    def __init__(self, path: Path | str):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise ConfigError(f"--rerun {self.path}: the recording file must end in .rrd")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"--rerun {self.path}: cannot create its folder ({err.strerror})"
            ) from None
        self.stream = rr.RecordingStream("evvo")
        self.stream.save(str(self.path))
        self._positions: list[np.ndarray] = []
        self._seq = None

    def attach(self, seq, config, t0_us: int) -> None:
        """Static entities: camera models, the GT trajectory in the run's world frame."""
        rr, s = self.rr, self.stream
        self._seq, self._config = seq, config
        self._events = seq.events(config.data.event_camera)
        s.log("world", rr.ViewCoordinates.RDF, static=True)
        for name, entity in (
            (config.data.event_camera, "world/event_camera"),
            (config.data.frame_camera, "world/frame_camera"),
        ):
            cal = seq.calibration(name)
            s.log(
                f"{entity}/image",
                rr.Pinhole(image_from_camera=cal.K, resolution=list(cal.resolution)),
                static=True,
            )
        T_ev_fr = seq.transform(config.data.event_camera, config.data.frame_camera)
        s.log("world/event_camera/frame_camera", _transform(rr, T_ev_fr), static=True)
        gt = seq.pose_gt
        if gt is not None and gt.covers(np.array([t0_us])).all():
            T_run_gt = invert_se3(gt.interpolate(np.array([t0_us]))[0])
            positions = gt.T_world_cam[:, :3, 3] @ T_run_gt[:3, :3].T + T_run_gt[:3, 3]
            s.log(
                "world/ground_truth",
                rr.LineStrips3D([positions], colors=[[80, 200, 80]]),
                static=True,
            )

    def log_poses(self, poses) -> None:
        """The camera at each of ``poses`` (final ones, :meth:`Odometry.settled`), at its time:
        a step held until the run's first map is logged when it is localised."""
        for pose in poses:
            self.stream.set_time("t", duration=pose.t_us * 1e-6)
            self.stream.log("world/event_camera", _transform(self.rr, pose.T_world_body))
            self._positions.append(pose.T_world_body[:3, 3].copy())

    def log_step(self, step, pose, odometry) -> None:
        """One step's images, tracks and landmarks (its pose: :meth:`log_poses`)."""
        rr, s = self.rr, self.stream
        s.set_time("t", duration=step.t_us * 1e-6)
        if self._positions and (step.frame is not None or pose.is_keyframe):
            s.log("world/trajectory", rr.LineStrips3D([np.array(self._positions)]))
        entity = (
            "world/event_camera/image"
            if step.camera == self._config.data.event_camera
            else "world/event_camera/frame_camera/image"
        )
        s.log(f"{entity}/tracks", rr.Points2D(step.uv_px, labels=None, radii=2.0))
        if step.frame is not None:
            s.log("world/event_camera/frame_camera/image", rr.Image(step.frame.image))
            window = self._events.read(max(0, step.t_us - EVENT_IMAGE_US), step.t_us)
            cal = self._seq.calibration(self._config.data.event_camera)
            image = np.zeros((cal.height, cal.width, 3), np.uint8)
            on = window.p > 0
            image[window.y[on], window.x[on], 0] = 255
            image[window.y[~on], window.x[~on], 2] = 255
            s.log("world/event_camera/image", rr.Image(image))
        if pose.is_keyframe and odometry.landmarks:
            s.log("world/landmarks", rr.Points3D(np.array(list(odometry.landmarks.values()))))
        s.log("odometry/landmarks_seen", rr.Scalars(pose.num_landmarks_seen))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def _transform(rr, T: np.ndarray):
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return rr.Transform3D(translation=T[:3, 3], rotation=rr.Quaternion(xyzw=q))
