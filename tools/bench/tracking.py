"""Tracking benchmark: klt / events / hybrid on held-out simulated sequences at three speeds,
and the network's step latency for 16/64/256 features (cpu and paper presets, 2 threads).

Held-out sequences: the ``tiny`` preset, seeds 200-202 (training uses 100-114), 1 s each,
motion speed 1, 4 and 8, on both rigs: ``aligned`` (frames and events share pixels, as in the
paper's experiments) and ``m3ed`` (side by side; the tracker works in the rectified pair with the
GT disparity). The median per-frame image motion of the GT tracks is reported beside each row.
"""

from __future__ import annotations

import functools
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from evvo.config import TrackerConfig
from evvo.frontend.nets.blocks import for_inference
from evvo.frontend.nets.tracker_net import TrackerNet
from evvo.frontend.weights import inference_precision, native_bfloat16
from evvo.sequence.tracks_gt import TracksGroundTruth
from evvo.tools.evaluate.tracking import evaluate_tracks
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import cached_sequence

SPEEDS = (1.0, 4.0, 8.0)
SEEDS = (200, 201, 202)
RIGS = ("aligned", "m3ed")


def pixel_motion_per_frame(tracks_path: Path, frame_period_us: int = 40_000) -> float:
    """Median GT image motion between consecutive frames, px."""
    gt = TracksGroundTruth(tracks_path)
    steps = []
    for k in range(len(gt)):
        tr = gt.track(k)
        at_frames = (tr.t_us % frame_period_us == 0) & tr.visible["ovc/left"]
        uv = tr.uv["ovc/left"][at_frames]
        if len(uv) > 1:
            steps.extend(np.linalg.norm(np.diff(uv, axis=0), axis=1).tolist())
    return float(np.median(steps)) if steps else 0.0


def run_tracking_benchmark(
    config: TrackerConfig,
    cache_dir: Path | None = None,
    latency_features: tuple[int, ...] = (16, 64, 256),
    latency_repeats: int = 5,
) -> dict:
    rows = []
    for rig in RIGS:
        rows.extend(_rig_rows(config, rig, cache_dir))
    return {"rows": rows, "latency": step_latency(latency_features, repeats=latency_repeats)}


def _rig_rows(config: TrackerConfig, rig: str, cache_dir: Path | None) -> list[dict]:
    rows = []
    for speed, seed in zip(SPEEDS, SEEDS, strict=True):
        suffix = "" if rig == "aligned" else f"_{rig}"
        sim = build_config(
            "tiny",
            name=f"heldout_s{seed}_v{speed:g}{suffix}",
            seed=seed,
            duration_s=1.0,
            speed=speed,
            rig=rig,
        )
        data = cached_sequence(sim, cache_dir)
        motion = pixel_motion_per_frame(data.parent / f"{sim.name}_tracks_gt.h5")
        for mode in ("klt", "events", "hybrid"):
            m = evaluate_tracks(str(data), None, mode, config)
            rows.append(
                {
                    "rig": rig,
                    "speed": speed,
                    "seed": seed,
                    "px_per_frame": motion,
                    "mode": mode,
                    "expected_feature_age": m["expected_feature_age"],
                    "feature_age": m["feature_age"],
                    "inlier_ratio": m["inlier_ratio"],
                    "num_tracks": m["num_tracks"],
                    "zero_motion_expected_feature_age": m["zero_motion_expected_feature_age"],
                }
            )
    return rows


# the paper's GPU figure for the tracker: 17 ms per step for 19.7 patches on average
PAPER_GPU_STEP_MS = 17.0


@torch.no_grad()
def step_latency(
    features=(16, 64, 256), presets=("cpu", "paper"), repeats=5, device: str = "cpu"
) -> list[dict]:
    """Median time of one batched tracker step (template encoded once), 2 CPU threads or on
    ``device`` (e.g. ``cuda``, synchronised); the network as the pipeline runs it, in float32,
    and for the ``cpu`` preset also in bfloat16 where ``device`` computes it natively
    (``tracker.precision``)."""
    torch.set_num_threads(2)
    out = []
    for preset, precision in precisions_to_time(presets, device):
        net = for_inference(TrackerNet.from_preset(preset)).to(device)
        for n in features:
            with inference_precision(precision, torch.device(device)):
                template = net.encode_template(torch.rand(n, 1, 31, 31, device=device))
                events = torch.rand(n, 10, 31, 31, device=device)
                _, state = net(template, events)  # warm-up, state allocated
            step = functools.partial(in_precision, precision, device, net, template, events, state)
            ms = median_ms(step, repeats, device)
            out.append(
                {
                    "preset": preset,
                    "features": n,
                    "device": device,
                    "precision": precision,
                    "step_ms": ms,
                }
            )
    return out


def in_precision(precision: str, device: str, fn, *args):
    """``fn(*args)`` in ``precision`` on ``device`` (:func:`inference_precision`)."""
    with inference_precision(precision, torch.device(device)):
        return fn(*args)


def precisions_to_time(presets, device: str) -> list[tuple[str, str]]:
    """(preset, precision) pairs a latency benchmark times: every preset in float32, the
    ``cpu`` one also in bfloat16 where ``device`` computes it natively."""
    pairs = [(preset, "float32") for preset in presets]
    if "cpu" in presets and native_bfloat16(device):
        pairs.insert(list(presets).index("cpu") + 1, ("cpu", "bfloat16"))
    return pairs


def median_ms(fn, repeats: int, device: str = "cpu", budget_s: float | None = None) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after a warm-up, ms (CUDA work
    synchronised); with ``budget_s``, fewer calls (at least one) once they took that long (the
    ``paper`` presets on a CPU: a minute per call)."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
        if budget_s is not None and sum(times) >= budget_s:
            break
    return 1e3 * statistics.median(times)


def format_tracking_report(result: dict) -> str:
    lines = [
        "| rig | speed | px/frame | mode | expected FA | FA | inlier ratio | tracks "
        "| zero-motion EFA |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['rig']} | {r['speed']:g} | {r['px_per_frame']:.1f} | {r['mode']} | "
            f"{r['expected_feature_age']:.3f} | {r['feature_age']:.3f} | {r['inlier_ratio']:.3f} | "
            f"{r['num_tracks']} | {r['zero_motion_expected_feature_age']:.3f} |"
        )
    return "\n".join([*lines, "", format_step_latency(result["latency"])])


def format_step_latency(rows: list[dict]) -> str:
    return latency_table(rows, ("features", "step_ms", "step ms"), ("19.7", PAPER_GPU_STEP_MS))


def latency_table(rows: list[dict], keys: tuple[str, str, str], paper: tuple[str, float]) -> str:
    """Markdown table of latency rows: ``keys`` = (count key, ms key, ms column title);
    ``paper`` = (the paper's count, its GPU ms) as the reference row."""
    count, ms, title = keys
    lines = [f"| preset | {count} | device | precision | {title} |", "|---|---|---|---|---|"]
    lines += [
        f"| {r['preset']} | {r[count]} | {r.get('device', 'cpu')} | "
        f"{r.get('precision', 'float32')} | {r[ms]:.1f} |"
        for r in rows
    ]
    lines.append(f"| paper (GPU, reference) | {paper[0]} | cuda | not stated | {paper[1]:g} |")
    return "\n".join(lines)
