"""``evvo bench``: the performance and accuracy benchmarks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from evvo.cli.base import (
    ConfigOpt,
    JsonOpt,
    NearObjectsOpt,
    SetOpt,
    app,
    handle_errors,
    print_json,
    show_progress,
)


@app.command()
@handle_errors
def bench(
    json_out: JsonOpt = False,
    quick: Annotated[bool, typer.Option("--quick", help="small sizes, for a smoke run")] = False,
    only: Annotated[
        list[str] | None,
        typer.Option(
            "--only",
            help="run only this section (repeatable): data | patches | latency | backend | speed",
        ),
    ] = None,
    num_events: Annotated[
        int | None, typer.Option("--events", help="events in the benchmark file (default 50 M)")
    ] = None,
    workdir: Annotated[
        Path | None,
        typer.Option("--workdir", help="where benchmark files and runs are written (cached)"),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="also write the figures as JSON to this file")
    ] = None,
    tracking: Annotated[
        bool,
        typer.Option(
            "--tracking", help="only the tracking benchmark (held-out sequences, latency)"
        ),
    ] = False,
    pipeline: Annotated[
        bool,
        typer.Option(
            "--pipeline", help="only the odometry benchmark (evvo run + ATE per mode, held out)"
        ),
    ] = False,
    disparity: Annotated[
        bool,
        typer.Option(
            "--disparity", help="only the disparity benchmark (learned vs classical, latency)"
        ),
    ] = False,
    batch: Annotated[
        bool,
        typer.Option("--batch", help="only eval-batch local-serial vs Ray with 2 workers"),
    ] = False,
    seeds: Annotated[
        list[int] | None,
        typer.Option(
            "--seed", help="--pipeline: sequence seed (repeatable; default the held-out 300-302)"
        ),
    ] = None,
    modes: Annotated[
        list[str] | None,
        typer.Option(
            "--mode",
            help="--pipeline: TRACKS/DISPARITY to run, e.g. hybrid/learned (repeatable; "
            "default the paper's table, klt/learned and klt/gt)",
        ),
    ] = None,
    speed: Annotated[
        float | None,
        typer.Option(
            "--speed",
            min=0.01,
            help="--pipeline: motion speed of the simulated sequences (default the preset's, 1)",
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="--pipeline: simulator preset of the sequences (default demo; m3ed: M3ED's "
            "resolution, about 3 min to simulate each second)",
        ),
    ] = None,
    duration_s: Annotated[
        float | None,
        typer.Option("--duration", min=0.1, help="--pipeline: seconds per sequence (default 3)"),
    ] = None,
    near_objects: NearObjectsOpt = 0,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
) -> None:
    """Measure what makes evvo fast or slow. By default every performance section: reading LZF
    event windows (events/s, peak memory), SBT-Max patches against a per-event loop, network
    latency (tracker, disparity; GPU too if present), smoother update per keyframe by window
    size, and evvo run's real-time factor, per-stage time and peak memory per tracking mode.
    Accuracy benchmarks on held-out sequences: --tracking, --disparity, --pipeline (ATE per
    mode); --batch: eval-batch on Ray against a serial run. See docs/benchmarks.md."""
    if batch:
        from evvo.tools.bench.batch import format_batch_report, run_batch_benchmark
        from evvo.tools.distributed.executors import import_ray

        import_ray()
        work = workdir or Path("runs") / "bench-batch"
        if quick:
            result = run_batch_benchmark(work, seeds=(340, 341), duration_s=0.3)
        else:
            result = run_batch_benchmark(work)
        text = format_batch_report(result)
    elif disparity:
        from evvo.config import load_config
        from evvo.tools.bench.disparity import format_disparity_report, run_disparity_benchmark

        cfg = load_config(config_file, overrides or [])
        if quick:
            result = run_disparity_benchmark(
                cfg,
                seeds=(310,),
                duration_s=0.3,
                preset="tiny",
                latency_tracks=(16,),
                latency_repeats=1,
            )
        else:
            result = run_disparity_benchmark(cfg)
        text = format_disparity_report(result)
    elif pipeline:
        from evvo.tools.bench.pipeline import format_pipeline_report, run_pipeline_benchmark

        work = workdir or Path("runs") / "bench-pipeline"
        chosen: dict = {"overrides": tuple(overrides or ())}
        if quick:
            chosen.update(seeds=(300,), modes=(("gt", "gt"), ("klt", "gt")))
            chosen.update(preset="tiny", duration_s=0.5)
        if seeds:
            chosen["seeds"] = tuple(seeds)
        if modes:
            chosen["modes"] = tuple(_mode(m) for m in modes)
        if speed is not None:
            chosen["speed"] = speed
        if preset is not None:
            chosen["preset"] = preset
        if duration_s is not None:
            chosen["duration_s"] = duration_s
        if near_objects:
            chosen["near_objects"] = near_objects
        result = run_pipeline_benchmark(work, **chosen)
        text = format_pipeline_report(result)
    elif tracking:
        from evvo.config import load_config
        from evvo.tools.bench.tracking import format_tracking_report, run_tracking_benchmark

        cfg = load_config(config_file, overrides or [])
        result = run_tracking_benchmark(cfg.tracker)
        text = format_tracking_report(result)
    else:
        from evvo.tools.bench.run import SECTIONS, run_bench

        result, text = run_bench(
            tuple(only) if only else SECTIONS,
            quick,
            num_events,
            workdir,
            progress=show_progress(json_out),
        )
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
    if json_out:
        print_json(result)
    else:
        typer.echo(text)


def _mode(text: str) -> tuple[str, str]:
    """``tracks/disparity`` -> (tracks, disparity), checked against the config's choices."""
    from evvo.config import DisparityMethod, TrackMode
    from evvo.errors import ConfigError

    tracks, _, disparity = text.partition("/")
    track_modes = [m.value for m in TrackMode]
    methods = [m.value for m in DisparityMethod]
    if tracks not in track_modes or disparity not in methods:
        raise ConfigError(
            f"--mode '{text}': expected TRACKS/DISPARITY with TRACKS one of "
            f"{'|'.join(track_modes)} and DISPARITY one of {'|'.join(methods)}"
        )
    return tracks, disparity
