"""Batch benchmark: ``evvo eval-batch`` over 4 ``tiny`` sequences, local-serial against Ray
with 2 workers on this machine (wall time and the ratio).

Sequences: the ``tiny`` preset, seeds 340-343, 2 s each (simulated once, cached); each is run
and evaluated, with the default ``klt`` tracks (light tasks, about 1 s each: the overheads
show) and with ``hybrid`` tracks (the tracker network: compute-bound tasks). "local-serial" is
the local backend with one worker process, "local" its process pool with 2 workers, "ray" a
fresh local Ray instance with 2 CPUs (its start-up time measured separately and included in
the Ray wall time).
"""

from __future__ import annotations

import time
from pathlib import Path

from evvo.config import EvvoConfig, TrackMode, config_to_dict
from evvo.tools.distributed.executors import ExecutorConfig, init_ray
from evvo.tools.evaluate.evaluate import evaluate_batch
from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import cached_sequence

SEEDS = (340, 341, 342, 343)


def run_batch_benchmark(
    work_dir: Path,
    seeds: tuple[int, ...] = SEEDS,
    duration_s: float = 2.0,
    workers: int = 2,
    cache_dir: Path | None = None,
    modes: tuple[str, ...] = ("klt", "hybrid"),
) -> dict:
    sequences = [
        str(
            cached_sequence(
                build_config("tiny", name=f"batch_s{s}", seed=s, duration_s=duration_s), cache_dir
            )
        )
        for s in seeds
    ]
    rows = []
    for mode in modes:
        config = EvvoConfig()
        config.output.progress = False
        config.tracker.mode = TrackMode(mode)
        rows.extend(_mode_rows(mode, sequences, config, Path(work_dir) / mode, workers))
    return {"sequences": len(sequences), "duration_s": duration_s, "rows": rows}


def _mode_rows(
    mode: str, sequences: list[str], config: EvvoConfig, work_dir: Path, workers: int
) -> list[dict]:
    import ray

    rows = []
    for label, executor in (
        ("local-serial", ExecutorConfig("local", 1)),
        ("local", ExecutorConfig("local", workers)),
        ("ray", ExecutorConfig("ray", workers)),
    ):
        start = time.perf_counter()
        startup = 0.0
        if executor.backend == "ray":
            init_ray(executor)  # a fresh instance: its start-up is part of the cost
            startup = time.perf_counter() - start
        summary = evaluate_batch(
            [],
            work_dir / label,
            sequences=sequences,
            config=config_to_dict(config),
            executor=executor,
        )
        if executor.backend == "ray":
            ray.shutdown()
        rows.append(
            {
                "tracks": mode,
                "backend": label,
                "workers": executor.workers,
                "wall_s": time.perf_counter() - start,
                "startup_s": startup,
                "num_ok": summary["summary"]["num_ok"],
                "mean_ate_trans_rmse_m": summary["summary"]["mean_ate_trans_rmse_m"],
            }
        )
    for r in rows:
        r["speedup_vs_serial"] = rows[0]["wall_s"] / r["wall_s"]
    return rows


def format_batch_report(result: dict) -> str:
    lines = [
        f"`evvo eval-batch` over {result['sequences']} `tiny` sequences of "
        f"{result['duration_s']:g} s (run + evaluation each):",
        "",
        "| tracks | backend | workers | wall s | of which Ray start-up s | ok "
        "| speed-up vs serial |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['tracks']} | {r['backend']} | {r['workers']} | {r['wall_s']:.1f} | "
            f"{r['startup_s']:.1f} | "
            f"{r['num_ok']} | {r['speedup_vs_serial']:.2f}x |"
        )
    return "\n".join(lines)
