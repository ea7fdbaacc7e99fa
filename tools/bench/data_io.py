"""Data-layer benchmark: events/s reading time windows from an LZF M3ED file, and peak memory.

The benchmark writes (once, cached) an M3ED-layout file with synthetic events through
:class:`evvo.sequence.writer.M3EDWriter`: Poisson arrivals at 15 M events/s (M3ED's order),
positions on moving edges plus uniform noise, so LZF sees data of a realistic structure. Reading
runs in a fresh subprocess per file, so its peak RSS is the reader's alone; two file sizes show
whether memory depends on file size. Decompression alone (h5py ``read_direct`` of whole chunks,
no time search) is measured as the ceiling.

Run: ``evvo bench [--quick] [--events N] [--json]`` or
``python -m evvo.tools.bench.data_io read FILE --window-ms 50`` for one reading pass.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from evvo.progress import ProgressBar
from evvo.resources import library_versions, peak_rss_mb
from evvo.sequence.calib import CameraCalibration
from evvo.sequence.chunks import fast_path_available
from evvo.sequence.writer import EVENT_CHUNK, M3EDWriter

WIDTH, HEIGHT = 1280, 720


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """What the data benchmark measures (recorded in its output)."""

    num_events: int = 50_000_000
    small_events: int = 10_000_000
    rate_events_per_s: float = 15e6
    window_ms: tuple[int, ...] = (10, 50)
    repeats: int = 3
    seed: int = 0

    @classmethod
    def quick(cls) -> BenchSettings:
        return cls(num_events=2_000_000, small_events=500_000, window_ms=(50,), repeats=1)

    def with_events(self, num_events: int) -> BenchSettings:
        return dataclasses.replace(
            self, num_events=num_events, small_events=max(num_events // 5, 1)
        )


def default_workdir() -> Path:
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "evvo" / "bench"


def _event_camera() -> CameraCalibration:
    return CameraCalibration(
        name="prophesee/left",
        intrinsics=np.array([1030.0, 1030.0, 640.0, 360.0]),
        distortion=np.array([-0.08, 0.1, 0.0, 0.0]),
        resolution=(WIDTH, HEIGHT),
        T_pl_cam=np.eye(4),
    )


def synthetic_events(
    rng: np.random.Generator, n: int, t_start_us: float, rate: float
) -> tuple[np.ndarray, ...]:
    """(x, y, t, p) of ``n`` events: 16 moving edges (90 %) and uniform noise (10 %)."""
    t = t_start_us + np.cumsum(rng.exponential(1e6 / rate, n))
    t_us = np.floor(t).astype(np.int64)
    edge = rng.integers(0, 16, n)
    speed_px_per_s = 200.0 + 40.0 * edge
    x = (100.0 * edge + speed_px_per_s * t * 1e-6) % WIDTH + rng.normal(0, 1.5, n)
    y = rng.uniform(0, HEIGHT, n)
    noise = rng.random(n) < 0.1
    x[noise] = rng.uniform(0, WIDTH, noise.sum())
    x = np.clip(x, 0, WIDTH - 1).astype(np.uint16)
    y = np.clip(y, 0, HEIGHT - 1).astype(np.uint16)
    p = (edge % 2).astype(np.int8)
    p[noise] = rng.integers(0, 2, noise.sum())
    return x, y, t_us, p


def write_benchmark_file(
    path: Path, num_events: int, rate: float, seed: int, progress: bool = False
) -> Path:
    """Write ``path`` (an M3ED ``_data.h5``) with ``num_events`` synthetic events, in chunks."""
    rng = np.random.default_rng(seed)
    tmp = path.with_suffix(".partial")
    chunk = 25 * EVENT_CHUNK
    t_next = 0.0
    bar = ProgressBar(progress, num_events, f"writing {path.name}").advance
    with M3EDWriter(tmp, attrs={"generator": "evvo bench"}) as writer:
        appender = writer.add_event_camera(_event_camera())
        written = 0
        while written < num_events:
            n = min(chunk, num_events - written)
            x, y, t, p = synthetic_events(rng, n, t_next, rate)
            appender.append(x, y, t, p)
            t_next = float(t[-1])
            written += n
            bar(n)
    tmp.replace(path)
    return path


def read_pass(path: Path, window_ms: int, fast_io: bool = True) -> dict:
    """One pass over the whole file through the evvo loader, window by window."""
    from evvo.sequence.m3ed import Sequence

    with Sequence.open(path, fast_io=fast_io) as seq:
        stream = seq.events("prophesee/left")
        start = time.perf_counter()
        total = 0
        windows = 0
        for window in stream.windows(window_ms * 1000):
            total += len(window)
            windows += 1
        seconds = time.perf_counter() - start
    return {"events": total, "windows": windows, "seconds": seconds}


def decompress_pass(path: Path) -> dict:
    """The ceiling: all four event datasets read chunk-aligned with read_direct, no time logic."""
    with h5py.File(path, "r") as f:
        g = f["prophesee/left"]
        n = len(g["t"])
        step = 25 * EVENT_CHUNK
        bufs = {k: np.empty(step, g[k].dtype) for k in ("x", "y", "t", "p")}
        start = time.perf_counter()
        for lo in range(0, n, step):
            hi = min(lo + step, n)
            for key, buf in bufs.items():
                g[key].read_direct(buf, np.s_[lo:hi], np.s_[0 : hi - lo])
        seconds = time.perf_counter() - start
    return {"events": n, "seconds": seconds}


def _measure_file(path: Path, window_ms: int, repeats: int, mode: str) -> dict:
    """Run ``repeats`` passes in a fresh interpreter; median events/s and its peak RSS.

    ``mode``: ``read`` (loader, liblzf when installed), ``read-h5py`` (loader, HDF5 filter),
    ``decompress`` (h5py read_direct of whole chunks, no time search).
    """
    cmd = [
        sys.executable,
        "-m",
        "evvo.tools.bench.data_io",
        mode,
        str(path),
        "--window-ms",
        str(window_ms),
        "--repeats",
        str(repeats),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark subprocess failed: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout)


def run_data_benchmark(
    settings: BenchSettings, workdir: Path | None = None, progress: bool = False
) -> dict:
    """Write (or reuse) the two benchmark files and measure reading them."""
    workdir = Path(workdir) if workdir is not None else default_workdir()
    workdir.mkdir(parents=True, exist_ok=True)
    files = {}
    for label, n in (("small", settings.small_events), ("large", settings.num_events)):
        path = workdir / f"bench_{n}_s{settings.seed}_data.h5"
        if not path.exists():
            write_benchmark_file(path, n, settings.rate_events_per_s, settings.seed, progress)
        files[label] = path
    readers = ["read", "read-h5py"] if fast_path_available() else ["read-h5py"]
    results = []
    for mode in readers:
        for window_ms in settings.window_ms:
            for label, path in files.items():
                m = _measure_file(path, window_ms, settings.repeats, mode)
                reader = "liblzf" if mode == "read" else "h5py"
                m.update(file=label, window_ms=window_ms, reader=reader)
                results.append(m)
    ceiling = _measure_file(files["large"], 0, settings.repeats, "decompress")
    return {
        "settings": dataclasses.asdict(settings),
        "machine": machine_info(),
        "files": {k: {"path": str(v), "bytes": v.stat().st_size} for k, v in files.items()},
        "read": results,
        "decompress_only": ceiling,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What the figures depend on: CPU, core count, library versions, GPU if any."""
    import torch

    versions = library_versions()
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "gtsam": versions["gtsam"],
        "opencv": versions["opencv"],
        "evvo_commit": versions["evvo_commit"],
        "cpu_count": os.cpu_count(),
        "python": versions["python"],
        "numpy": versions["numpy"],
        "scipy": versions["scipy"],
        "h5py": versions["h5py"],
        "hdf5": h5py.version.hdf5_version,
        "python_lzf": fast_path_available(),
    }


def format_report(result: dict) -> str:
    s = result["settings"]
    lines = [
        f"data layer: reading LZF time windows ({s['num_events']:,} / {s['small_events']:,} "
        f"events, seed {s['seed']}, median of {s['repeats']}, one core)",
        "| reader | file | events | window | M events/s | peak RSS MB | RSS before reading MB |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["read"]:
        lines.append(
            f"| {r['reader']} | {r['file']} | {r['events']:,} | {r['window_ms']} ms | "
            f"{r['events_per_s'] / 1e6:.1f} | {r['peak_rss_mb']:.0f} | {r['base_rss_mb']:.0f} |"
        )
    c = result["decompress_only"]
    lines.append(
        "h5py alone (read_direct of whole chunks through the HDF5 LZF filter, no time search): "
        f"{c['events_per_s'] / 1e6:.1f} M events/s"
    )
    for label, f in result["files"].items():
        lines.append(f"{label} file: {f['path']} ({f['bytes'] / 1e6:.0f} MB)")
    return "\n".join(lines)


def _main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["read", "read-h5py", "decompress"])
    parser.add_argument("path", type=Path)
    parser.add_argument("--window-ms", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    base = peak_rss_mb()
    passes = [
        decompress_pass(args.path)
        if args.mode == "decompress"
        else read_pass(args.path, args.window_ms, fast_io=args.mode == "read")
        for _ in range(args.repeats)
    ]
    seconds = statistics.median(p["seconds"] for p in passes)
    out = {
        "events": passes[0]["events"],
        "seconds": seconds,
        "events_per_s": passes[0]["events"] / seconds,
        "peak_rss_mb": peak_rss_mb(),
        "base_rss_mb": base,
    }
    if args.mode != "decompress":
        out["windows"] = passes[0]["windows"]
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    _main()
