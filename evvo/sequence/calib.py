"""Camera calibration as stored in M3ED's ``<camera>/calib`` groups: pinhole + radtan.

Conventions: pixels are (u, v) = (column, row); camera axes x right, y down, z forward;
``T_a_b`` maps points of frame b into frame a (``p_a = T_a_b @ p_b``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import h5py
import numpy as np

from evvo.errors import CalibrationError
from evvo.sequence import h5

_RIGID_TOL = 1e-4
MAX_SIDE_PX = 16384


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics, distortion and extrinsics of one camera.

    Attributes:
        name: sensor path, e.g. ``"prophesee/left"``.
        intrinsics: (4,) float64 ``[fx, fy, cx, cy]`` px.
        distortion: (4,) or (5,) float64 radtan ``[k1, k2, p1, p2(, k3)]`` (OpenCV order).
        resolution: ``(width, height)`` px.
        T_pl_cam: (4, 4) float64, maps points of this camera into the left event camera
            (M3ED's ``T_to_prophesee_left``).
    """

    name: str
    intrinsics: np.ndarray
    distortion: np.ndarray
    resolution: tuple[int, int]
    T_pl_cam: np.ndarray
    camera_model: str = "pinhole"
    distortion_model: str = "radtan"

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def T_this_other(self, other: CameraCalibration) -> np.ndarray:
        """(4, 4) transform mapping points of ``other`` into this camera."""
        return invert_se3(self.T_pl_cam) @ other.T_pl_cam

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in this camera's frame to (N, 2) raw (distorted) pixels."""
        p_cam = np.ascontiguousarray(p_cam, dtype=np.float64).reshape(-1, 3)
        if len(p_cam) == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), self.K, self.distortion)
        return uv.reshape(-1, 2)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) raw pixels -> (N, 2) normalised undistorted coordinates (x/z, y/z)."""
        return undistort_points(uv, self.K, self.distortion)

    def to_dict(self) -> dict:
        return {
            "resolution": list(self.resolution),
            "intrinsics": self.intrinsics.tolist(),
            "distortion": self.distortion.tolist(),
            "T_to_prophesee_left": self.T_pl_cam.tolist(),
            "camera_model": self.camera_model,
            "distortion_model": self.distortion_model,
        }


_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def undistort_points(
    uv: np.ndarray,
    K: np.ndarray,
    distortion: np.ndarray,
    R: np.ndarray | None = None,
    P: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 2) raw pixels -> (N, 2) undistorted points, iterated to convergence (not 5 steps).

    Without ``P`` the result is normalised coordinates; with ``R``/``P`` it is rectified pixels.
    OpenCV 4 spells the iterative call ``undistortPointsIter``; OpenCV 5 gives ``undistortPoints``
    a criteria argument.
    """
    src = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if len(src) == 0:
        return np.zeros((0, 2))
    if hasattr(cv2, "undistortPointsIter"):
        out = cv2.undistortPointsIter(src, K, distortion, R, P, _UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(src, K, distortion, R=R, P=P, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def check_rigid(T: np.ndarray, where: str, error: type[Exception] = CalibrationError) -> np.ndarray:
    """Raise ``error`` unless ``T`` ((4, 4) or (N, 4, 4)) holds finite rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3):
        raise error(f"{where}: expected 4x4 transforms, got shape {T.shape}")
    batch = T.reshape(-1, 4, 4)
    R = batch[:, :3, :3]
    bad = (
        ~np.all(np.isfinite(batch), axis=(1, 2))
        | (np.abs(batch[:, 3] - [0, 0, 0, 1]).max(axis=1) > _RIGID_TOL)
        | (np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) > _RIGID_TOL)
        | (np.linalg.det(np.nan_to_num(R)) < 0)
    )
    if np.any(bad):
        which = f" (pose {int(np.argmax(bad))})" if T.ndim == 3 else ""
        raise error(f"{where}: not a rigid transform{which}")
    return T


def read_camera_calibration(group: h5py.Group, name: str) -> CameraCalibration:
    """Read ``<group>/calib`` of one camera, checking every field's dtype and shape."""
    calib = h5.require_group(group, "calib")
    model = h5.read_string(calib, "camera_model") if "camera_model" in calib else "pinhole"
    dist_model = (
        h5.read_string(calib, "distortion_model") if "distortion_model" in calib else "radtan"
    )
    if model != "pinhole":
        raise CalibrationError(f"{h5.describe(calib, 'camera_model')}: unsupported model '{model}'")
    if dist_model not in ("radtan", "plumb_bob"):
        raise CalibrationError(
            f"{h5.describe(calib, 'distortion_model')}: unsupported model '{dist_model}'"
        )
    intrinsics = h5.read(h5.require_dataset(calib, "intrinsics", "fiu", (4,))).astype(np.float64)
    dist_ds = h5.require_dataset(calib, "distortion_coeffs", "fiu", (None,))
    distortion = h5.read(dist_ds).astype(np.float64)
    if distortion.shape[0] not in (4, 5):
        raise CalibrationError(f"{h5.describe(dist_ds)}: expected 4 or 5 radtan coefficients")
    res_ds = h5.require_dataset(calib, "resolution", "iu", (2,))
    width, height = (int(v) for v in h5.read(res_ds))
    if not (0 < width <= MAX_SIDE_PX and 0 < height <= MAX_SIDE_PX):
        raise CalibrationError(
            f"{h5.describe(res_ds)}: resolution {width}x{height} outside 1..{MAX_SIDE_PX} px"
        )
    T_ds = h5.require_dataset(calib, "T_to_prophesee_left", "f", (4, 4))
    T_pl_cam = check_rigid(h5.read(T_ds), h5.describe(T_ds))
    if not np.all(np.isfinite(intrinsics)) or intrinsics[0] <= 0 or intrinsics[1] <= 0:
        raise CalibrationError(
            f"{h5.describe(calib, 'intrinsics')}: focal lengths must be positive"
        )
    if not np.all(np.isfinite(distortion)):
        raise CalibrationError(f"{h5.describe(dist_ds)}: non-finite coefficients")
    return CameraCalibration(
        name=name,
        intrinsics=intrinsics,
        distortion=distortion,
        resolution=(width, height),
        T_pl_cam=T_pl_cam,
        camera_model=model,
        distortion_model=dist_model,
    )
