"""Event streams of an M3ED file: slices by time through ``ms_map_idx``, never the whole array.

``ms_map_idx[k]`` is the first event index with ``t >= k * 1000`` us, so the events of [t0, t1)
start inside millisecond ``t0 // 1000``: one small read of that millisecond's timestamps and a
binary search find the exact boundary. Reads go straight into preallocated arrays
(``read_direct``), so decompression is the cost, not copies.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass

import h5py
import numpy as np

from evvo.errors import SequenceError
from evvo.sequence import h5
from evvo.sequence.chunks import range_reader

log = logging.getLogger(__name__)

US_PER_MS = 1000


@dataclass(frozen=True)
class EventWindow:
    """The events of one camera in [t0_us, t1_us), raw (distorted) pixel grid.

    Attributes:
        x, y: (N,) uint16 pixel column and row.
        t_us: (N,) int64 timestamps, us, sorted.
        p: (N,) int8 polarity, 1 = brightness increase, 0 = decrease.
    """

    t0_us: int
    t1_us: int
    x: np.ndarray
    y: np.ndarray
    t_us: np.ndarray
    p: np.ndarray

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    @property
    def duration_us(self) -> int:
        return self.t1_us - self.t0_us

    @property
    def xy(self) -> np.ndarray:
        """(N, 2) float32 pixel coordinates (u, v)."""
        return np.stack([self.x, self.y], axis=1).astype(np.float32)


def _clean_ms_map(raw: np.ndarray, num_events: int, where: str = "ms_map_idx") -> np.ndarray:
    """int64 copy of ``ms_map_idx`` with the HDF5 zero fill after the last event replaced by N.

    Gotchas handled: uint64 arithmetic wraps (cast first); entries after the last event are 0.
    Only the trailing run of zeros is fill; any other decrease or an entry past N is an error.
    """
    if raw.size and raw.max() > np.uint64(num_events):
        bad = int(np.argmax(raw > np.uint64(num_events)))
        raise SequenceError(f"{where}: entry {bad} points past the {num_events} events")
    ms_map = raw.astype(np.int64)
    nonzero = np.flatnonzero(ms_map)
    if nonzero.size:
        ms_map[nonzero[-1] + 1 :] = num_events  # trailing zero fill
    if ms_map.size > 1 and np.any(np.diff(ms_map) < 0):
        bad = int(np.argmax(np.diff(ms_map) < 0)) + 1
        raise SequenceError(f"{where}: entry {bad} decreases (corrupt index map)")
    return ms_map


class EventStream:
    """Lazy access to ``/<camera>/{x,y,t,p,ms_map_idx}`` of one event camera."""

    def __init__(
        self,
        group: h5py.Group,
        name: str,
        max_events_per_window: int = 20_000_000,
        fast: bool = True,
    ):
        self.name = name
        self.max_events_per_window = max_events_per_window
        self._x = h5.require_dataset(group, "x", "iu", (None,))
        self._y = h5.require_dataset(group, "y", "iu", (None,))
        self._t = h5.require_dataset(group, "t", "iu", (None,))
        self._p = h5.require_dataset(group, "p", "iub", (None,))
        lengths = {len(ds) for ds in (self._x, self._y, self._t, self._p)}
        if len(lengths) != 1:
            raise SequenceError(
                f"{h5.describe(group)}: x, y, t, p have different lengths "
                f"({len(self._x)}, {len(self._y)}, {len(self._t)}, {len(self._p)})"
            )
        self.num_events = len(self._t)
        self._readers = {
            key: range_reader(ds, fast)
            for key, ds in (("x", self._x), ("y", self._y), ("t", self._t), ("p", self._p))
        }
        ms_ds = h5.require_dataset(group, "ms_map_idx", "iu", (None,))
        self._ms_map_name = h5.describe(ms_ds)
        self._ms_map = _clean_ms_map(h5.read(ms_ds), self.num_events, self._ms_map_name)
        if self.num_events:
            self.t_first_us = int(h5.read(self._t, np.s_[0]))
            self.t_last_us = int(h5.read(self._t, np.s_[self.num_events - 1]))
            if self.t_last_us < self.t_first_us:
                raise SequenceError(f"{h5.describe(self._t)}: timestamps are not sorted")
            if self.t_first_us < 0:
                raise SequenceError(f"{h5.describe(self._t)}: negative timestamps")
            if len(self._ms_map) <= self.t_last_us // US_PER_MS:
                raise SequenceError(
                    f"{self._ms_map_name}: {len(self._ms_map)} entries do not cover the events "
                    f"up to t={self.t_last_us} us"
                )
            # after the last event's millisecond every entry is N, whatever the file holds
            self._ms_map[self.t_last_us // US_PER_MS + 1 :] = self.num_events
        else:
            self.t_first_us = self.t_last_us = 0

    def __len__(self) -> int:
        return self.num_events

    def check_index(self, samples: int = 16) -> None:
        """Spot-check ``ms_map_idx`` against ``t`` at ``samples`` milliseconds (cheap).

        Raises SequenceError when an entry does not point at the first event of its millisecond,
        which also catches timestamps that decrease across the sampled boundaries.
        """
        if self.num_events == 0:
            return
        last_ms = self.t_last_us // US_PER_MS
        ms = np.unique(np.linspace(1, max(last_ms, 1), samples).astype(np.int64))
        idx = self._ms_map[ms]
        if np.any((idx == self.num_events) & (ms * US_PER_MS <= self.t_last_us)):
            raise SequenceError(
                f"{self._ms_map_name}: entries end before the last event at {self.t_last_us} us"
            )
        inside = (idx > 0) & (idx < self.num_events)
        ms, idx = ms[inside], idx[inside]
        if len(idx) == 0:
            return
        wanted = np.unique(np.concatenate([idx - 1, idx]))
        t_at = dict(zip(wanted.tolist(), h5.read(self._t, np.s_[wanted]).tolist(), strict=True))
        for k, i in zip(ms.tolist(), idx.tolist(), strict=True):
            if not t_at[i - 1] < k * US_PER_MS <= t_at[i]:
                raise SequenceError(
                    f"{self._ms_map_name}: entry {k} does not match the timestamps in "
                    f"{h5.describe(self._t)} (unsorted timestamps or a broken index map)"
                )

    @property
    def duration_s(self) -> float:
        return (self.t_last_us - self.t_first_us) / 1e6

    def index_at(self, t_us: int) -> int:
        """First event index with ``t >= t_us`` (``num_events`` past the end)."""
        if self.num_events == 0 or t_us > self.t_last_us:
            return self.num_events
        if t_us <= self.t_first_us:
            return 0
        ms = t_us // US_PER_MS
        lo = int(self._ms_map[ms])
        hi = int(self._ms_map[ms + 1]) if ms + 1 < len(self._ms_map) else self.num_events
        if t_us == ms * US_PER_MS or hi <= lo:
            return lo
        t_ms = np.empty(hi - lo, np.int64)
        self._readers["t"].read_into(t_ms, lo, hi)
        if t_ms[0] < ms * US_PER_MS or t_ms[-1] >= (ms + 1) * US_PER_MS:
            raise SequenceError(
                f"{self._ms_map_name}: entry {ms} does not match the timestamps in "
                f"{h5.describe(self._t)}"
            )
        return lo + int(np.searchsorted(t_ms, t_us, side="left"))

    def _read_range(self, lo: int, hi: int, t0_us: int, t1_us: int) -> EventWindow:
        n = hi - lo
        if n < 0:
            raise SequenceError(f"{self._ms_map_name}: inconsistent with the timestamps")
        if n > self.max_events_per_window:
            raise SequenceError(
                f"{h5.describe(self._t)}: window [{t0_us}, {t1_us}) us holds {n} events, more than "
                f"max_events_per_window={self.max_events_per_window}; use shorter windows"
            )
        x = np.empty(n, np.uint16)
        y = np.empty(n, np.uint16)
        t = np.empty(n, np.int64)
        p = np.empty(n, np.int8)
        for key, out in (("t", t), ("x", x), ("y", y), ("p", p)):
            self._readers[key].read_into(out, lo, hi)
        h5.check_non_decreasing(t, h5.describe(self._t), offset=lo)
        return EventWindow(t0_us, t1_us, x, y, t, p)

    def _require_events(self) -> None:
        if self.num_events == 0:
            raise SequenceError(f"{h5.describe(self._t)}: the event array is empty")

    def read(self, t0_us: int, t1_us: int) -> EventWindow:
        """The events with ``t0_us <= t < t1_us``."""
        self._require_events()
        t0_us, t1_us = int(t0_us), int(t1_us)
        if t1_us < t0_us:
            raise SequenceError(f"{self.name}: window end {t1_us} us before its start {t0_us} us")
        return self._read_range(self.index_at(t0_us), self.index_at(t1_us), t0_us, t1_us)

    def windows(
        self, window_us: int, t0_us: int | None = None, t1_us: int | None = None
    ) -> Iterator[EventWindow]:
        """Consecutive windows [t0 + k*window_us, t0 + (k+1)*window_us) up to ``t1_us``.

        Memory is bounded by one window; the last window is shortened to end at ``t1_us``.
        Windows without events are yielded empty, so the caller sees the gap.
        """
        self._require_events()
        if window_us <= 0:
            raise SequenceError(f"{self.name}: window_us must be positive, got {window_us}")
        start = self.t_first_us if t0_us is None else int(t0_us)
        stop = self.t_last_us + 1 if t1_us is None else int(t1_us)
        lo = self.index_at(start)
        while start < stop:
            end = min(start + window_us, stop)
            hi = self.index_at(end)
            yield self._read_range(lo, hi, start, end)
            start, lo = end, hi
