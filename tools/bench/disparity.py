"""Disparity benchmark: learned vs classical on held-out simulated sequences, and latency.

Held-out sequences: the ``demo`` preset (M3ED-like side-by-side rig), seeds 310-312 (training
uses 150-159), 2 s each at motion speeds 1, 2 and 4. Metrics at every frame against the GT
tracks' disparity (``evvo eval-disparity``). Latency: one batched forward of the network for
16/64/256 tracks (``cpu`` and ``paper`` presets, torch CPU, 2 threads), median after a warm-up.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from evvo.config import EvvoConfig
from evvo.frontend.nets.blocks import for_inference
from evvo.frontend.nets.disparity_net import DisparityNet
from evvo.tools.bench.tracking import in_precision, latency_table, median_ms, precisions_to_time
from evvo.tools.evaluate.disparity import evaluate_disparity
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import cached_sequence

SEEDS = (310, 311, 312)
SPEEDS = (1.0, 2.0, 4.0)
PAPER_M3ED = {"mae_px": 0.813, "rmse_px": 1.209, "pe1": 0.269, "pe4": 0.011}


def run_disparity_benchmark(
    config: EvvoConfig | None = None,
    cache_dir: Path | None = None,
    seeds: tuple[int, ...] = SEEDS,
    duration_s: float = 2.0,
    preset: str = "demo",
    latency_tracks: tuple[int, ...] = (16, 64, 256),
    latency_repeats: int = 5,
) -> dict:
    config = config or EvvoConfig()
    rows = []
    for seed, speed in zip(seeds, SPEEDS, strict=False):
        sim = build_config(
            preset, name=f"disp_heldout_s{seed}", seed=seed, duration_s=duration_s, speed=speed
        )
        data = cached_sequence(sim, cache_dir)
        for method in ("learned", "classical"):
            m = evaluate_disparity(str(data), None, method, config)
            rows.append({"seed": seed, "speed": speed, "method": method, **m})
    return {
        "preset": preset,
        "rows": rows,
        "paper_m3ed": PAPER_M3ED,
        "latency": latency(latency_tracks, repeats=latency_repeats),
    }


# the paper's GPU figure for the disparity module: 8.7 ms for 16 tracks
PAPER_GPU_16_TRACKS_MS = 8.7

LATENCY_BUDGET_S = 20.0  # per preset and size: a paper-preset CPU call takes 7-115 s


@torch.no_grad()
def latency(
    tracks=(16, 64, 256), presets=("cpu", "paper"), repeats=5, device: str = "cpu"
) -> list[dict]:
    """Median time of one batched forward for N tracks, 2 CPU threads or on ``device``, with
    each preset's input sizes (``paper``: 63x63 template, 126x63 strip); the ``cpu`` preset
    also in bfloat16 where ``device`` computes it natively (``tracker.precision``)."""
    torch.set_num_threads(2)
    out = []
    for preset, precision in precisions_to_time(presets, device):
        net = for_inference(DisparityNet.from_preset(preset)).to(device)
        for n in tracks:
            p = net.patch
            template = torch.rand(n, 3, p, p, device=device)
            strip = torch.rand(n, 2 * net.num_bins, 2 * p, p, device=device)
            forward = functools.partial(in_precision, precision, device, net, template, strip)
            ms = median_ms(forward, repeats, device, budget_s=LATENCY_BUDGET_S)
            out.append(
                {"preset": preset, "tracks": n, "device": device, "precision": precision, "ms": ms}
            )
    return out


def format_latency(rows: list[dict]) -> str:
    return latency_table(rows, ("tracks", "ms", "forward ms"), ("16", PAPER_GPU_16_TRACKS_MS))


def _pooled(parts: list[dict]) -> dict:
    """Metrics of several sequences' points together: MAE, 1PE, 4PE weighted by their point
    counts, RMSE from the pooled squared errors."""
    n = np.array([p["num_points"] for p in parts], np.float64)
    return {
        **{
            k: float(np.average([p[k] for p in parts], weights=n)) for k in ("mae_px", "pe1", "pe4")
        },
        "rmse_px": float(np.sqrt(np.average([p["rmse_px"] ** 2 for p in parts], weights=n))),
        "num_points": int(n.sum()),
    }


def summarise(result: dict) -> list[dict]:
    out = []
    for method in ("learned", "classical"):
        rows = [r for r in result["rows"] if r["method"] == method and r["num_points"]]
        pooled = _pooled(rows)
        weights = [r["num_points"] for r in rows]
        coverage = float(np.average([r["coverage"] for r in rows], weights=weights))
        out.append({"method": method, **pooled, "coverage": coverage})
        # what the pipeline keeps (coverage: the share of the points with a prediction)
        kept = [r["kept_by_max_sigma"] for r in rows if r.get("kept_by_max_sigma")]
        kept = [k for k in kept if k["num_points"]]
        if kept:
            row = _pooled(kept)
            row["coverage"] = row["num_points"] / pooled["num_points"]
            out.append({"method": f"{method}, sigma <= {kept[0]['max_sigma_px']:g} px", **row})
    return out


def format_disparity_report(result: dict) -> str:
    lines = [
        "| method | MAE [px] | RMSE [px] | 1PE | 4PE | coverage | points |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in summarise(result):
        lines.append(
            f"| {r['method']} | {r['mae_px']:.3f} | {r['rmse_px']:.3f} | {r['pe1']:.3f} | "
            f"{r['pe4']:.3f} | {r['coverage']:.2f} | {r['num_points']} |"
        )
    p = result["paper_m3ed"]
    lines.append(
        f"| paper, learned, M3ED (reference) | {p['mae_px']} | {p['rmse_px']} | {p['pe1']} | "
        f"{p['pe4']} | | |"
    )
    lines += ["", "| seed | speed | method | MAE [px] | RMSE [px] | 1PE | 4PE | points |"]
    lines.append("|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        if r["num_points"]:
            lines.append(
                f"| {r['seed']} | {r['speed']:g} | {r['method']} | {r['mae_px']:.3f} | "
                f"{r['rmse_px']:.3f} | {r['pe1']:.3f} | {r['pe4']:.3f} | {r['num_points']} |"
            )
    return "\n".join([*lines, "", format_latency(result["latency"])])
