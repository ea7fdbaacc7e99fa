"""The ``evvo`` command line: parse arguments, call one library function, print the result.

Exit codes: 0 success; 1 runtime failure or internal error; 2 bad input (file, HDF5 path, config
key). Errors print one line on stderr; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from evvo.errors import EvvoError

log = logging.getLogger("evvo")

app = typer.Typer(
    name="evvo",
    help=(
        "Stereo visual odometry for an event camera beside a frame camera.\n\n"
        "Exit codes: 0 ok, 1 runtime failure, 2 bad input (file, HDF5 path or config key)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_state = {"debug": False}

F = TypeVar("F", bound=Callable[..., Any])

SequenceOpt = Annotated[
    str,
    typer.Option(
        "--sequence",
        "-s",
        help="m3ed/<name> (under --data-root, $EVVO_DATA_ROOT or ./data) or a path to *_data.h5",
    ),
]
DataRootOpt = Annotated[
    Path | None,
    typer.Option(
        "--data-root", help="folder holding M3ED sequences (default $EVVO_DATA_ROOT, ./data)"
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override a config value: section.key=value (repeatable)"),
]


def _fail(err: BaseException, code: int) -> None:
    if _state["debug"]:
        log.exception("traceback")
    message = str(err).splitlines()[0] if str(err) else type(err).__name__
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def handle_errors(func: F) -> F:
    """Turn evvo's errors into one line and its exit code; unknown errors exit 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except EvvoError as err:
            _fail(err, err.exit_code)
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as err:
            _fail(RuntimeError(f"internal error: {type(err).__name__}: {err}"), 1)

    return wrapper  # type: ignore[return-value]


def print_json(data: Any) -> None:
    typer.echo(json.dumps(data, indent=2, default=str))


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks and debug logs")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="info-level logs")] = False,
) -> None:
    _state["debug"] = debug
    level = logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)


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
    )
    result = run_simulation(cfg, out, progress=not json_out and sys.stderr.isatty())
    summary = result.to_dict(cfg.duration_s)
    if json_out:
        print_json(summary)
        return
    typer.echo(
        f"wrote {result.data_path.parent}/ ({summary['num_events']:,} events, "
        f"{summary['num_frames']} frames, {summary['num_tracks']} GT tracks) in "
        f"{summary['wall_s']:.1f} s ({summary['wall_s_per_sim_s']:.1f} s per simulated second)"
    )


TracksOpt = Annotated[
    str | None, typer.Option("--tracks", help="hybrid | klt | events | gt (default: config)")
]
DisparityOpt = Annotated[
    str | None, typer.Option("--disparity", help="learned | classical | gt (default: config)")
]


def run_config(
    config_file: Path | None,
    overrides: list[str],
    tracks: str | None = None,
    disparity: str | None = None,
    t0: float | None = None,
    t1: float | None = None,
):
    """The config of ``evvo run``: file, then --set, then the dedicated options."""
    from evvo.config import load_config

    extra = list(overrides)
    for key, value in (
        ("tracker.mode", tracks),
        ("disparity.method", disparity),
        ("data.t0_s", t0),
        ("data.t1_s", t1),
    ):
        if value is not None:
            extra.append(f"{key}={float(value) if key.startswith('data.') else value}")
    return load_config(config_file, extra)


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
    json_out: JsonOpt = False,
) -> None:
    """Simulate COUNT sequences with seeds SEED, SEED+1, ... in parallel (training or evaluation
    sets). Finished sequences (same config) are skipped; a failing one is reported and the
    others go on; exit code 1 if any failed."""
    from evvo.tools.distributed.executors import ExecutorConfig, import_ray
    from evvo.tools.simulate.batch import batch_configs, format_batch, simulate_batch

    executor = ExecutorConfig(backend, workers, address)
    build = {"preset_name": preset, "duration_s": duration, "speed": speed, "rig": rig}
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
def run(
    sequence: SequenceOpt,
    data_root: DataRootOpt = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="output folder (default runs/<name>)")
    ] = None,
    t0: Annotated[
        float | None, typer.Option("--t0", help="first processed time, s from the start")
    ] = None,
    t1: Annotated[
        float | None, typer.Option("--t1", help="last processed time, s from the start")
    ] = None,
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
    show_bar = cfg.output.progress and not json_out and sys.stderr.isatty()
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
    lines = [
        f"{result['processed_s']:.2f} s of {Path(result['sequence']).name} with "
        f"{result['tracks']} tracks and {result['disparity']} disparity: {result['num_poses']} "
        f"poses, {result['num_keyframes']} keyframes, {result['num_landmarks']} landmarks",
        f"compute {t['total']:.2f} s = {result['realtime_factor']:.2f} x real time ({stages}); "
        f"peak memory {result['peak_rss_mb']:.0f} MB",
    ]
    if result["num_failures"]:
        kinds: dict[str, int] = {}
        for f in result["failures"]:
            kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
        first = result["failures"][0]
        lines.append(
            f"struggled: {', '.join(f'{n} {k}' for k, n in kinds.items())} (first at "
            f"{first['t_s']:.3f} s: {first['detail']})"
        )
    lines.append(f"wrote {out}/ (trajectory.tum, keyframes.tum, landmarks.ply, run.json)")
    return "\n".join(lines)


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

    result = run_demo(out, cache, progress=not json_out and sys.stderr.isatty())
    if json_out:
        print_json(result)
        return
    typer.echo(format_demo(result))


AlignOpt = Annotated[
    str, typer.Option("--align", help="se3 | sim3 | none | origin (first pose onto first GT pose)")
]
MaxDiffOpt = Annotated[
    float, typer.Option("--max-diff", help="largest stamp difference for association, s")
]
RpeDeltaOpt = Annotated[float, typer.Option("--rpe-delta", help="RPE pair distance")]
RpeUnitOpt = Annotated[str, typer.Option("--rpe-unit", help="RPE delta unit: frames | m | s")]


def _eval_options(align: str, max_diff: float, rpe_delta: float, rpe_unit: str) -> dict:
    from evvo.errors import ConfigError
    from evvo.tools.evaluate.align import AlignMode
    from evvo.tools.evaluate.metrics import DeltaUnit

    try:
        mode = AlignMode(align)
    except ValueError:
        raise ConfigError(f"--align '{align}': choose se3, sim3, none or origin") from None
    try:
        unit = DeltaUnit(rpe_unit)
    except ValueError:
        raise ConfigError(f"--rpe-unit '{rpe_unit}': choose frames, m or s") from None
    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise ConfigError(f"--max-diff {max_diff}: must be a finite number >= 0 (seconds)")
    if not (math.isfinite(rpe_delta) and rpe_delta > 0):
        raise ConfigError(f"--rpe-delta {rpe_delta}: must be a finite number > 0")
    return {"align_mode": mode, "max_diff_s": max_diff, "rpe_delta": rpe_delta, "rpe_unit": unit}


@app.command(name="eval")
@handle_errors
def eval_(
    est: Annotated[Path, typer.Option("--est", help="estimated trajectory, TUM format")],
    sequence: Annotated[
        str | None, typer.Option("--sequence", "-s", help="GT from this sequence's _pose_gt.h5")
    ] = None,
    gt: Annotated[Path | None, typer.Option("--gt", help="GT trajectory, TUM format")] = None,
    data_root: DataRootOpt = None,
    align: AlignOpt = "se3",
    max_diff: MaxDiffOpt = 0.01,
    rpe_delta: RpeDeltaOpt = 1.0,
    rpe_unit: RpeUnitOpt = "s",
    out: Annotated[
        Path | None, typer.Option("--out", help="write report.json, report.md, trajectory.png")
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """ATE / RPE of a trajectory against ground truth, as evo computes them."""
    from evvo.tools.evaluate.evaluate import evaluate_files, write_outputs
    from evvo.tools.evaluate.report import format_table

    options = _eval_options(align, max_diff, rpe_delta, rpe_unit)
    evaluation = evaluate_files(est, gt, sequence, data_root, **options)
    if out is not None:
        result = write_outputs(evaluation, out, title=sequence or est.stem)
    else:
        result = evaluation.to_dict()
    if json_out:
        print_json(result)
        return
    typer.echo(format_table(result))
    if out is not None:
        typer.echo(f"\nreport: {out / 'report.md'}  plot: {out / 'trajectory.png'}")


@app.command(name="eval-batch")
@handle_errors
def eval_batch(
    runs: Annotated[
        list[Path] | None,
        typer.Option("--run", help="run folder with trajectory.tum and run.json (repeatable)"),
    ] = None,
    sequences: Annotated[
        list[str] | None,
        typer.Option(
            "--sequence", "-s", help="run the pipeline on SEQ, then evaluate (repeatable)"
        ),
    ] = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    tracks: TracksOpt = None,
    disparity: DisparityOpt = None,
    backend: Annotated[
        str,
        typer.Option(
            "--backend",
            help="local (process pool) | ray (one Ray task per run; pip install 'evvo[ray]')",
        ),
    ] = "local",
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            help="existing Ray cluster (ray://HOST:10001 or auto); default a local instance",
        ),
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", help="summary.json, summary.md and per-run reports")
    ] = Path("eval-batch"),
    data_root: DataRootOpt = None,
    workers: Annotated[
        int, typer.Option("--workers", help="parallel processes (CPUs of a local Ray instance)")
    ] = 2,
    resume: Annotated[bool, typer.Option("--resume", help="skip runs evaluated before")] = False,
    align: AlignOpt = "se3",
    max_diff: MaxDiffOpt = 0.01,
    rpe_delta: RpeDeltaOpt = 1.0,
    rpe_unit: RpeUnitOpt = "s",
    json_out: JsonOpt = False,
) -> None:
    """Evaluate several runs in parallel processes and summarise them.

    --run DIR takes a run folder (trajectory.tum and run.json with the key "sequence");
    --sequence SEQ runs the pipeline on SEQ first (config from --config, --set, --tracks,
    --disparity), into OUT/<name>-<hash>/run. A failing run is reported with its error and the
    others go on; exit code 0 when at least one succeeded. --backend ray runs each as a Ray task
    (resources per task: batch.cpus_per_task / batch.gpus_per_task); paths are resolved on
    the workers, so on a cluster OUT and the data must be on shared storage.
    """
    from evvo.config import config_to_dict
    from evvo.errors import ConfigError
    from evvo.tools.distributed.executors import ExecutorConfig, import_ray
    from evvo.tools.evaluate.evaluate import evaluate_batch, format_summary

    # validated now, so a bad file or key fails before any work
    cfg = run_config(config_file, overrides or [], tracks, disparity)
    executor = ExecutorConfig(
        backend, workers, address, cfg.batch.cpus_per_task, cfg.batch.gpus_per_task
    )
    if not runs and not sequences:
        raise ConfigError("give at least one --run DIR or --sequence SEQ")
    if backend == "ray":
        import_ray()  # a clear error now if Ray is missing
    options = _eval_options(align, max_diff, rpe_delta, rpe_unit)
    cfg.output.progress = False
    summary = evaluate_batch(
        runs or [],
        out,
        data_root,
        workers,
        resume,
        options,
        sequences or [],
        config_to_dict(cfg),
        executor,
    )
    if json_out:
        print_json(summary)
    else:
        typer.echo(format_summary(summary))
    if summary["summary"]["num_ok"] == 0:
        raise typer.Exit(1)


@app.command(name="eval-tracks")
@handle_errors
def eval_tracks(
    sequence: SequenceOpt,
    tracks: Annotated[str, typer.Option("--tracks", help="hybrid | klt | events")] = "klt",
    data_root: DataRootOpt = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="write tracks.txt (id t x y) and metrics.json")
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Feature-tracking metrics of the paper (feature age, inlier ratio, expected FA) against
    the simulator's GT tracks, for KLT, the learned event tracker or both (hybrid). The network
    modes run on the aligned rig (simulate with --rig aligned) so far."""
    from evvo.config import load_config
    from evvo.errors import ConfigError
    from evvo.tools.evaluate.tracking import evaluate_tracks

    if tracks not in ("hybrid", "klt", "events"):
        raise ConfigError(f"--tracks '{tracks}': choose hybrid, klt or events")
    cfg = load_config(config_file, overrides or [])
    result = evaluate_tracks(sequence, data_root, tracks, cfg.tracker, cfg.data.window_us, out)
    if json_out:
        print_json(result)
        return
    typer.echo(
        f"{result['num_tracks']} GT tracks, {tracks} on {result['camera']}: expected feature age "
        f"{result['expected_feature_age']:.3f}, feature age {result['feature_age']:.3f}, "
        f"inlier ratio {result['inlier_ratio']:.3f} (means over thresholds 1..31 px); zero "
        f"motion: expected feature age {result['zero_motion_expected_feature_age']:.3f}"
    )


@app.command(name="eval-disparity")
@handle_errors
def eval_disparity(
    sequence: SequenceOpt,
    disparity: Annotated[
        str, typer.Option("--disparity", help="learned | classical")
    ] = "classical",
    data_root: DataRootOpt = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    out: Annotated[Path | None, typer.Option("--out", help="write metrics.json here")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Sparse disparity between the frame camera and the event camera against the simulator's
    GT tracks: MAE, RMSE, 1PE and 4PE (px), at every frame (side-by-side rig only)."""
    from evvo.config import load_config
    from evvo.errors import ConfigError
    from evvo.tools.evaluate.disparity import evaluate_disparity

    if disparity not in ("learned", "classical"):
        raise ConfigError(f"--disparity '{disparity}': choose learned or classical")
    cfg = load_config(config_file, overrides or [])
    result = evaluate_disparity(sequence, data_root, disparity, cfg, out)
    if json_out:
        print_json(result)
        return
    if not result["num_points"]:
        typer.echo(f"{disparity}: no point got a disparity")
        return
    typer.echo(
        f"{disparity} disparity on {result['num_points']} points (coverage "
        f"{result['coverage']:.2f}): MAE {result['mae_px']:.3f} px, RMSE {result['rmse_px']:.3f} "
        f"px, 1PE {result['pe1']:.3f}, 4PE {result['pe4']:.3f}"
    )


train_app = typer.Typer(
    help="Train the frontend networks on simulated sequences.", no_args_is_help=True
)
app.add_typer(train_app, name="train")


TrainConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="training YAML")]
TrainOutOpt = Annotated[Path, typer.Option("--out", help="checkpoints, metrics.csv, summary.json")]
ResumeOpt = Annotated[Path | None, typer.Option("--resume", help="continue from a checkpoint")]


DdpOpt = Annotated[
    int | None,
    typer.Option(
        "--ddp",
        help="data-parallel processes on this machine (torch.distributed, gloo); "
        "or start the command under torchrun",
    ),
]


def _train(
    module: str,
    config_file: Path,
    out: Path,
    resume: Path | None,
    json_out: bool,
    ddp: int | None = None,
):
    """Run ``evvo.tools.train.<module>``'s trainer; returns its summary (printed with --json),
    or None on a torchrun rank other than 0."""
    from evvo.tools.train.launch import run_training, trainer

    cfg = trainer(module)[0](config_file)
    progress = not json_out and sys.stderr.isatty()
    summary = run_training(module, cfg, out, resume, progress, ddp)
    if json_out and summary is not None:
        print_json(summary)
    return summary


@train_app.command("tracker")
@handle_errors
def train_tracker_cmd(
    config_file: TrainConfigOpt,
    out: TrainOutOpt = Path("runs/train_tracker"),
    resume: ResumeOpt = None,
    ddp: DdpOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Train the tracker network (supervised by the simulator's GT tracks)."""
    summary = _train("tracker", config_file, out, resume, json_out, ddp)
    if json_out or summary is None:
        return
    v = summary["validation"]
    typer.echo(
        f"trained {summary['iterations']} iterations in {summary['wall_s'] / 60:.1f} min; held-out "
        f"median endpoint error after {v['steps']} steps {v['median_endpoint_px']:.2f} px "
        f"(zero motion {v['zero_motion_median_endpoint_px']:.2f} px); weights {out / 'tracker.pt'}"
    )


@train_app.command("disparity")
@handle_errors
def train_disparity_cmd(
    config_file: TrainConfigOpt,
    out: TrainOutOpt = Path("runs/train_disparity"),
    resume: ResumeOpt = None,
    ddp: DdpOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Train the disparity network (supervised by the simulator's GT disparity)."""
    summary = _train("disparity", config_file, out, resume, json_out, ddp)
    if json_out or summary is None:
        return
    v, c = summary["validation"], summary["validation"]["constant_median"]
    typer.echo(
        f"trained {summary['iterations']} iterations in {summary['wall_s'] / 60:.1f} min; held-out "
        f"MAE {v['mae_px']:.3f} px, 4PE {v['pe4']:.3f} (constant median: MAE {c['mae_px']:.3f} "
        f"px); weights {out / 'disparity.pt'}"
    )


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
        if quick:
            result = run_pipeline_benchmark(
                work,
                seeds=(300,),
                modes=(("gt", "gt"), ("klt", "gt")),
                preset="tiny",
                duration_s=0.5,
                overrides=tuple(overrides or ()),
            )
        else:
            result = run_pipeline_benchmark(work, overrides=tuple(overrides or ()))
        text = format_pipeline_report(result)
    elif tracking:
        from evvo.config import load_config
        from evvo.tools.bench.tracking import format_tracking_report, run_tracking_benchmark

        cfg = load_config(config_file, overrides or [])
        result = run_tracking_benchmark(cfg.tracker)
        text = format_tracking_report(result)
    else:
        from evvo.tools.bench.run import SECTIONS, run_bench

        try:
            result, text = run_bench(
                tuple(only) if only else SECTIONS,
                quick,
                num_events,
                workdir,
                progress=not json_out and sys.stderr.isatty(),
            )
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint="--only") from None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
    if json_out:
        print_json(result)
    else:
        typer.echo(text)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
