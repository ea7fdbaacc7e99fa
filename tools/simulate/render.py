"""Ray casting of planar quads on a camera's raw (distorted) pixel grid.

The bearing of every (sub-)pixel is computed once by undistorting its raw position, so images and
depth come out on the distorted grid exactly as the real sensor sees them. Per render: one matrix
product gives every ray's intersection with every quad; a z-buffer keeps the nearest; textures are
sampled with trilinear mip-mapping (prefiltered, so minification does not alias).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evvo.sequence.calib import CameraCalibration, invert_se3
from evvo.tools.simulate.scene import Scene

BACKGROUND = 0.5
NEAR_M = 0.05


@dataclass
class Hits:
    """Nearest surface along each ray. ``quad`` is -1 and ``z_m`` inf where nothing is hit.

    Attributes:
        z_m: (N,) float32 depth along the camera z axis, m.
        quad: (N,) int32 index into ``scene.quads``.
        a, b: (N,) float32 surface coordinates in [0, 1).
    """

    z_m: np.ndarray
    quad: np.ndarray
    a: np.ndarray
    b: np.ndarray
    cos_incidence: np.ndarray  # (N,) |cos| of the angle between ray and surface normal


def pixel_bearings(calib: CameraCalibration, supersample: int = 1) -> np.ndarray:
    """(H*s, W*s, 3) float32 rays (z = 1) through the sub-pixel centres of the raw grid."""
    s = supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5
    u = (np.arange(calib.width)[:, None] + offsets[None, :]).ravel()
    v = (np.arange(calib.height)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    xy = calib.unproject(np.column_stack([uu.ravel(), vv.ravel()]))
    rays = np.column_stack([xy, np.ones(len(xy))]).astype(np.float32)
    return rays.reshape(len(v), len(u), 3)


class Renderer:
    """Renders one camera of the rig; ``supersample`` x ``supersample`` rays per pixel."""

    def __init__(self, scene: Scene, calib: CameraCalibration, supersample: int = 1):
        self.scene = scene
        self.calib = calib
        self.supersample = supersample
        self._grid = pixel_bearings(calib, supersample)
        self._center_grid = self._grid if supersample == 1 else pixel_bearings(calib, 1)
        self._grid_norm = np.linalg.norm(self._grid, axis=-1)
        self._center_norm = np.linalg.norm(self._center_grid, axis=-1)
        # largest normalised radius on the sensor: points beyond it are outside the view even
        # when a strong radial distortion folds their projection back into the image
        self.max_radius = float(np.linalg.norm(self._center_grid[..., :2], axis=-1).max())
        quads = scene.quads
        self._origin = np.array([q.origin for q in quads], np.float64)  # (Q, 3)
        self._normal = np.array([q.normal for q in quads], np.float64)
        self._ea = np.array([q.edge_a / np.dot(q.edge_a, q.edge_a) for q in quads])
        self._eb = np.array([q.edge_b / np.dot(q.edge_b, q.edge_b) for q in quads])
        # texels per metre along the denser texture axis, for the mip level
        self._texels_per_m = np.array(
            [
                max(
                    q.texture.shape[1] / np.linalg.norm(q.edge_a),
                    q.texture.shape[0] / np.linalg.norm(q.edge_b),
                )
                for q in quads
            ]
        )
        # edge samples of every quad (Q, 36, 3) for its screen box
        t = np.linspace(0, 1, 9, endpoint=False)[:, None]
        outlines = []
        for q in quads:
            corners = q.corners
            nxt = np.roll(corners, -1, axis=0)
            outlines.append(
                np.concatenate([c + t * (n - c) for c, n in zip(corners, nxt, strict=True)])
            )
        self._outline = np.array(outlines) if outlines else np.zeros((0, 36, 3))
        self.focal_px = float(calib.intrinsics[0]) * supersample

    # --- geometry ----------------------------------------------------------------------------

    def _hit(
        self, index: int, rays: np.ndarray, R: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """Depth s (inf where missed), surface coordinates a, b and ray . normal of rays (..., 3)
        (camera frame, z = 1) against quad ``index`` seen from the camera at (R, c)."""
        basis = np.column_stack([self._normal[index], self._ea[index], self._eb[index]])
        proj = rays @ (R.T @ basis).astype(np.float32)  # (..., 3): d.n, d.ea, d.eb
        rel = c - self._origin[index]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32(-rel @ self._normal[index]) / proj[..., 0]
            a = np.float32(rel @ self._ea[index]) + s * proj[..., 1]
            b = np.float32(rel @ self._eb[index]) + s * proj[..., 2]
            valid = (s > NEAR_M) & (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
        return np.where(valid, s, np.float32(np.inf)), a, b, proj[..., 0]

    def _zbuffer(
        self, T_world_cam: np.ndarray, rays: np.ndarray, norms: np.ndarray, scale: int | None
    ) -> Hits:
        """Nearest hits of a (Hs, Ws, 3) ray grid; with ``scale`` only inside each quad's
        screen box on that grid (``None``: arbitrary rays, no boxes)."""
        R = T_world_cam[:3, :3]
        c = T_world_cam[:3, 3]
        shape = rays.shape[:-1]
        z = np.full(shape, np.inf, np.float32)
        quad_id = np.full(shape, -1, np.int32)
        a_out = np.zeros(shape, np.float32)
        b_out = np.zeros(shape, np.float32)
        cos_out = np.ones(shape, np.float32)
        boxes = self._screen_boxes(T_world_cam, scale) if scale is not None else None
        for index in range(len(self.scene.quads)):
            if boxes is None:
                region = (slice(None),) * len(shape)
            elif boxes[index] is None:
                continue
            else:
                u0, u1, v0, v1 = boxes[index]
                region = (slice(v0, v1), slice(u0, u1))
            s, a, b, dn = self._hit(index, rays[region], R, c)
            closer = s < z[region]
            z[region][closer] = s[closer]
            quad_id[region][closer] = index
            a_out[region][closer] = a[closer]
            b_out[region][closer] = b[closer]
            cos_out[region][closer] = np.abs(dn[closer]) / norms[region][closer]
        return Hits(z.ravel(), quad_id.ravel(), a_out.ravel(), b_out.ravel(), cos_out.ravel())

    def _screen_boxes(self, T_world_cam: np.ndarray, scale: int) -> list:
        """Per quad the pixel rectangle (u0, u1, v0, v1) on the grid scaled by ``scale`` that
        holds it, or None when it lies behind the camera. The outline is clipped at the near
        plane, so a quad that reaches behind the camera still gets a tight box."""
        T_cam_world = invert_se3(T_world_cam)
        pts = self._outline @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]  # (Q, 36, 3)
        nxt = np.roll(pts, -1, axis=1)
        z0, z1 = pts[..., 2], nxt[..., 2]
        crosses = (z0 > NEAR_M) != (z1 > NEAR_M)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(crosses, (NEAR_M * 1.01 - z0) / (z1 - z0), 0.0)
        cut = pts + w[..., None] * (nxt - pts)
        w_px, h_px = self.calib.resolution
        boxes = []
        for q in range(len(pts)):
            front = pts[q][pts[q][:, 2] > NEAR_M]
            ring = np.concatenate([front, cut[q][crosses[q]]])
            if len(ring) == 0:
                boxes.append(None)
                continue
            xy = ring[:, :2] / ring[:, 2:3]
            if np.abs(xy).max() > 4 * self.max_radius:  # grazing: the pinhole bound is loose
                boxes.append((0, w_px * scale, 0, h_px * scale))
                continue
            uv = self.calib.project(ring)
            pad = 2.0
            u0 = int(np.clip(np.floor((uv[:, 0].min() - pad) * scale), 0, w_px * scale))
            u1 = int(np.clip(np.ceil((uv[:, 0].max() + pad + 1) * scale), 0, w_px * scale))
            v0 = int(np.clip(np.floor((uv[:, 1].min() - pad) * scale), 0, h_px * scale))
            v1 = int(np.clip(np.ceil((uv[:, 1].max() + pad + 1) * scale), 0, h_px * scale))
            boxes.append((u0, u1, v0, v1) if u1 > u0 and v1 > v0 else None)
        return boxes

    def intersect(self, T_world_cam: np.ndarray, rays_cam: np.ndarray) -> Hits:
        """Nearest hits of (N, 3) camera-frame rays (z = 1) from the camera at ``T_world_cam``."""
        rays = np.asarray(rays_cam, np.float32).reshape(-1, 3)
        return self._zbuffer(T_world_cam, rays, np.linalg.norm(rays, axis=1), None)

    # --- images ------------------------------------------------------------------------------

    def shade(self, hits: Hits) -> np.ndarray:
        """(N,) float32 intensity in [0, 1] of the hits (trilinear mip-mapped texture lookup).

        The mip level follows the texel footprint of a pixel, z / (f cos(incidence)) times the
        texture density, so oblique surfaces (the ground) are filtered as much as they need.
        """
        out = np.full(len(hits.z_m), BACKGROUND, np.float32)
        order = np.argsort(hits.quad, kind="stable")
        counts = np.bincount(hits.quad + 1, minlength=len(self.scene.quads) + 1)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        for index in np.flatnonzero(counts[1:]):
            sel = order[bounds[index + 1] : bounds[index + 2]]
            texture = self.scene.quads[index].texture
            cos = np.maximum(hits.cos_incidence[sel], 0.05)
            texels_per_px = self._texels_per_m[index] * hits.z_m[sel] / (self.focal_px * cos)
            level = np.log2(np.maximum(texels_per_px, 1.0))
            level = np.minimum(level, len(texture.levels) - 1.0)
            low = np.floor(level).astype(np.int32)
            frac = (level - low).astype(np.float32)
            value = np.zeros(len(sel), np.float32)
            for lv in np.flatnonzero(np.bincount(low)):
                m = low == lv
                v0 = _sample(texture.levels[lv], hits.a[sel[m]], hits.b[sel[m]])
                hi = min(lv + 1, len(texture.levels) - 1)
                v1 = _sample(texture.levels[hi], hits.a[sel[m]], hits.b[sel[m]]) if hi != lv else v0
                value[m] = v0 + frac[m] * (v1 - v0)
            out[sel] = value
        return out

    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 intensity in [0, 1]: the area average of the supersampled rays."""
        hits = self._zbuffer(T_world_cam, self._grid, self._grid_norm, self.supersample)
        s = self.supersample
        image = self.shade(hits).reshape(self.calib.height * s, self.calib.width * s)
        if s > 1:
            image = cv2.resize(image, self.calib.resolution, interpolation=cv2.INTER_AREA)
        return image

    def depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 depth along z at pixel centres, m; inf where no surface."""
        hits = self._zbuffer(T_world_cam, self._center_grid, self._center_norm, 1)
        return hits.z_m.reshape(self.calib.height, self.calib.width)

    def min_depth(self, T_world_cam: np.ndarray, stride: int = 8) -> float:
        """Nearest depth over a sparse grid of pixels (for the flow bound), m."""
        hits = self.intersect(T_world_cam, self._center_grid[::stride, ::stride])
        finite = hits.z_m[np.isfinite(hits.z_m)]
        return float(finite.min()) if len(finite) else 1.0


def _sample(level: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N,) surface coordinates in one pyramid level."""
    h, w = level.shape
    n = len(a)
    cols = 1024  # cv2.remap needs maps under 32767 rows and columns: fold the list into rows
    rows = -(-n // cols)
    map_x = np.zeros(rows * cols, np.float32)
    map_y = np.zeros(rows * cols, np.float32)
    map_x[:n] = a * w - 0.5
    map_y[:n] = b * h - 0.5
    out = cv2.remap(
        level,
        map_x.reshape(rows, cols),
        map_y.reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    return out.ravel()[:n]
