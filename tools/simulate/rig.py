"""The simulated rig: ``prophesee/left`` (event camera) and ``ovc/left`` (frame camera)."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from evvo.sequence.calib import CameraCalibration
from evvo.tools.simulate.config import CameraSpec, RigKind, RigSpec


def _camera(name: str, spec: CameraSpec, T_pl_cam: np.ndarray) -> CameraCalibration:
    f = spec.focal_ratio * spec.width
    # principal point a little off centre, as in real calibrations
    cx = spec.width / 2 - 0.37 * spec.width / 128
    cy = spec.height / 2 + 0.21 * spec.height / 128
    return CameraCalibration(
        name=name,
        intrinsics=np.array([f, f * 0.999, cx, cy]),
        distortion=np.array(spec.distortion, dtype=np.float64),
        resolution=(spec.width, spec.height),
        T_pl_cam=T_pl_cam,
    )


def build_rig(spec: RigSpec) -> tuple[CameraCalibration, CameraCalibration]:
    """(event camera, frame camera). M3ED: the frame camera ``baseline_m`` above (-y), slightly
    rotated; aligned: the frame camera shares the event camera's optics exactly."""
    event = _camera("prophesee/left", spec.event, np.eye(4))
    if spec.kind == RigKind.aligned:
        return event, CameraCalibration(
            name="ovc/left",
            intrinsics=event.intrinsics.copy(),
            distortion=event.distortion.copy(),
            resolution=event.resolution,
            T_pl_cam=np.eye(4),
        )
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", spec.rotation_deg, degrees=True).as_matrix()
    T[:3, 3] = [0.0015, -spec.baseline_m, 0.001]
    return event, _camera("ovc/left", spec.frame, T)


def build_right_cameras(
    spec: RigSpec, event: CameraCalibration, frame: CameraCalibration
) -> tuple[CameraCalibration, CameraCalibration]:
    """(prophesee/right, ovc/right): copies of the left cameras ``stereo_baseline_m`` to the
    right (+x) of each, as M3ED's two stereo pairs."""
    shift = np.eye(4)
    shift[0, 3] = spec.stereo_baseline_m
    return (
        dataclasses.replace(event, name="prophesee/right", T_pl_cam=event.T_pl_cam @ shift),
        dataclasses.replace(frame, name="ovc/right", T_pl_cam=frame.T_pl_cam @ shift),
    )
