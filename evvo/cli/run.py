"""``evvo run``: the odometry pipeline on one sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from evvo.cli.base import (
    ConfigOpt,
    DataRootOpt,
    DisparityOpt,
    JsonOpt,
    SequenceOpt,
    SetOpt,
    T0Opt,
    T1Opt,
    TracksOpt,
    app,
    handle_errors,
    print_json,
    run_config,
    show_progress,
)


@app.command()
@handle_errors
def run(
    sequence: SequenceOpt,
    data_root: DataRootOpt = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="output folder (default runs/<name>)")
    ] = None,
    t0: T0Opt = None,
    t1: T1Opt = None,
    tracks: TracksOpt = None,
    disparity: DisparityOpt = None,
    rerun_file: Annotated[
        Path | None, typer.Option("--rerun", help="also record a rerun .rrd file here")
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Visual odometry on a sequence: the pose of the left event camera at every tracker step.

    Writes OUT/trajectory.tum (TUM, s; world = the event camera at the first processed time),
    keyframes.tum, landmarks.ply and run.json (config, timings, realtime_factor, counts,
    failures). Evaluate with: evvo eval --est OUT/trajectory.tum --sequence SEQ.
    """
    from evvo.pipeline import run_pipeline
    from evvo.sequence.naming import resolve_sequence

    cfg = run_config(config_file, overrides or [], tracks, disparity, t0, t1)
    if rerun_file is None and cfg.output.rerun_path is not None:
        rerun_file = cfg.output.rerun_path
    out = out if out is not None else Path("runs") / resolve_sequence(sequence, data_root).name
    show_bar = cfg.output.progress and show_progress(json_out)
    recorder = None
    if rerun_file is not None:
        from evvo.recording import RunRecorder

        recorder = RunRecorder(rerun_file)
    result = run_pipeline(sequence, cfg, out, data_root, show_bar, recorder)
    if json_out:
        print_json(result)
        return
    typer.echo(format_run(result, out))


def format_run(result: dict, out: Path) -> str:
    t = result["timings_s"]
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in t.items() if k != "total")
    rtf = result["realtime_factor"]  # None when no sequence time passed (one step at t0)
    realtime = "no sequence time processed" if rtf is None else f"{rtf:.2f} x real time"
    lines = [
        f"{result['processed_s']:.2f} s of {Path(result['sequence']).name} with "
        f"{result['tracks']} tracks and {result['disparity']} disparity: {result['num_poses']} "
        f"poses, {result['num_keyframes']} keyframes, {result['num_landmarks']} landmarks",
        f"compute {t['total']:.2f} s = {realtime} ({stages}); "
        f"peak memory {result['peak_rss_mb']:.0f} MB",
    ]
    if result["num_failures"]:
        kinds = result["failures_by_kind"]
        first = result["failures"][0]
        lines.append(
            f"struggled: {', '.join(f'{n} {k}' for k, n in kinds.items())} (first at "
            f"{first['t_s']:.3f} s: {first['detail']})"
        )
    files = ", ".join([*result["outputs"].values(), "run.json"])
    lines.append(f"wrote {out}/ ({files})")
    return "\n".join(lines)
