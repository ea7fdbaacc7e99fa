"""Range readers for 1-D chunked event datasets.

Two implementations with one interface, ``read_into(out, lo, hi)``:

- :class:`LzfChunkReader` reads the raw LZF chunks (``read_direct_chunk``) and decompresses them
  with liblzf (the optional ``python-lzf`` package, ``pip install evvo[fast]``). Measured here it
  is 2-4x faster than HDF5's filter pipeline for the same bytes; the chunk under the end of a
  window stays decoded for the next window.
- :class:`H5RangeReader` is plain h5py ``read_direct`` (used when ``python-lzf`` is missing or a
  dataset is not plain LZF-chunked: other filters, shuffle, non-native byte order).
"""

from __future__ import annotations

import logging
import sys

import h5py
import numpy as np

from evvo.errors import SequenceError
from evvo.sequence import h5

try:  # optional accelerator
    import lzf as _lzf
except ImportError:  # pragma: no cover - depends on the installation
    _lzf = None

log = logging.getLogger(__name__)

_NATIVE = "<" if sys.byteorder == "little" else ">"


class H5RangeReader:
    """``dataset[lo:hi]`` through h5py, into a caller's buffer."""

    def __init__(self, dataset: h5py.Dataset):
        self.dataset = dataset

    def read_into(self, out: np.ndarray, lo: int, hi: int) -> None:
        h5.read_into(self.dataset, out, lo, hi)


class LzfChunkReader:
    """``dataset[lo:hi]`` by decompressing the raw LZF chunks with liblzf."""

    def __init__(self, dataset: h5py.Dataset):
        self.dataset = dataset
        self.chunk = int(dataset.chunks[0])
        self.length = int(dataset.shape[0])
        self.dtype = dataset.dtype
        self._chunk_bytes = self.chunk * self.dtype.itemsize
        self._cache: dict[int, np.ndarray] = {}  # the two most recent boundary chunks

    @staticmethod
    def supports(dataset: h5py.Dataset) -> bool:
        """True when the dataset is 1-D, chunked, LZF-only and natively ordered."""
        if _lzf is None or dataset.chunks is None or dataset.ndim != 1:
            return False
        plist = dataset.id.get_create_plist()
        filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
        byteorder = dataset.dtype.byteorder
        return filters == [h5py.h5z.FILTER_LZF] and byteorder in ("=", "|", _NATIVE)

    def _decode(self, index: int) -> np.ndarray:
        """(chunk,) array of chunk ``index`` (the last chunk is stored full-size too)."""
        try:
            mask, raw = self.dataset.id.read_direct_chunk((index * self.chunk,))
        except (OSError, ValueError, KeyError) as err:
            raise SequenceError(
                f"{h5.describe(self.dataset)}: cannot read chunk {index} ({err})"
            ) from None
        if mask & 1:  # the filter was skipped for this chunk: stored raw
            data = raw
        else:
            try:
                data = _lzf.decompress(raw, self._chunk_bytes + 1)
            except ValueError:
                data = None
            if data is None or len(data) != self._chunk_bytes:
                raise SequenceError(
                    f"{h5.describe(self.dataset)}: cannot read data (chunk {index} is corrupt)"
                )
        return np.frombuffer(data, dtype=self.dtype)

    def _chunk(self, index: int) -> np.ndarray:
        values = self._cache.get(index)
        if values is None:
            values = self._decode(index)
            if len(self._cache) >= 2:
                self._cache.pop(next(iter(self._cache)))
            self._cache[index] = values
        return values

    def read_into(self, out: np.ndarray, lo: int, hi: int) -> None:
        if hi <= lo:
            return
        if lo < 0 or hi > self.length:
            raise SequenceError(f"{h5.describe(self.dataset)}: range [{lo}, {hi}) out of bounds")
        C = self.chunk
        first, last = lo // C, (hi - 1) // C
        for index in range(first, last + 1):
            a, b = max(lo, index * C), min(hi, (index + 1) * C)
            # Boundary chunks are reused by the next window (and the time search): cache them.
            values = self._chunk(index) if index in (first, last) else self._decode(index)
            out[a - lo : b - lo] = values[a - index * C : b - index * C]


def range_reader(dataset: h5py.Dataset, fast: bool = True) -> H5RangeReader | LzfChunkReader:
    """The fastest reader that can serve ``dataset``."""
    if fast and LzfChunkReader.supports(dataset):
        return LzfChunkReader(dataset)
    return H5RangeReader(dataset)


def fast_path_available() -> bool:
    return _lzf is not None
