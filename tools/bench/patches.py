"""Events-to-patches benchmark: vectorised SBT-Max patches against the per-event Python loop.

Input: one 10 ms window of synthetic events at M3ED's rate (15 M events/s, 150 k events) over a
1280x720 sensor, and N features; the loop (the reference implementation's way) runs on a
subset of the events and its time is scaled to the full window, since it is linear in events.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from evvo.frontend.events import sbt_max_patches, sbt_max_patches_loop

WIDTH, HEIGHT = 1280, 720


def _window(rng: np.random.Generator, n: int, window_us: int):
    return (
        rng.integers(0, WIDTH, n).astype(np.uint16),
        rng.integers(0, HEIGHT, n).astype(np.uint16),
        np.sort(rng.integers(0, window_us, n)).astype(np.int64),
        rng.integers(0, 2, n).astype(np.int8),
    )


def run_patch_benchmark(
    num_features: tuple[int, ...] = (16, 64, 256),
    num_events: int = 150_000,
    loop_events: int = 20_000,
    repeats: int = 5,
    seed: int = 0,
) -> dict:
    rng = np.random.default_rng(seed)
    window_us = 10_000
    x, y, t, p = _window(rng, num_events, window_us)
    rows = []
    for n in num_features:
        centers = np.column_stack([rng.uniform(20, WIDTH - 20, n), rng.uniform(20, HEIGHT - 20, n)])
        sbt_max_patches(x, y, t, p, 0, window_us, centers)  # warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            sbt_max_patches(x, y, t, p, 0, window_us, centers)
            times.append(time.perf_counter() - start)
        fast = statistics.median(times)
        sub = slice(0, loop_events)
        start = time.perf_counter()
        sbt_max_patches_loop(x[sub], y[sub], t[sub], p[sub], 0, window_us, centers[: min(n, 4)])
        loop = (time.perf_counter() - start) * (num_events / loop_events) * (n / min(n, 4))
        rows.append(
            {
                "features": n,
                "events": num_events,
                "vectorised_ms": fast * 1e3,
                "loop_ms_scaled": loop * 1e3,
                "speedup": loop / fast,
                "events_per_s": num_events / fast,
            }
        )
    return {"seed": seed, "window_us": window_us, "rows": rows}


def format_patch_report(result: dict) -> str:
    lines = [
        f"events to SBT-Max patches (10 ms window, {result['rows'][0]['events']:,} events, "
        f"31x31x10, seed {result['seed']})",
        "| features | vectorised ms | per-event loop ms (scaled) | speedup | M events/s |",
        "|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['features']} | {r['vectorised_ms']:.1f} | {r['loop_ms_scaled']:.0f} | "
            f"{r['speedup']:.0f}x | {r['events_per_s'] / 1e6:.1f} |"
        )
    return "\n".join(lines)
