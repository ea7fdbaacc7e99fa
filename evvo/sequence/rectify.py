"""Rectification of an event camera / frame camera pair with OpenCV.

After rectification both cameras share the intrinsics ``K_rect`` and differ by a translation along
one image axis, so a feature's event-image position and frame-image position differ only by its
disparity along that axis. On M3ED's rig the frame camera sits above the event camera, so the axis
is vertical (``v``); the axis is read from the geometry, never assumed.

The rotations come from ``cv2.stereoRectify``; the shared intrinsics from each camera's own
image (their valid regions in the rectified frame), since OpenCV takes one image size for both
and M3ED's frame camera (1280x800) differs from its event camera (1280x720).

Disparity sign convention: ``d > 0`` for points in front of the cameras,
``d = f * baseline_m / Z`` and ``frame_coord = event_coord - disparity_sign * d`` along the axis.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import cv2
import numpy as np

from evvo.errors import CalibrationError
from evvo.sequence.calib import CameraCalibration, undistort_points


class DisparityAxis(enum.IntEnum):
    """Image axis along which disparity runs in the rectified pair."""

    u = 0  # horizontal: side-by-side cameras
    v = 1  # vertical: one camera above the other (M3ED)


@dataclass
class RectifiedCamera:
    """One camera of a rectified pair.

    Attributes:
        calib: the raw camera.
        R_rect_cam: (3, 3) rotation of camera points into the rectified frame.
    """

    calib: CameraCalibration
    R_rect_cam: np.ndarray
    K_rect: np.ndarray
    size: tuple[int, int]
    _maps: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _lut: np.ndarray | None = field(default=None, repr=False)

    def rectify_points(self, uv_raw: np.ndarray) -> np.ndarray:
        """(N, 2) raw (distorted) pixels -> (N, 2) float64 rectified pixels."""
        return undistort_points(
            uv_raw, self.calib.K, self.calib.distortion, self.R_rect_cam, self.K_rect
        )

    def unrectify_points(self, uv_rect: np.ndarray) -> np.ndarray:
        """(N, 2) rectified pixels -> (N, 2) float64 raw (distorted) pixels."""
        uv = np.asarray(uv_rect, dtype=np.float64).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        rays_rect = np.linalg.solve(self.K_rect, np.column_stack([uv, np.ones(len(uv))]).T)
        p_cam = (self.R_rect_cam.T @ rays_rect).T
        return self.calib.project(p_cam)

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """(map_u, map_v), each (H_rect, W_rect) float32: raw position of every rectified pixel
        (``cv2.initUndistortRectifyMap``; built once). A position within half a pixel outside
        the raw image (inside its pixel area, outside its pixel centres) is moved onto the
        border centre, so the bilinear sample does not blend in the black outside."""
        if self._maps is None:
            map_u, map_v = cv2.initUndistortRectifyMap(
                self.calib.K,
                self.calib.distortion,
                self.R_rect_cam,
                self.K_rect,
                self.size,
                cv2.CV_32FC1,
            )
            w, h = self.calib.resolution
            for m, n in ((map_u, w), (map_v, h)):
                edge = (m >= -0.5) & (m <= n - 0.5)
                np.clip(m, 0, n - 1, out=m, where=edge)
            self._maps = (map_u, map_v)
        return self._maps

    def rectify_image(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Resample a raw image (H, W) onto the rectified grid (size ``self.size``)."""
        map_u, map_v = self.maps()
        return cv2.remap(image, map_u, map_v, interpolation)

    def rectify_events(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Rectified (N, 2) float32 positions of events at integer raw pixels (x, y) uint16.

        A per-pixel lookup table (built once, W*H*2 float32) makes this one gather per event.
        """
        width, height = self.calib.resolution
        if self._lut is None:
            grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), -1).reshape(-1, 2)
            self._lut = self.rectify_points(grid).astype(np.float32)
        x = np.asarray(x)
        y = np.asarray(y)
        if x.size and (int(x.max()) >= width or int(y.max()) >= height):
            raise CalibrationError(f"{self.calib.name}: event outside the {width}x{height} sensor")
        # np.take: several times faster than fancy indexing of the (W*H, 2) table's rows
        return np.take(self._lut, y.astype(np.int64) * width + x, axis=0)


@dataclass
class StereoRectification:
    """Rectified event camera / frame camera pair.

    Attributes:
        event, frame: the two rectified cameras (sharing ``K_rect`` and ``size``).
        baseline_m: distance between the optical centres, m.
        axis: the image axis along which disparity runs.
        disparity_sign: +1 or -1, see the module docstring.
    """

    event: RectifiedCamera
    frame: RectifiedCamera
    K_rect: np.ndarray
    size: tuple[int, int]
    baseline_m: float
    axis: DisparityAxis
    disparity_sign: int

    @property
    def focal_px(self) -> float:
        return float(self.K_rect[self.axis, self.axis])

    def depth_to_disparity(self, z_m: np.ndarray) -> np.ndarray:
        """Depth along the rectified z axis (m) -> disparity (px)."""
        return self.focal_px * self.baseline_m / np.asarray(z_m, dtype=np.float64)

    def disparity_to_depth(self, disparity_px: np.ndarray) -> np.ndarray:
        """Disparity (px, > 0) -> depth along the rectified z axis (m)."""
        return self.focal_px * self.baseline_m / np.asarray(disparity_px, dtype=np.float64)

    def frame_from_event(self, uv_rect_event: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
        """Rectified frame-image positions of (N, 2) rectified event positions with disparities."""
        out = np.array(uv_rect_event, dtype=np.float64, copy=True).reshape(-1, 2)
        out[:, self.axis] -= self.disparity_sign * np.asarray(disparity_px, dtype=np.float64)
        return out

    def disparity(self, uv_rect_event: np.ndarray, uv_rect_frame: np.ndarray) -> np.ndarray:
        """(N,) disparity of corresponding rectified positions in the two cameras."""
        e = np.asarray(uv_rect_event, dtype=np.float64).reshape(-1, 2)[:, self.axis]
        f = np.asarray(uv_rect_frame, dtype=np.float64).reshape(-1, 2)[:, self.axis]
        return self.disparity_sign * (e - f)


def _region_in_rectified(
    cam: CameraCalibration, R_rect_cam: np.ndarray, samples: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """The camera's image seen in its rectified frame, in normalised coordinates (x/z, y/z):
    the largest axis-aligned rectangle inside it (``inner``) and the smallest around it
    (``outer``), each ``(x0, y0, x1, y1)``, from points along its border."""
    w, h = cam.resolution
    xs, ys = np.linspace(-0.5, w - 0.5, samples), np.linspace(-0.5, h - 0.5, samples)
    edges = [  # left, right, top, bottom
        np.c_[np.full(samples, -0.5), ys],
        np.c_[np.full(samples, w - 0.5), ys],
        np.c_[xs, np.full(samples, -0.5)],
        np.c_[xs, np.full(samples, h - 0.5)],
    ]
    # converged, not cv2's 5 iterations: those miss by pixels where the distortion is strong
    left, right, top, bottom = (
        undistort_points(e, cam.K, cam.distortion, R_rect_cam) for e in edges
    )
    inner = np.array([left[:, 0].max(), top[:, 1].max(), right[:, 0].min(), bottom[:, 1].min()])
    every = np.concatenate([left, right, top, bottom])
    outer = np.array([*every.min(axis=0), *every.max(axis=0)])
    return inner, outer


def _each_camera_K(
    event: CameraCalibration,
    frame: CameraCalibration,
    R1: np.ndarray,
    R2: np.ndarray,
    alpha: float,
    size: tuple[int, int],
) -> np.ndarray:
    """The rectified intrinsics (3, 3) from each camera's own image: at ``alpha`` 0 the
    rectified image is the largest that both cameras see everywhere (the intersection of their
    inner rectangles), at 1 the smallest that holds all of both images (their outer ones),
    centred on that region; in between, focal length and centre are interpolated."""
    (in_e, out_e), (in_f, out_f) = _region_in_rectified(event, R1), _region_in_rectified(frame, R2)
    both = np.r_[np.maximum(in_e[:2], in_f[:2]), np.minimum(in_e[2:], in_f[2:])]
    around = np.r_[np.minimum(out_e[:2], out_f[:2]), np.maximum(out_e[2:], out_f[2:])]
    if np.any(both[2:] <= both[:2]):
        raise CalibrationError(f"{event.name} / {frame.name}: the two views do not overlap")
    w, h = size

    def fitted(region: np.ndarray, choose) -> tuple[float, np.ndarray]:
        f = float(choose(w / (region[2] - region[0]), h / (region[3] - region[1])))
        centre = np.array([(w - 1) / 2, (h - 1) / 2]) - f * (region[:2] + region[2:]) / 2
        return f, centre

    f0, c0 = fitted(both, max)  # the image inside the region in both directions
    f1, c1 = fitted(around, min)  # the region inside the image in both directions
    a = float(np.clip(alpha, 0.0, 1.0))
    f, c = (1 - a) * f0 + a * f1, (1 - a) * c0 + a * c1
    return np.array([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]])


def rectify_pair(
    event: CameraCalibration,
    frame: CameraCalibration,
    alpha: float = 0.0,
    size: tuple[int, int] | None = None,
    each_camera: bool = True,
) -> StereoRectification:
    """Rectify an event camera / frame camera pair (``cv2.stereoRectify``).

    Args:
        alpha: 0 keeps only valid pixels, 1 keeps all source pixels (OpenCV's free scaling).
        size: rectified image size ``(width, height)``; default the event camera's resolution.
        each_camera: the rectified intrinsics from each camera's own image size
            (:func:`_each_camera_K`, the default). ``cv2.stereoRectify`` (False: its
            intrinsics, as before 2026-12-25) takes one size for both, the event camera's, so a
            frame camera of another size (M3ED: 1280x800 beside 1280x720) counts as cropped to
            it and the crop is tighter than needed: at ``alpha`` 0 it kept 80 % of the event
            camera's pixels on the M3ED rig, 94 % from each camera's own size.
    """
    T_frame_event = frame.T_this_other(event)
    R = np.ascontiguousarray(T_frame_event[:3, :3])
    t = np.ascontiguousarray(T_frame_event[:3, 3]).reshape(3, 1)
    baseline = float(np.linalg.norm(t))
    if baseline < 1e-6:
        raise CalibrationError(
            f"{event.name} / {frame.name}: the optical centres coincide (aligned rig), "
            "there is no stereo baseline to rectify"
        )
    size = size or event.resolution
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        event.K,
        event.distortion,
        frame.K,
        frame.distortion,
        event.resolution,
        R,
        t,
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
        newImageSize=size,
    )
    K_rect = P1[:, :3].copy()
    # P2[:, 3] = K_rect @ t_rect: the rectified translation from event to frame camera.
    t_rect = np.linalg.solve(P2[:, :3], P2[:, 3])
    if each_camera:
        K_rect = _each_camera_K(event, frame, R1, R2, alpha, size)
    axis = DisparityAxis(int(np.argmax(np.abs(t_rect[:2]))))
    # u_frame = u_event + f * t_axis / Z, so d = f * b / Z when d = -sign(t_axis) * (u_e - u_f).
    sign = -1 if t_rect[axis] > 0 else 1
    return StereoRectification(
        event=RectifiedCamera(event, R1, K_rect, size),
        frame=RectifiedCamera(frame, R2, K_rect.copy(), size),
        K_rect=K_rect,
        size=size,
        baseline_m=baseline,
        axis=axis,
        disparity_sign=sign,
    )
