"""``evvo eval``, ``eval-batch``, ``eval-tracks``, ``eval-disparity`` and ``eval-landmarks``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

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
    result_printer,
    run_config,
    show_progress,
)

if TYPE_CHECKING:
    from evvo.config import EvvoConfig

AlignOpt = Annotated[
    str, typer.Option("--align", help="se3 | sim3 | none | origin (first pose onto first GT pose)")
]
MaxDiffOpt = Annotated[
    float,
    typer.Option(
        "--max-diff",
        help="largest stamp difference for association, s (--gt: evo's nearest stamp; "
        "--sequence: the estimate at a GT stamp from its poses on it or, interpolated, from "
        "neighbours both within this)",
    ),
]
MaxGapOpt = Annotated[
    float,
    typer.Option(
        "--max-gap",
        help="--sequence: also interpolate the estimate at a GT stamp between its two "
        "neighbours when they are at most this far apart, s (default 0.08: two frame periods, "
        "for a 25 Hz run against M3ED's 10 Hz GT off the frame grid; not between two poses "
        "that are both on GT stamps; 0: off)",
    ),
]
RpeDeltaOpt = Annotated[float, typer.Option("--rpe-delta", help="RPE pair distance")]
RpeUnitOpt = Annotated[str, typer.Option("--rpe-unit", help="RPE delta unit: frames | m | s")]


def _eval_options(
    align: str, max_diff: float, rpe_delta: float, rpe_unit: str, max_gap: float
) -> dict:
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
    if not (math.isfinite(max_gap) and max_gap >= 0):
        raise ConfigError(f"--max-gap {max_gap}: must be a finite number >= 0 (seconds)")
    if not (math.isfinite(rpe_delta) and rpe_delta > 0):
        raise ConfigError(f"--rpe-delta {rpe_delta}: must be a finite number > 0")
    return {
        "align_mode": mode,
        "max_diff_s": max_diff,
        "max_gap_s": max_gap,
        "rpe_delta": rpe_delta,
        "rpe_unit": unit,
    }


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
    max_gap: MaxGapOpt = 0.08,  # tools.evaluate.evaluate.DEFAULT_MAX_GAP_S
    rpe_delta: RpeDeltaOpt = 1.0,
    rpe_unit: RpeUnitOpt = "s",
    out: Annotated[
        Path | None, typer.Option("--out", help="write report.json, report.md, trajectory.png")
    ] = None,
    common: Annotated[
        Path | None,
        typer.Option(
            "--common",
            help="another estimate (TUM): evaluate only at the GT stamps where it has a pose "
            "too, to compare two runs at the same times (e.g. 100 Hz hybrid poses with 25 Hz "
            "klt ones); RPE pairs then come from those stamps (--rpe-unit frames: of them)",
        ),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """ATE / RPE of a trajectory against ground truth, as evo computes them."""
    from evvo.tools.evaluate.evaluate import evaluate_files, write_outputs
    from evvo.tools.evaluate.report import format_table

    options = _eval_options(align, max_diff, rpe_delta, rpe_unit, max_gap)
    evaluation = evaluate_files(est, gt, sequence, data_root, **options, common_path=common)
    extra = {"common": str(common)} if common is not None else None
    if out is not None:
        result = write_outputs(evaluation, out, title=sequence or est.stem, extra=extra)
    else:
        result = {**evaluation.to_dict(), **(extra or {})}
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
    max_gap: MaxGapOpt = 0.08,  # tools.evaluate.evaluate.DEFAULT_MAX_GAP_S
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
    options = _eval_options(align, max_diff, rpe_delta, rpe_unit, max_gap)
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
    tracks: Annotated[
        str | None,
        typer.Option(
            "--tracks",
            help="hybrid | klt | events (default klt); with --pipeline also gt (default: config)",
        ),
    ] = None,
    pipeline: Annotated[
        bool,
        typer.Option(
            "--pipeline",
            help="judge the pipeline's own tracks (its corners, every step, both cameras) "
            "against the exact projections of their points, instead of the GT tracks",
        ),
    ] = False,
    disparity: DisparityOpt = None,
    t0: T0Opt = None,
    t1: T1Opt = None,
    slip_px: Annotated[
        float | None,
        typer.Option(
            "--slip-px", min=0.0, help="--pipeline: error growth in one step that is a slip (3)"
        ),
    ] = None,
    data_root: DataRootOpt = None,
    config_file: ConfigOpt = None,
    overrides: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="write tracks.txt (id t x y; x y in the JSON's camera plane: the frame "
            "camera's raw pixels for klt and on an aligned rig, the rectified event image for "
            "events / hybrid side by side) and metrics.json (--pipeline: metrics.json, "
            "track_errors.csv and track_errors.png); checked before the work, written after "
            "the result is printed",
        ),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Feature-tracking metrics of the paper (feature age, inlier ratio, expected FA) against
    the simulator's GT tracks, for KLT, the learned event tracker or both (hybrid), on either
    rig: KLT in the frame camera; the network modes in the event camera's pixels (rectified on
    a side-by-side rig, where a track is judged only while the event camera sees it).

    With --pipeline: the tracks `evvo run` uses, each against the exact projection of the 3D
    point it started on (simulated sequences): error, share within 1 / 3 px, slips, per camera.
    """
    from evvo.config import load_config
    from evvo.errors import ConfigError

    allowed = ("hybrid", "klt", "events", "gt") if pipeline else ("hybrid", "klt", "events")
    if tracks is not None and tracks not in allowed:
        raise ConfigError(f"--tracks '{tracks}': choose {', '.join(allowed)}")
    if pipeline:
        cfg = run_config(config_file, overrides or [], tracks, disparity, t0, t1)
        slip_px = 3.0 if slip_px is None else slip_px
        _eval_pipeline_tracks(sequence, cfg, data_root, out, slip_px, json_out)
        return
    if disparity is not None or t0 is not None or t1 is not None or slip_px is not None:
        raise ConfigError("--disparity, --t0, --t1 and --slip-px go with --pipeline")
    tracks = tracks or "klt"
    from evvo.tools.evaluate.tracking import evaluate_tracks

    cfg = load_config(config_file, overrides or [])
    show = result_printer(json_out, lambda result: _print_tracks(result, tracks))
    evaluate_tracks(sequence, data_root, tracks, cfg.tracker, cfg.data.window_us, out, show)


def _print_tracks(result: dict, tracks: str) -> None:
    typer.echo(
        f"{result['num_tracks']} GT tracks, {tracks} on {result['camera']}: expected feature "
        f"age {result['expected_feature_age']:.3f}, feature age {result['feature_age']:.3f}, "
        f"inlier ratio {result['inlier_ratio']:.3f} (means over thresholds 1..31 px); zero "
        f"motion: expected feature age {result['zero_motion_expected_feature_age']:.3f}"
    )


def _eval_pipeline_tracks(
    sequence: str,
    cfg: EvvoConfig,
    data_root: Path | None,
    out: Path | None,
    slip_px: float,
    json_out: bool,
) -> None:
    from evvo.tools.evaluate.pipeline_tracks import evaluate_pipeline_tracks

    show_bar = cfg.output.progress and show_progress(json_out)
    show = result_printer(json_out, lambda result: _print_pipeline_tracks(result, slip_px))
    evaluate_pipeline_tracks(sequence, cfg, data_root, out, slip_px, show_bar, show)


def _print_pipeline_tracks(result: dict, slip_px: float) -> None:
    from evvo.tools.evaluate.pipeline_tracks import KLT_CLASSES

    tracks = result["tracks"]
    typer.echo(
        f"{result['num_tracks']} tracks of `evvo run --tracks {tracks}` on {result['sequence']} "
        f"({result['t0_s']:.2f}-{result['t1_s']:.2f} s; {result['num_tracks_without_depth']} "
        f"more without GT depth at their start, not judged):"
    )
    if not result["num_observations"]:
        typer.echo("  no observation after the tracks' first steps")
    for name, s in [("all", result), *result["per_camera"].items()]:
        if not s["num_observations"]:
            continue
        typer.echo(
            f"  {name}: {s['num_observations']} observations, error median "
            f"{s['median_error_px']:.2f} px, p90 {s['p90_error_px']:.2f} px, within 1 px "
            f"{s['within_1px']:.3f}, within 3 px {s['within_3px']:.3f}, {s['num_slips']} slips "
            f"(> {slip_px:g} px in one step)"
        )
    for name, s in result.get("at_frames_by_klt", {}).items():
        if s["num_observations"]:
            typer.echo(
                f"  at frames, {KLT_CLASSES[name]}: {s['num_observations']} observations, error "
                f"median {s['median_error_px']:.2f} px, p90 {s['p90_error_px']:.2f} px, within "
                f"3 px {s['within_3px']:.3f}"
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
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="write metrics.json here, and points.csv: per point its GT and predicted "
            "disparity, sigma, depth-edge flag, the events at its GT match, its gradient "
            "share along the disparity axis and, with learned, what the near check saw (the "
            "learned answer before it, the classical answer, its score and its score at the "
            "learned answer)",
        ),
    ] = None,
    points: Annotated[
        str,
        typer.Option(
            "--points",
            help="tracks: at the GT tracks' points; corners: at the pipeline's Harris corners "
            "(GT from the depth maps; depth-edge and flat corners apart)",
        ),
    ] = "tracks",
    json_out: JsonOpt = False,
) -> None:
    """Sparse disparity between the frame camera and the event camera against the simulator's
    GT: MAE, RMSE, 1PE and 4PE (px), at every frame (side-by-side rig only)."""
    from evvo.config import load_config
    from evvo.errors import ConfigError
    from evvo.tools.evaluate.disparity import evaluate_disparity

    if disparity not in ("learned", "classical"):
        raise ConfigError(f"--disparity '{disparity}': choose learned or classical")
    cfg = load_config(config_file, overrides or [])
    show = result_printer(json_out, lambda result: _print_disparity(result, disparity))
    evaluate_disparity(sequence, data_root, disparity, cfg, out, points, show)


def _print_disparity(result: dict, disparity: str) -> None:
    if not result["num_points"]:
        typer.echo(f"{disparity}: no point got a disparity")
        return
    typer.echo(
        f"{disparity} disparity on {result['num_points']} points (coverage "
        f"{result['coverage']:.2f}): MAE {result['mae_px']:.3f} px, RMSE {result['rmse_px']:.3f} "
        f"px, 1PE {result['pe1']:.3f}, 4PE {result['pe4']:.3f}"
    )
    if "uncertainty" in result:
        u = result["uncertainty"]
        typer.echo(
            f"  sigma ranks the errors: Spearman {u['spearman']:.3f}; the half with the smallest "
            f"sigma: MAE {u['kept_50']['mae_px']:.3f} px"
        )
    if "kept_by_max_sigma" in result:
        k = result["kept_by_max_sigma"]
        kept = f"MAE {k['mae_px']:.3f} px, 4PE {k['pe4']:.3f}" if k["num_points"] else "none"
        typer.echo(
            f"  sigma <= {k['max_sigma_px']:g} px (kept by the pipeline): {k['share']:.2f} of "
            f"the points, {kept}"
        )
    rows = result["by_gt_disparity"]
    if rows:
        sigma = any("sigma_median_px" in r for r in rows)
        edge = any("edge_share" in r for r in rows)
        typer.echo(
            "  by GT disparity (px): points, MAE, bias, 4PE"
            + (", median sigma" if sigma else "")
            + (", share on depth edges, 4PE of the others" if edge else "")
        )
        for r in rows:
            line = (
                f"    [{r['gt_from_px']:g}, {r['gt_to_px']:g}): {r['num_points']:6d} "
                f"{r['mae_px']:6.2f} {r['bias_px']:+6.2f} {r['pe4']:5.3f}"
            )
            median = f" {r['sigma_median_px']:6.2f}" if "sigma_median_px" in r else "      -"
            flat = f" {r['pe4_flat']:5.3f}" if "pe4_flat" in r else "     -"
            on_edge = f" {r['edge_share']:5.2f}{flat}" if "edge_share" in r else ""
            typer.echo(line + (median if sigma else "") + on_edge)


@app.command(name="eval-landmarks")
@handle_errors
def eval_landmarks(
    run: Annotated[Path, typer.Option("--run", help="an `evvo run` output folder")],
    sequence: Annotated[
        str | None,
        typer.Option(
            "--sequence", "-s", help="the run's sequence (default: the one its run.json names)"
        ),
    ] = None,
    data_root: DataRootOpt = None,
    bin_s: Annotated[
        float, typer.Option("--bin", help="width of the birth-time bins of the report, s")
    ] = 0.25,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="write landmarks.json (the report), landmark_errors.csv (per landmark: birth "
            "time, GT and estimated depth, offsets in its camera and in the world) and "
            "landmarks.png; checked before the work, written after the result is printed",
        ),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """A run's landmarks against the GT depth maps: each landmark's depth in the camera it was
    born in (the run's own pose of that keyframe) against the GT depth at its pixel, signed
    (short or long of the scene: a disparity bias reads here as a scale error), and its offset
    in the GT world (origin-aligned: with the drift up to its birth); overall, per GT range
    and per birth time."""
    from evvo.tools.evaluate.landmarks import evaluate_run_landmarks

    show = result_printer(json_out, _print_landmarks)
    evaluate_run_landmarks(run, sequence, data_root, out, bin_s, show)


def _print_landmarks(result: dict) -> None:
    typer.echo(
        f"{result['sequence']}: {result['num_landmarks']} landmarks, {result['num_with_gt']} "
        "with a GT depth at their birth pixel"
    )
    if not result["num"]:
        return
    typer.echo(
        f"  depth in the birth camera: median {100 * result['depth_rel_error_median']:+.2f} % "
        f"(|.| median {100 * result['depth_rel_error_abs_median']:.2f} %, p90 "
        f"{100 * result['depth_rel_error_abs_p90']:.2f} %), {100 * result['share_short']:.0f} % "
        f"short; offset median {result['offset_cam_median_m']:.3f} m in the camera, "
        f"{result['offset_world_median_m']:.3f} m in the world (RMSE "
        f"{result['offset_world_rmse_m']:.3f} m)"
    )
    for title, key, unit in (("GT range", "by_gt_range_m", "m"), ("born", "by_birth_time_s", "s")):
        typer.echo(f"  by {title}:")
        for row in result[key]:
            lo, hi = row["range_m" if key == "by_gt_range_m" else "t_s"]
            span = f"{lo:g}-{hi:g} {unit}" if hi is not None else f">= {lo:g} {unit}"
            depth = 100 * row["depth_rel_error_median"]
            typer.echo(
                f"    {span:>14}: {row['num']:4d}  depth {depth:+6.2f} %  world offset "
                f"{row['offset_world_median_m']:.3f} m"
            )
