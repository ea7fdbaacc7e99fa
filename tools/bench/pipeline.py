"""Visual-odometry benchmark: ``evvo run`` + ATE on held-out simulated sequences, per mode.

Held-out sequences: the ``demo`` preset (320x180 events, 320x200 frames, M3ED-like
side-by-side rig), seeds 300-302 (never used for training or tuning), 3 s each at motion speed
1. Each (tracks, disparity) mode runs with the default config otherwise; the ATE is after SE3
alignment at the GT's own 10 Hz stamps. The real-time factor is compute time / sequence time on
this machine, with the per-stage breakdown from run.json.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from evvo.config import load_config
from evvo.errors import EvvoError
from evvo.outputs import RUN_INFO, TRAJECTORY
from evvo.pipeline import run_pipeline
from evvo.tools.evaluate.evaluate import evaluate_files
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import cached_sequence

SEEDS = (300, 301, 302)
# the paper's Stereo-VO table rows, KLT with the learned depth (the README's advice for
# 320 px) and KLT with GT depth for reference
MODES = (
    ("gt", "gt"),
    ("gt", "learned"),
    ("hybrid", "gt"),
    ("hybrid", "learned"),
    ("klt", "learned"),
    ("klt", "classical"),
    ("klt", "gt"),
)


def run_pipeline_benchmark(
    work_dir: Path,
    seeds: tuple[int, ...] = SEEDS,
    modes: tuple[tuple[str, str], ...] = MODES,
    duration_s: float = 3.0,
    preset: str = "demo",
    cache_dir: Path | None = None,
    overrides: tuple[str, ...] = (),
    speed: float | None = None,
    near_objects: int = 0,
) -> dict:
    """``speed``: the simulated motion's speed factor (None: the preset's, 1);
    ``near_objects``: that many small objects 1-2.2 m ahead in each sequence (large
    disparities; ``evvo simulate --near-objects``)."""
    rows = []
    for seed in seeds:
        sim = build_config(
            preset,
            name=f"vo_heldout_s{seed}",
            seed=seed,
            duration_s=duration_s,
            speed=speed,
            near_objects=near_objects,
        )
        data = cached_sequence(sim, cache_dir)
        for tracks, disparity in modes:
            cfg = load_config(
                None, [f"tracker.mode={tracks}", f"disparity.method={disparity}", *overrides]
            )
            seq_dir = (
                f"s{seed}"
                + (f"-speed{speed:g}" if speed is not None else "")
                + (f"-{preset}" if preset != "demo" else "")
                + (f"-near{near_objects}" if near_objects else "")
            )
            run_dir = Path(work_dir) / seq_dir / f"{tracks}-{disparity}"
            info = run_pipeline(str(data), cfg, run_dir)
            try:
                ev = evaluate_files(run_dir / TRAJECTORY, sequence=str(data)).to_dict()
                error = None
            except EvvoError as err:  # e.g. a trajectory that never moved: no ATE, keep going
                nan = float("nan")
                ev = {"ate_trans_rmse_m": nan, "path_length_m": nan, "rpe_trans_rmse_m": nan}
                error = str(err)
            rows.append(
                {
                    "seed": seed,
                    "tracks": tracks,
                    "disparity": disparity,
                    "error": error,
                    "ate_trans_rmse_m": ev["ate_trans_rmse_m"],
                    "ate_pct_of_path": 100 * ev["ate_trans_rmse_m"] / ev["path_length_m"],
                    "path_length_m": ev["path_length_m"],
                    "rpe_trans_rmse_m": ev["rpe_trans_rmse_m"],
                    "realtime_factor": info["realtime_factor"],
                    "timings_s": info["timings_s"],
                    "processed_s": info["processed_s"],
                    "num_failures": info["num_failures"],
                    "resets": info["counts"]["resets"],
                    "num_landmarks": info["num_landmarks"],
                    "peak_rss_mb": info["peak_rss_mb"],
                }
            )
    return {
        "preset": preset,
        "seeds": list(seeds),
        "duration_s": duration_s,
        "speed": speed,
        "near_objects": near_objects,
        "rows": rows,
    }


def summarise(result: dict) -> list[dict]:
    """Means over the seeds, one row per mode."""
    out = []
    modes = dict.fromkeys((r["tracks"], r["disparity"]) for r in result["rows"])
    for tracks, disparity in modes:
        rows = [r for r in result["rows"] if (r["tracks"], r["disparity"]) == (tracks, disparity)]
        stages = sorted({k for r in rows for k in r["timings_s"] if k != "total"})
        out.append(
            {
                "tracks": tracks,
                "disparity": disparity,
                "ate_trans_rmse_m": statistics.mean(r["ate_trans_rmse_m"] for r in rows),
                "ate_pct_of_path": statistics.mean(r["ate_pct_of_path"] for r in rows),
                "realtime_factor": statistics.mean(r["realtime_factor"] for r in rows),
                "stage_s_per_s": {
                    k: statistics.mean(r["timings_s"].get(k, 0.0) / r["processed_s"] for r in rows)
                    for k in stages
                },
                "failures": sum(r["num_failures"] for r in rows),
                "resets": sum(r["resets"] for r in rows),
                "peak_rss_mb": max(r["peak_rss_mb"] for r in rows),
            }
        )
    return out


def format_pipeline_report(result: dict) -> str:
    lines = [
        f"Visual odometry on held-out `{result['preset']}` sequences (seeds "
        f"{', '.join(map(str, result['seeds']))}, {result['duration_s']:g} s each"
        + (f", motion speed {result['speed']:g}" if result.get("speed") else "")
        + (f", near objects: {result['near_objects']}" if result.get("near_objects") else "")
        + "); means over "
        "the seeds; ATE after SE3 alignment at the GT stamps:",
        "",
        "| tracks | disparity | ATE RMSE [m] | ATE [% path] | real-time factor | per-stage s/s "
        "| failures (resets) | peak RSS [MB] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summarise(result):
        stages = ", ".join(f"{k} {v:.2f}" for k, v in r["stage_s_per_s"].items())
        lines.append(
            f"| {r['tracks']} | {r['disparity']} | {r['ate_trans_rmse_m']:.4f} | "
            f"{r['ate_pct_of_path']:.2f} | {r['realtime_factor']:.2f} | {stages} | "
            f"{r['failures']} ({r['resets']}) | {r['peak_rss_mb']:.0f} |"
        )
    lines += ["", "| seed | tracks | disparity | ATE RMSE [m] | ATE [% path] | path [m] |"]
    lines.append("|---|---|---|---|---|---|")
    for r in result["rows"]:
        note = f" ({r['error']})" if r.get("error") else ""
        lines.append(
            f"| {r['seed']} | {r['tracks']} | {r['disparity']} | {r['ate_trans_rmse_m']:.4f} | "
            f"{r['ate_pct_of_path']:.2f}{note} | {r['path_length_m']:.2f} |"
        )
    return "\n".join(lines)


# tracking modes of the speed benchmark, each with the default disparity (classical)
SPEED_MODES = ("gt", "klt", "events", "hybrid")


def run_in_subprocess(data: Path, run_dir: Path, args: tuple[str, ...] = ()) -> dict:
    """``evvo run`` in a fresh process (so its peak memory is its own); returns run.json.

    Raises:
        EvvoError: the run failed (its stderr's last line is the message).
    """
    import json
    import subprocess
    import sys

    from evvo.errors import EvvoError

    cmd = [sys.executable, "-m", "evvo.cli", "run", "-s", str(data), "-o", str(run_dir), *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    info_path = Path(run_dir) / RUN_INFO
    if done.returncode != 0 or not info_path.is_file():
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise EvvoError(f"evvo run {' '.join(args)} failed ({done.returncode}): {tail}")
    return json.loads(info_path.read_text())


def run_speed_benchmark(
    work_dir: Path,
    modes: tuple[str, ...] = SPEED_MODES,
    preset: str = "demo",
    seed: int = 320,
    duration_s: float = 12.0,
    short_s: float = 3.0,
    memory_modes: tuple[str, ...] = ("klt", "hybrid"),
    cache_dir: Path | None = None,
) -> dict:
    """Real-time factor, per-stage time and peak memory of ``evvo run`` per tracking mode on the
    first ``short_s`` of one held-out sequence, each run in its own process; then the peak
    memory of the whole ``duration_s`` against the short run (memory must not grow with the
    sequence length)."""
    sim = build_config(preset, name=f"mem_s{seed}", seed=seed, duration_s=duration_s)
    data = cached_sequence(sim, cache_dir)
    rows = []
    for mode in modes:
        info = run_in_subprocess(
            data, Path(work_dir) / f"{mode}-{short_s:g}s", ("--tracks", mode, "--t1", f"{short_s}")
        )
        rows.append(_speed_row(mode, info))
    memory = []
    for mode in memory_modes:
        short = next((r for r in rows if r["tracks"] == mode), None)
        if short is None:
            continue
        info = run_in_subprocess(data, Path(work_dir) / f"{mode}-full", ("--tracks", mode))
        memory.append(
            {
                "tracks": mode,
                "short_s": short["processed_s"],
                "short_peak_rss_mb": short["peak_rss_mb"],
                "long_s": info["processed_s"],
                "long_peak_rss_mb": info["peak_rss_mb"],
                "long_realtime_factor": info["realtime_factor"],
            }
        )
    return {"preset": preset, "seed": seed, "rows": rows, "memory": memory}


def _speed_row(mode: str, info: dict) -> dict:
    timings = info["timings_s"]
    return {
        "tracks": mode,
        "disparity": info["disparity"],
        "processed_s": info["processed_s"],
        "realtime_factor": info["realtime_factor"],
        "stage_s_per_s": {
            k: v / info["processed_s"] for k, v in sorted(timings.items()) if k != "total"
        },
        "peak_rss_mb": info["peak_rss_mb"],
        "num_failures": info["num_failures"],
    }


def format_speed_report(result: dict) -> str:
    lines = [
        f"`evvo run` per tracking mode, first {result['rows'][0]['processed_s']:.1f} s of "
        f"held-out `{result['preset']}` seed {result['seed']}, one process per run:",
        "",
        "| tracks | disparity | real-time factor | per-stage s/s | peak RSS [MB] | failures |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in r["stage_s_per_s"].items())
        lines.append(
            f"| {r['tracks']} | {r['disparity']} | {r['realtime_factor']:.2f} | {stages} | "
            f"{r['peak_rss_mb']:.0f} | {r['num_failures']} |"
        )
    if result["memory"]:
        lines += [
            "",
            "| tracks | short run [s] | peak RSS [MB] | long run [s] | peak RSS [MB] "
            "| long-run real-time factor |",
            "|---|---|---|---|---|---|",
        ]
        for m in result["memory"]:
            lines.append(
                f"| {m['tracks']} | {m['short_s']:.1f} | {m['short_peak_rss_mb']:.0f} | "
                f"{m['long_s']:.1f} | {m['long_peak_rss_mb']:.0f} | "
                f"{m['long_realtime_factor']:.2f} |"
            )
    return "\n".join(lines)
