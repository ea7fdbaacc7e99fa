"""Frame cameras (``/ovc/<camera>/data`` with stamps ``/ovc/ts``) and the IMU of an M3ED file."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import h5py
import numpy as np

from evvo.errors import SequenceError
from evvo.sequence import h5
from evvo.sequence.calib import check_rigid


@dataclass(frozen=True)
class Frame:
    """One grayscale image on the raw (distorted) grid (a colour camera's, ``/ovc/rgb``,
    converted from BGR).

    Attributes:
        index: frame number in the file.
        t_us: timestamp, us.
        image: (H, W) uint8.
        camera: sensor path, e.g. ``"ovc/left"``.
    """

    index: int
    t_us: int
    image: np.ndarray
    camera: str


class FrameStream:
    """Lazy access to one frame camera; frames are read one at a time, as grayscale.

    ``/<camera>/data`` is (F, H, W, 1) uint8 (``ovc/left``, ``ovc/right``) or (F, H, W, 3)
    uint8 BGR (``ovc/rgb``; ``channels`` says which)."""

    def __init__(self, group: h5py.Group, ts: h5py.Dataset, name: str):
        self.name = name
        self._data = h5.require_dataset(group, "data", "u", None)
        shape = self._data.shape
        if (
            self._data.dtype != np.uint8
            or len(shape) not in (3, 4)
            or (len(shape) == 4 and shape[3] not in (1, 3))
        ):
            raise SequenceError(
                f"{h5.describe(self._data)}: expected (F, H, W, 1) or (F, H, W, 3) uint8 "
                f"frames, got {shape} {self._data.dtype}"
            )
        self.channels = int(shape[3]) if len(shape) == 4 else 1
        self.ts_us = read_times_us(ts)
        if len(self.ts_us) != shape[0]:
            raise SequenceError(
                f"{h5.describe(ts)}: {len(self.ts_us)} stamps for {shape[0]} frames in "
                f"{h5.describe(self._data)}"
            )
        self.height, self.width = int(shape[1]), int(shape[2])

    def __len__(self) -> int:
        return len(self.ts_us)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not -n <= index < n:
            raise SequenceError(f"{h5.describe(self._data)}: frame {index} out of range ({n})")
        index %= n
        image = h5.read(self._data, np.s_[index])
        if self.channels == 3:
            image = cv2.cvtColor(image.reshape(self.height, self.width, 3), cv2.COLOR_BGR2GRAY)
        return Frame(
            index, int(self.ts_us[index]), image.reshape(self.height, self.width), self.name
        )

    def index_before(self, t_us: int) -> int:
        """Index of the last frame with ``ts <= t_us``, -1 if none."""
        return int(np.searchsorted(self.ts_us, t_us, side="right")) - 1

    def index_nearest(self, t_us: int) -> int:
        """Index of the frame whose stamp is closest to ``t_us``."""
        if len(self) == 0:
            raise SequenceError(f"{h5.describe(self._data)}: no frames")
        right = int(np.searchsorted(self.ts_us, t_us))
        if right == 0:
            return 0
        if right == len(self):
            return right - 1
        return right if self.ts_us[right] - t_us < t_us - self.ts_us[right - 1] else right - 1

    def indices_between(self, t0_us: int, t1_us: int) -> range:
        """Indices of the frames with ``t0_us <= ts < t1_us``."""
        lo = int(np.searchsorted(self.ts_us, t0_us, side="left"))
        hi = int(np.searchsorted(self.ts_us, t1_us, side="left"))
        return range(lo, hi)

    def at(self, t_us: int) -> Frame:
        """The frame nearest to ``t_us``."""
        return self[self.index_nearest(t_us)]


def read_times_us(ds: h5py.Dataset) -> np.ndarray:
    """(N,) int64 us from an int64 or (older files) float64 dataset; must be non-decreasing."""
    if ds.ndim != 1 or ds.dtype.kind not in "iuf":
        raise SequenceError(
            f"{h5.describe(ds)}: expected (N,) timestamps, got {ds.shape} {ds.dtype}"
        )
    raw = h5.read(ds)
    if raw.dtype.kind == "f":
        if not np.all(np.isfinite(raw)):
            raise SequenceError(f"{h5.describe(ds)}: non-finite timestamps")
        times = np.rint(raw).astype(np.int64)
    else:
        times = raw.astype(np.int64)
    h5.check_non_decreasing(times, h5.describe(ds))
    return times


@dataclass(frozen=True)
class ImuData:
    """IMU samples with the gaps (NaN values, ts = INT64_MIN) removed.

    Attributes:
        t_us: (K,) int64 us.
        accel_mps2: (K, 3) float64 m/s^2.
        omega_radps: (K, 3) float64 rad/s.
        T_pl_imu: (4, 4) transform of IMU points into the left event camera, or None.
    """

    t_us: np.ndarray
    accel_mps2: np.ndarray
    omega_radps: np.ndarray
    T_pl_imu: np.ndarray | None


def read_imu(group: h5py.Group) -> ImuData:
    """Read ``/ovc/imu`` (small: 400 Hz), dropping the samples of gaps."""
    ts_ds = h5.require_dataset(group, "ts", "iu", (None,))
    n = len(ts_ds)
    accel = h5.read(h5.require_dataset(group, "accel", "f", (n, 3)))
    omega = h5.read(h5.require_dataset(group, "omega", "f", (n, 3)))
    ts = h5.read(ts_ds).astype(np.int64)
    keep = (
        (ts != np.iinfo(np.int64).min)
        & np.all(np.isfinite(accel), axis=1)
        & np.all(np.isfinite(omega), axis=1)
    )
    T = None
    if "calib" in group and "T_to_prophesee_left" in h5.require_group(group, "calib"):
        T_ds = h5.require_dataset(group["calib"], "T_to_prophesee_left", "f", (4, 4))
        T = check_rigid(h5.read(T_ds), h5.describe(T_ds))
    return ImuData(ts[keep], accel[keep].astype(np.float64), omega[keep].astype(np.float64), T)
