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
from evvo.tools.simulate.scene import Scene

from evvo.sequence.calib import CameraCalibration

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
        quads = scene.quads
        self._origin = np.array([q.origin for q in quads], np.float64)  # (Q, 3)
        self._normal = np.array([q.normal for q in quads], np.float64)
        self._ea = np.array([q.edge_a / np.dot(q.edge_a, q.edge_a) for q in quads])
        self._eb = np.array([q.edge_b / np.dot(q.edge_b, q.edge_b) for q in quads])
        # texels per metre along edge a, for the mip level
        self._texels_per_m = np.array(
            [q.texture.shape[1] / np.linalg.norm(q.edge_a) for q in quads]
        )
        self.focal_px = float(calib.intrinsics[0]) * supersample

    def intersect(self, T_world_cam: np.ndarray, rays_cam: np.ndarray) -> Hits:
        """Nearest hits of (N, 3) camera-frame rays (z = 1) from the camera at ``T_world_cam``."""
        R = T_world_cam[:3, :3]
        c = T_world_cam[:3, 3]
        n_rays = len(rays_cam)
        # World directions, then every ray against every quad at once: (N, 3) @ (3, 3Q).
        basis = np.concatenate([self._normal, self._ea, self._eb]).T  # (3, 3Q)
        proj = rays_cam.astype(np.float32) @ (R.T @ basis).astype(np.float32)
        q = len(self._origin)
        dn, da, db = proj[:, :q], proj[:, q : 2 * q], proj[:, 2 * q :]
        rel = c[None, :] - self._origin  # (Q, 3) camera centre relative to quad origin
        num = -np.einsum("qk,qk->q", rel, self._normal).astype(np.float32)
        a0 = np.einsum("qk,qk->q", rel, self._ea).astype(np.float32)
        b0 = np.einsum("qk,qk->q", rel, self._eb).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = num / dn
            a = a0 + s * da
            b = b0 + s * db
        valid = (s > NEAR_M) & (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
        s = np.where(valid, s, np.float32(np.inf))
        best = np.argmin(s, axis=1) if q else np.zeros(n_rays, np.int64)
        rows = np.arange(n_rays)
        z = s[rows, best] if q else np.full(n_rays, np.inf, np.float32)
        hit = np.isfinite(z)
        quad = np.where(hit, best, -1).astype(np.int32)
        return Hits(
            z_m=z.astype(np.float32),
            quad=quad,
            a=np.where(hit, a[rows, best], 0).astype(np.float32),
            b=np.where(hit, b[rows, best], 0).astype(np.float32),
        )

    def shade(self, hits: Hits) -> np.ndarray:
        """(N,) float32 intensity in [0, 1] of the hits (trilinear mip-mapped texture lookup)."""
        out = np.full(len(hits.z_m), BACKGROUND, np.float32)
        order = np.argsort(hits.quad, kind="stable")
        counts = np.bincount(hits.quad + 1, minlength=len(self.scene.quads) + 1)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        for index in np.flatnonzero(counts[1:]):
            sel = order[bounds[index + 1] : bounds[index + 2]]
            texture = self.scene.quads[index].texture
            texels_per_px = self._texels_per_m[index] * hits.z_m[sel] / self.focal_px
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

    def _screen_box(
        self, index: int, T_world_cam: np.ndarray, scale: int
    ) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (u0, u1, v0, v1) on the grid scaled by ``scale`` that holds the quad.

        Samples along the quad's edges are projected with the camera's distortion; a quad that
        crosses the camera plane gets the whole image, one entirely behind it gets None.
        """
        quad = self.scene.quads[index]
        c = quad.corners
        edge_t = np.linspace(0, 1, 9)[:, None, None]
        pts = (c[None] + edge_t * (np.roll(c, -1, axis=0)[None] - c[None])).reshape(-1, 3)
        T_cam_world = np.linalg.inv(T_world_cam)
        p_cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        w, h = self.calib.resolution
        if np.all(p_cam[:, 2] <= NEAR_M):
            return None
        if np.any(p_cam[:, 2] <= NEAR_M):
            return 0, w * scale, 0, h * scale
        uv = self.calib.project(p_cam)
        pad = 2.0
        u0 = int(np.clip(np.floor((uv[:, 0].min() - pad) * scale), 0, w * scale))
        u1 = int(np.clip(np.ceil((uv[:, 0].max() + pad + 1) * scale), 0, w * scale))
        v0 = int(np.clip(np.floor((uv[:, 1].min() - pad) * scale), 0, h * scale))
        v1 = int(np.clip(np.ceil((uv[:, 1].max() + pad + 1) * scale), 0, h * scale))
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, u1, v0, v1

    def _raster(self, T_world_cam: np.ndarray, grid: np.ndarray, scale: int) -> Hits:
        """Hits of a (Hs, Ws, 3) ray grid, quad by quad inside each quad's screen box."""
        R = T_world_cam[:3, :3]
        c = T_world_cam[:3, 3]
        hs, ws, _ = grid.shape
        z = np.full((hs, ws), np.inf, np.float32)
        quad_id = np.full((hs, ws), -1, np.int32)
        a_out = np.zeros((hs, ws), np.float32)
        b_out = np.zeros((hs, ws), np.float32)
        for index in range(len(self.scene.quads)):
            box = self._screen_box(index, T_world_cam, scale)
            if box is None:
                continue
            u0, u1, v0, v1 = box
            rays = grid[v0:v1, u0:u1]
            basis = np.column_stack([self._normal[index], self._ea[index], self._eb[index]])
            proj = rays @ (R.T @ basis).astype(np.float32)  # (h, w, 3): dn, da, db
            rel = c - self._origin[index]
            num = np.float32(-rel @ self._normal[index])
            with np.errstate(divide="ignore", invalid="ignore"):
                s = num / proj[..., 0]
                a = np.float32(rel @ self._ea[index]) + s * proj[..., 1]
                b = np.float32(rel @ self._eb[index]) + s * proj[..., 2]
                closer = (s > NEAR_M) & (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
                closer &= s < z[v0:v1, u0:u1]
            z[v0:v1, u0:u1][closer] = s[closer]
            quad_id[v0:v1, u0:u1][closer] = index
            a_out[v0:v1, u0:u1][closer] = a[closer]
            b_out[v0:v1, u0:u1][closer] = b[closer]
        return Hits(z.ravel(), quad_id.ravel(), a_out.ravel(), b_out.ravel())

    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 intensity in [0, 1]: the area average of the supersampled rays."""
        hits = self._raster(T_world_cam, self._grid, self.supersample)
        s = self.supersample
        image = self.shade(hits).reshape(self.calib.height * s, self.calib.width * s)
        if s > 1:
            image = cv2.resize(image, self.calib.resolution, interpolation=cv2.INTER_AREA)
        return image

    def depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 depth along z at pixel centres, m; inf where no surface."""
        hits = self._raster(T_world_cam, self._center_grid, 1)
        return hits.z_m.reshape(self.calib.height, self.calib.width)

    def min_depth(self, T_world_cam: np.ndarray, stride: int = 8) -> float:
        """Nearest depth over a sparse grid of pixels (for the flow bound), m."""
        grid = self._center_grid
        hits = self.intersect(T_world_cam, grid[::stride, ::stride].reshape(-1, 3))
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
