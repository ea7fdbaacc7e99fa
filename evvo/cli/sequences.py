"""``evvo info``, ``simulate``, ``simulate-batch``, ``demo`` and ``config``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from evvo.cli.base import (
    ConfigOpt,
    DataRootOpt,
    JsonOpt,
    NearObjectsOpt,
    SequenceOpt,
    SetOpt,
    app,
    handle_errors,
    print_json,
    show_progress,
)


@app.command()
@handle_errors
def info(
    sequence: SequenceOpt,
    data_root: DataRootOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Describe a sequence: duration, cameras and calibration, event/frame counts, ground truth."""
    from evvo.sequence.m3ed import Sequence

    with Sequence.open(sequence, data_root) as seq:
        summary = seq.info()
    if json_out:
        print_json(summary)
        return
    typer.echo(format_info(summary))


def format_info(summary: dict) -> str:
    """Human-readable ``evvo info``."""
    lines = [
        f"sequence  {summary['name']}  ({summary['data_file']})",
        f"duration  {summary['duration_s']:.3f} s",
    ]
    for name, cam in summary["cameras"].items():
        w, h = cam["resolution"]
        fx, fy, cx, cy = cam["intrinsics"]
        count = (
            f"{cam['num_events']:,} events"
            if "num_events" in cam
            else f"{cam['num_frames']} frames"
        )
        t = [row[3] for row in cam["T_to_prophesee_left"][:3]]
        lines.append(
            f"{name:<16}{w}x{h}  f=({fx:.1f}, {fy:.1f}) c=({cx:.1f}, {cy:.1f})  {count}  "
            f"t_to_prophesee_left=({t[0]:+.4f}, {t[1]:+.4f}, {t[2]:+.4f}) m"
        )
    gt = (
        f"poses at {summary['pose_gt_rate_hz']:.1f} Hz ({summary['num_pose_gt']})"
        if summary["has_pose_gt"]
        else "no poses"
    )
    depth = "depth" if summary["has_depth_gt"] else "no depth"
    tracks = "tracks" if summary["has_tracks_gt"] else "no tracks"
    lines.append(f"ground truth  {gt}, {depth}, {tracks}")
    lines.append(
        f"imu  {summary['num_imu_samples']} samples" if summary["has_imu"] else "imu  none"
    )
    return "\n".join(lines)


@app.command()
@handle_errors
def simulate(
    out: Annotated[Path, typer.Option("--out", help="data root: writes OUT/NAME/NAME_*.h5")],
    name: Annotated[
        str | None, typer.Option("--name", help="sequence name (default: preset)")
    ] = None,
    preset: Annotated[str, typer.Option("--preset", help="tiny | demo | m3ed")] = "demo",
    seed: Annotated[int, typer.Option("--seed", help="scene, motion and sensor seed")] = 0,
    duration: Annotated[float | None, typer.Option("--duration", help="seconds")] = None,
    speed: Annotated[float | None, typer.Option("--speed", help="motion speed factor")] = None,
    rig: Annotated[str | None, typer.Option("--rig", help="m3ed (beside) | aligned")] = None,
    clean: Annotated[bool, typer.Option("--clean", help="ideal sensor, no noise")] = False,
    right: Annotated[
        bool, typer.Option("--right", help="also the right cameras (prophesee/right, ovc/right)")
    ] = False,
    pose_rate: Annotated[
        float | None, typer.Option("--pose-rate", help="GT poses and depth maps, Hz (default 10)")
    ] = None,
    track_rate: Annotated[
        float | None, typer.Option("--track-rate", help="GT track samples, Hz (default 100)")
    ] = None,
    near_objects: NearObjectsOpt = 0,
    json_out: JsonOpt = False,
) -> None:
    """Simulate an M3ED-format sequence with ground truth (poses, depth, feature tracks)."""
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate as run_simulation

    cfg = build_config(
        preset,
        name=name,
        seed=seed,
        duration_s=duration,
        speed=speed,
        rig=rig,
        clean=clean,
        right_cameras=right,
        pose_rate_hz=pose_rate,
        track_rate_hz=track_rate,
        near_objects=near_objects,
    )
    result = run_simulation(cfg, out, progress=show_progress(json_out))
    summary = result.to_dict(cfg.duration_s)
    if json_out:
        print_json(summary)
        return
    typer.echo(
        f"wrote {result.data_path.parent}/ ({summary['num_events']:,} events, "
        f"{summary['num_frames']} frames, {summary['num_tracks']} GT tracks) in "
        f"{summary['wall_s']:.1f} s ({summary['wall_s_per_sim_s']:.1f} s per simulated second)"
    )


@app.command(name="simulate-batch")
@handle_errors
def simulate_batch_cmd(
    out: Annotated[Path, typer.Option("--out", help="data root: writes OUT/NAME_s<seed>/...")],
    count: Annotated[int, typer.Option("--count", help="number of sequences")] = 4,
    first_seed: Annotated[int, typer.Option("--seed", help="seed of the first sequence")] = 0,
    name: Annotated[
        str | None, typer.Option("--name", help="name prefix (default: preset)")
    ] = None,
    preset: Annotated[str, typer.Option("--preset", help="tiny | demo | m3ed")] = "tiny",
    duration: Annotated[float | None, typer.Option("--duration", help="seconds")] = None,
    speed: Annotated[float | None, typer.Option("--speed", help="motion speed factor")] = None,
    rig: Annotated[str | None, typer.Option("--rig", help="m3ed (beside) | aligned")] = None,
    backend: Annotated[str, typer.Option("--backend", help="local (processes) | ray")] = "local",
    address: Annotated[
        str | None, typer.Option("--address", help="existing Ray cluster (with --backend ray)")
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", help="parallel processes (CPUs of a local Ray instance)")
    ] = 2,
    near_objects: NearObjectsOpt = 0,
    json_out: JsonOpt = False,
) -> None:
    """Simulate COUNT sequences with seeds SEED, SEED+1, ... in parallel (training or evaluation
    sets). Finished sequences (same config) are skipped; a failing one is reported and the
    others go on; exit code 1 if any failed."""
    from evvo.tools.distributed.executors import ExecutorConfig, import_ray
    from evvo.tools.simulate.batch import batch_configs, format_batch, simulate_batch

    executor = ExecutorConfig(backend, workers, address)
    build = {
        "preset_name": preset,
        "duration_s": duration,
        "speed": speed,
        "rig": rig,
        "near_objects": near_objects,
    }
    configs = batch_configs(count, first_seed, name or preset, build)
    if backend == "ray":
        import_ray()
    summary = simulate_batch(configs, out, executor)
    if json_out:
        print_json(summary)
    else:
        typer.echo(format_batch(summary))
    if summary["num_failed"]:
        raise typer.Exit(1)


@app.command()
@handle_errors
def demo(
    out: Annotated[
        Path, typer.Option("--out", help="folder for the runs and their reports")
    ] = Path("evvo-demo"),
    cache: Annotated[
        Path | None,
        typer.Option("--cache", help="cache folder for the demo sequence (~/.cache/evvo)"),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Simulate the embedded demo sequence (3 s, cached after the first time), run the pipeline
    in each mode that runs on its rig, evaluate against the GT and print the ATE table.
    --json prints the evaluation of the default mode with every mode's row under "runs"."""
    from evvo.demo import format_demo, run_demo

    result = run_demo(out, cache, progress=show_progress(json_out))
    if json_out:
        print_json(result)
        return
    typer.echo(format_demo(result))


@app.command()
@handle_errors
def config(
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
) -> None:
    """Print the resolved configuration (defaults + --config + --set) as YAML."""
    import yaml

    from evvo.config import config_to_dict, load_config

    cfg = load_config(config_file, overrides or [])
    typer.echo(yaml.safe_dump(config_to_dict(cfg), sort_keys=False).rstrip())
