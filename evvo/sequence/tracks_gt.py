"""Reader of simulated ground-truth feature tracks (``<name>_tracks_gt.h5``).

Layout (docs/tracks-gt-format.md): per-track arrays under ``/tracks`` and one row per track and
sample time under ``/samples``, ordered by time. :meth:`TracksGroundTruth.track` gives one
track's samples in time order.

The rectified positions and disparities stored in the file are those of the simulator's
default rectification (``alpha`` 0); a reader that works in another rectified plane (e.g.
``data.rectify_alpha`` 1) passes its :class:`StereoRectification` and gets them derived from
the raw positions through it (:func:`rectify_samples`, as the simulator made them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evvo.errors import SequenceError
from evvo.sequence import h5
from evvo.sequence.rectify import StereoRectification

CAMERAS = ("prophesee/left", "ovc/left")


def rectify_samples(
    rect: StereoRectification, uv_event: np.ndarray, uv_frame: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw positions (M, 2) of the event and frame camera -> their rectified positions (M, 2)
    float32 (NaN where the raw one is NaN: behind the camera) and the disparities (M,) float32
    (``rect``'s sign convention; NaN where either position is)."""
    out = []
    for uv, cam in ((uv_event, rect.event), (uv_frame, rect.frame)):
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        ok = np.all(np.isfinite(uv), axis=1)
        uv_rect = np.full(uv.shape, np.nan, np.float32)
        if ok.any():
            uv_rect[ok] = cam.rectify_points(uv[ok])
        out.append(uv_rect)
    return out[0], out[1], rect.disparity(out[0], out[1]).astype(np.float32)


@dataclass(frozen=True)
class TrackSamples:
    """One track over its life. Arrays have one entry per sample time (S,).

    Attributes:
        t_us: (S,) int64 sample times, us.
        uv: camera -> (S, 2) float32 raw pixel positions.
        visible: camera -> (S,) bool (in front, inside the image, not occluded).
        depth_m: camera -> (S,) float32 depth along that camera's z axis, m.
        uv_rect: camera -> (S, 2) float32 rectified positions (side-by-side rig only).
        disparity_px: (S,) float32 rectified disparity (side-by-side rig only), or None.
    """

    track_id: int
    t_start_us: int
    t_end_us: int
    t_us: np.ndarray
    uv: dict[str, np.ndarray]
    visible: dict[str, np.ndarray]
    depth_m: dict[str, np.ndarray]
    uv_rect: dict[str, np.ndarray]
    disparity_px: np.ndarray | None


class TracksGroundTruth:
    """All GT tracks of a sequence, read into memory (a few MB for simulated sequences).

    ``rect``: the rectified pair the caller works in; the rectified positions and disparities
    are then derived through it from the raw positions instead of read from the file (which
    holds those of the default rectification)."""

    def __init__(self, path: Path | str, rect: StereoRectification | None = None):
        self.path = Path(path)
        with h5.open_h5(self.path) as f:
            tracks = h5.require_group(f, "tracks")
            samples = h5.require_group(f, "samples")
            self.attrs = {k: h5.decode(v) for k, v in f.attrs.items()}
            self.track_id = h5.read(h5.require_dataset(tracks, "id", "iu", (None,)))
            n = len(self.track_id)
            self.t_start_us = h5.read(h5.require_dataset(tracks, "t_start_us", "iu", (n,)))
            self.t_end_us = h5.read(h5.require_dataset(tracks, "t_end_us", "iu", (n,)))
            self.frame_index = h5.read(h5.require_dataset(tracks, "frame_index", "iu", (n,)))
            self.p_world = h5.read(h5.require_dataset(tracks, "p_world", "f", (n, 3)))
            rows = h5.read(h5.require_dataset(samples, "track", "iu", (None,)))
            m = len(rows)
            self._t = h5.read(h5.require_dataset(samples, "t_us", "iu", (m,)))
            self._cols: dict[str, np.ndarray] = {}
            for cam in CAMERAS:
                for key, kinds, shape in (
                    ("uv", "f", (m, 2)),
                    ("visible", "b", (m,)),
                    ("depth_m", "f", (m,)),
                ):
                    self._cols[f"{cam}/{key}"] = h5.read(
                        h5.require_dataset(samples, f"{cam}/{key}", kinds, shape)
                    )
                if f"{cam}/uv_rect" in samples:
                    self._cols[f"{cam}/uv_rect"] = h5.read(samples[f"{cam}/uv_rect"])
            self._disparity = (
                h5.read(samples["disparity_px"]) if "disparity_px" in samples else None
            )
        if rect is not None:
            event, frame = CAMERAS
            uv_rect_event, uv_rect_frame, self._disparity = rectify_samples(
                rect, self._cols[f"{event}/uv"], self._cols[f"{frame}/uv"]
            )
            self._cols[f"{event}/uv_rect"] = uv_rect_event
            self._cols[f"{frame}/uv_rect"] = uv_rect_frame
        if m and (rows.min() < 0 or rows.max() >= n):
            raise SequenceError(f"{self.path.name}:/samples/track: ids outside 0..{n - 1}")
        self._rows = rows
        if m and np.any(np.diff(self._t) < 0):
            raise SequenceError(f"{self.path.name}:/samples/t_us: samples not ordered by time")
        # rows are ordered by time; a stable sort by track keeps each track in time order
        self._order = np.argsort(rows, kind="stable")
        self._bounds = np.searchsorted(rows[self._order], np.arange(n + 1))

    def __len__(self) -> int:
        return len(self.track_id)

    @property
    def has_disparity(self) -> bool:
        """True for side-by-side sequences (rectified positions and disparity stored)."""
        return self._disparity is not None

    @property
    def disparity_axis(self) -> str:
        return self.attrs.get("disparity_axis", "")

    def sample_times_us(self) -> np.ndarray:
        """(T,) int64 distinct sample times, us, increasing."""
        return np.unique(self._t)

    def samples_at(
        self, t_us: int, camera: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All tracks sampled at ``t_us`` in ``camera``: track indices (K,), raw pixels (K, 2),
        visible (K,) bool and depth (K,) m along the camera's z."""
        lo, hi = np.searchsorted(self._t, [t_us, t_us + 1])
        col = self._cols
        return (
            self._rows[lo:hi].astype(np.int64),
            col[f"{camera}/uv"][lo:hi].astype(np.float64),
            col[f"{camera}/visible"][lo:hi].astype(bool),
            col[f"{camera}/depth_m"][lo:hi].astype(np.float64),
        )

    def track(self, index: int) -> TrackSamples:
        if not 0 <= index < len(self):
            raise SequenceError(f"{self.path.name}: track {index} out of range ({len(self)})")
        sel = self._order[self._bounds[index] : self._bounds[index + 1]]
        col = self._cols
        return TrackSamples(
            track_id=int(self.track_id[index]),
            t_start_us=int(self.t_start_us[index]),
            t_end_us=int(self.t_end_us[index]),
            t_us=self._t[sel],
            uv={c: col[f"{c}/uv"][sel] for c in CAMERAS},
            visible={c: col[f"{c}/visible"][sel] for c in CAMERAS},
            depth_m={c: col[f"{c}/depth_m"][sel] for c in CAMERAS},
            uv_rect={c: col[f"{c}/uv_rect"][sel] for c in CAMERAS if f"{c}/uv_rect" in col},
            disparity_px=None if self._disparity is None else self._disparity[sel],
        )
