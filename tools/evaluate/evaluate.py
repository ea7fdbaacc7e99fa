"""Library entry points of ``evvo eval`` and ``evvo eval-batch``."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from evvo.errors import EvvoError
from evvo.outputs import RUN_INFO, TRAJECTORY, prepare_out_dir, read_run_info
from evvo.sequence.calib import invert_se3
from evvo.sequence.m3ed import Sequence
from evvo.tools.distributed.executors import ExecutorConfig, Job, JobFailure, run_jobs
from evvo.tools.evaluate.align import AlignMode
from evvo.tools.evaluate.associate import associate
from evvo.tools.evaluate.metrics import DeltaUnit, Evaluation, evaluate
from evvo.tools.evaluate.report import write_report
from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError, read_tum

log = logging.getLogger(__name__)

# part of a saved result's resume key: 2 = path_length_m over the reference's whole path
# between the first and last pair (before: through the paired stamps only)
# 3 = the estimate also interpolated across gaps up to --max-gap (more GT stamps)
# 4 = a run whose run.json says failed or interrupted is no success
RESULT_VERSION = 4
# stamps this close are the same (TUM files and GT stamps carry microseconds)
EXACT_S = 1e-9
# slack on --max-gap for float stamps (40 ms steps add up to 0.08000000000000002)
GAP_TOLERANCE_S = 1e-6
# the largest gap between two estimate poses that one is interpolated across at a GT stamp:
# two frame periods at 25 Hz (a `klt` run has a pose at every frame, 40 ms apart)
DEFAULT_MAX_GAP_S = 0.08


def reference_from_sequence(
    sequence: str, data_root: Path | None, est: Trajectory, in_estimate_frame: bool = False
) -> Trajectory:
    """GT poses of ``sequence`` at its own stamps inside the estimate's time range.

    The GT's world frame is the camera at the first GT stamp; ``trajectory.tum``'s is the camera
    at the first processed time, its first stamp (cli-contract.md). With
    ``in_estimate_frame`` the GT is re-based into the estimate's frame: multiplied by the
    inverse of the GT pose at the estimate's first stamp (interpolated; ``--align none``
    compares the frames as they are).
    """
    with Sequence.open(sequence, data_root) as seq:
        gt = seq.pose_gt
        if gt is None:
            raise TrajectoryError(f"sequence '{sequence}': no pose ground truth (a test sequence?)")
    t_gt = gt.t_us / 1e6
    T_world_cam = gt.T_world_cam
    if in_estimate_frame:
        T_world_cam = invert_se3(_gt_pose_at(gt, est.t_s[0], sequence)) @ T_world_cam
    ref = Trajectory(t_gt, T_world_cam, name=f"{sequence} GT").within(est.t_s[0], est.t_s[-1])
    if not len(ref):
        raise TrajectoryError(
            f"{est.name}: no stamp inside the GT range [{t_gt[0]:.3f}, {t_gt[-1]:.3f}] s of "
            f"'{sequence}'"
        )
    return ref


def _gt_pose_at(gt, t_s: float, sequence: str) -> np.ndarray:
    """The GT pose (4, 4) at ``t_s``: the GT's own where a GT stamp is there, else interpolated
    (linear position, slerp); a one-line error outside the GT's time range."""
    t_gt = gt.t_us / 1e6
    at = np.flatnonzero(np.abs(t_gt - t_s) <= EXACT_S)
    if len(at):
        return gt.T_world_cam[at[0]]
    if len(gt) < 2 or not (t_gt[0] <= t_s <= t_gt[-1]):
        raise TrajectoryError(
            f"--align none: the estimate's first stamp {t_s:.6f} s (the origin of its frame) is "
            f"outside the GT range [{t_gt[0]:.3f}, {t_gt[-1]:.3f}] s of '{sequence}'; align it "
            "(se3, sim3 or origin) instead"
        )
    return gt.interpolate(np.array([t_s * 1e6]))[0]


def estimate_at(
    est: Trajectory, t_s: np.ndarray, max_diff_s: float, max_gap_s: float = 0.0
) -> Trajectory:
    """The estimate at the reference stamps ``t_s`` (sorted) that it covers, SE3-interpolated
    (linear position, slerp) between its two neighbours; stamps it does not cover are left out.

    A stamp is covered when an estimate pose is on it, when both neighbours are within
    ``max_diff_s`` of it, or when the neighbours are at most ``max_gap_s`` apart (a 25 Hz
    estimate, 40 ms between poses, at an M3ED GT stamp off the frame grid). The gap rule skips
    the stamps between two estimate poses that are both on reference stamps: there the
    reference is at least as dense as the estimate (a 100 Hz GT, a 25 Hz run), which is
    compared at its own stamps, as before the gap rule.
    """
    from evvo.sequence.groundtruth import PoseGroundTruth

    t_s = np.asarray(t_s, np.float64)
    i = np.clip(np.searchsorted(est.t_s, t_s, side="right") - 1, 0, len(est) - 1)
    j = np.minimum(i + 1, len(est) - 1)
    exact = np.abs(est.t_s[i] - t_s) <= EXACT_S
    bracketed = (est.t_s[i] <= t_s) & (est.t_s[j] >= t_s)
    close = (t_s - est.t_s[i] <= max_diff_s) & (est.t_s[j] - t_s <= max_diff_s)
    keep = exact | (bracketed & close)
    if max_gap_s > 0 and len(est) >= 2:
        on_ref = _on_stamps(est.t_s, t_s)
        gap = est.t_s[j] - est.t_s[i]
        spanned = (j > i) & (gap <= max_gap_s + GAP_TOLERANCE_S) & ~(on_ref[i] & on_ref[j])
        keep |= bracketed & spanned
    if len(est) < 2:  # a single pose: the stamps it is at
        return Trajectory(t_s[keep], est.T_world_cam[np.zeros(int(keep.sum()), int)], est.name)
    t_us = np.round(est.t_s * 1e6).astype(np.int64)
    unique = np.concatenate([[True], np.diff(t_us) > 0])
    poses = PoseGroundTruth(t_us=t_us[unique], T_world_cam=est.T_world_cam[unique])
    return Trajectory(t_s[keep], poses.interpolate(t_s[keep] * 1e6), name=est.name)


def _on_stamps(t_s: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """(N,) bool: which of ``t_s`` is (within :data:`EXACT_S`) one of the sorted ``stamps``."""
    if not len(stamps):
        return np.zeros(len(t_s), bool)
    k = np.searchsorted(stamps, t_s)
    below = np.abs(t_s - stamps[np.maximum(k - 1, 0)]) <= EXACT_S
    above = np.abs(stamps[np.minimum(k, len(stamps) - 1)] - t_s) <= EXACT_S
    return below | above


def evaluate_files(
    est_path: Path,
    gt_path: Path | None = None,
    sequence: str | None = None,
    data_root: Path | None = None,
    align_mode: AlignMode = AlignMode.se3,
    max_diff_s: float = 0.01,
    rpe_delta: float = 1.0,
    rpe_unit: DeltaUnit = DeltaUnit.s,
    common_path: Path | None = None,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
) -> Evaluation:
    """Evaluate a TUM estimate against a TUM reference or a sequence's GT; with
    ``common_path``, only at the reference stamps where that other estimate is evaluated too
    (two runs at the same times, e.g. 100 Hz `hybrid` poses against 25 Hz `klt` ones); the
    path length stays the reference's over the span of the pairs, at all its stamps.

    With ``sequence``, at the GT's stamps, the estimate interpolated there (:func:`estimate_at`
    with ``max_diff_s`` and ``max_gap_s``); with ``align_mode`` none, the GT re-based into the
    estimate's frame (:func:`reference_from_sequence`)."""
    if (gt_path is None) == (sequence is None):
        raise TrajectoryError("give exactly one of --gt FILE.tum and --sequence SEQ")
    est = read_tum(est_path, name=str(est_path))
    other = read_tum(common_path, name=str(common_path)) if common_path is not None else None
    if gt_path is not None:
        ref = read_tum(gt_path, name=str(gt_path))
        if other is None:
            return evaluate(ref, est, align_mode, max_diff_s, rpe_delta, rpe_unit)
        ref_c, est_c = _common_pairs(ref, est, other, max_diff_s)
        return evaluate(ref_c, est_c, align_mode, max_diff_s, rpe_delta, rpe_unit, path_ref=ref)
    # at the GT's own stamps: interpolating a 10 Hz GT to a 100 Hz estimate would add the GT's
    # interpolation error; the estimate is interpolated between neighbours within max_diff,
    # or across a gap of at most max_gap (M3ED's GT is not on the frame grid)
    # only the unaligned comparison depends on the frame: se3 / sim3 / origin align the first
    # pose or the whole path, and the RPE and drift are relative
    ref = reference_from_sequence(
        sequence, data_root, est, in_estimate_frame=align_mode == AlignMode.none
    )
    est_at = _estimate_at_gt(est, ref, sequence, max_diff_s, max_gap_s)
    if other is not None:
        stamps = _estimate_at_gt(other, ref, sequence, max_diff_s, max_gap_s).t_s
        est_at = est_at.subset(np.flatnonzero(np.isin(est_at.t_s, stamps)))
        if not len(est_at):
            raise TrajectoryError(
                f"no GT stamp of '{sequence}' where both {est_path} and {common_path} have an "
                f"estimate ({_coverage_rule(max_diff_s, max_gap_s)})"
            )
    return evaluate(ref, est_at, align_mode, max_diff_s, rpe_delta, rpe_unit)


def _coverage_rule(max_diff_s: float, max_gap_s: float) -> str:
    rule = f"neighbours within {max_diff_s} s"
    return rule + (f" or at most {max_gap_s} s apart" if max_gap_s > 0 else "")


def _estimate_at_gt(
    est: Trajectory, ref: Trajectory, sequence: str, max_diff_s: float, max_gap_s: float
) -> Trajectory:
    """:func:`estimate_at` the GT stamps; a one-line error if it has none of them."""
    at = estimate_at(est, ref.t_s, max_diff_s, max_gap_s)
    if not len(at):
        gap = f", nor two poses at most {max_gap_s} s apart around one" if max_gap_s > 0 else ""
        raise TrajectoryError(
            f"{est.name}: no estimate within {max_diff_s} s of any GT stamp of '{sequence}'"
            f"{gap} (see --max-diff, --max-gap)"
        )
    return at


def _common_pairs(ref: Trajectory, est: Trajectory, other: Trajectory, max_diff_s: float):
    """The pairs (reference, estimate) of evo's association of ``est`` with ``ref`` whose
    reference stamp the association of ``other`` with ``ref`` pairs too."""
    ref_e, est_e = associate(ref, est, max_diff_s)
    ref_o, _ = associate(ref, other, max_diff_s)
    common = np.flatnonzero(np.isin(ref_e.t_s, ref_o.t_s))
    if not len(common):
        raise TrajectoryError(
            f"no reference stamp that both {est.name} and {other.name} match within {max_diff_s} s"
        )
    return ref_e.subset(common), est_e.subset(common)


def write_outputs(
    evaluation: Evaluation, out_dir: Path, title: str, extra: dict | None = None
) -> dict:
    """:func:`write_report`, with unwritable output folders as one-line errors."""
    try:
        return write_report(evaluation, out_dir, title, extra)
    except OSError as err:
        raise TrajectoryError(
            f"{out_dir}: cannot write the report ({err.strerror or err})"
        ) from None


def evaluate_run(run_dir: Path, out_dir: Path, data_root: Path | None, options: dict) -> dict:
    """Evaluate one run folder (``trajectory.tum`` + ``run.json`` naming its sequence).

    Never raises for bad input: a failure is returned as ``status: failed`` with a one-line
    error. A run whose run.json has a ``status`` other than ``ok`` (``failed``, ``interrupted``,
    or still ``running``: a run that was killed) is failed too, with run.json's error; what its
    partial trajectory scores is still reported (``ate_trans_rmse_m``, ``path_length_m``) but
    counts in no success. A success is also saved as ``out_dir/entry.json`` (with what it
    depends on), so that ``--resume`` can skip it.
    """
    run_dir = Path(run_dir).resolve()
    entry = _failed_entry(str(run_dir), None, "")
    entry["error"] = None
    run_error = None
    try:
        info = read_run_info(run_dir)
        entry["sequence"] = info["sequence"]
        entry["realtime_factor"] = info.get("realtime_factor")
        run_error = _run_failure(info)
        root = (run_dir / info["data_root"]).resolve() if info.get("data_root") else data_root
        sequence = info["sequence"]
        if not sequence.startswith("m3ed/") and not Path(sequence).is_absolute():
            sequence = str((run_dir / sequence).resolve())  # a path relative to the run folder
        evaluation = evaluate_files(
            run_dir / TRAJECTORY, sequence=sequence, data_root=root, **options
        )
        report = write_outputs(evaluation, out_dir, title=str(info["sequence"]))
        entry.update(
            status="ok" if run_error is None else "failed",
            error=run_error,
            ate_trans_rmse_m=report["ate_trans_rmse_m"],
            path_length_m=report["path_length_m"],
            report=str(out_dir / "report.json"),
        )
        if run_error is None:
            (out_dir / "entry.json").write_text(
                json.dumps({"entry": entry, "key": _resume_key(run_dir, options)})
            )
    except EvvoError as err:
        entry["error"] = _with_run_error(run_error, str(err))
    except Exception as err:
        entry["error"] = _with_run_error(run_error, f"internal error: {type(err).__name__}: {err}")
    return entry


def _run_failure(info: dict) -> str | None:
    """The one-line error of a run whose run.json says it did not finish (``status`` other
    than ``ok``), else None; a run.json without ``status`` (written by hand) is taken as ok."""
    status = info.get("status", "ok")
    if status == "ok":
        return None
    error = info.get("error")
    if status == "running":
        error = "run.json still says running (the run was killed, or is not done yet)"
    detail = str(error).splitlines()[0] if error else "no error given in run.json"
    return f"run {status}: {detail}"


def _with_run_error(run_error: str | None, error: str) -> str:
    """The run's own error first (why it is failed), then why its partial trajectory could not
    be evaluated; one line."""
    error = error.splitlines()[0] if error else "failed"
    return error if run_error is None else f"{run_error}; not evaluated: {error}"


def _resume_key(run_dir: Path, options: dict) -> dict:
    """What a saved result depends on: the run, its files' times and the evaluation options."""
    stamps = {
        name: (run_dir / name).stat().st_mtime_ns
        for name in (TRAJECTORY, RUN_INFO)
        if (run_dir / name).exists()
    }
    return {
        "run": str(run_dir),
        "version": RESULT_VERSION,
        "files": stamps,
        "options": {k: str(v) for k, v in options.items()},
    }


def _saved_entry(run_dir: Path, run_out: Path, options: dict) -> dict | None:
    try:
        saved = json.loads((run_out / "entry.json").read_text())
        if saved["key"] == json.loads(json.dumps(_resume_key(run_dir, options))):
            return saved["entry"]
    except (OSError, ValueError, KeyError, TypeError):
        pass  # missing or corrupt: evaluate again
    return None


def _output_name(run_dir: Path) -> str:
    """A folder name unique to the resolved run path (two runs named ``a`` do not collide)."""
    resolved = Path(run_dir).resolve()
    digest = hashlib.sha1(str(resolved).encode()).hexdigest()[:8]
    return f"{resolved.name or 'run'}-{digest}"


def run_and_evaluate(
    sequence: str, run_out: Path, data_root: Path | None, config: dict, options: dict
) -> dict:
    """Run the pipeline on ``sequence`` into ``run_out/run``, then evaluate it (never raises)."""
    from evvo.config import EvvoConfig
    from evvo.pipeline import run_pipeline

    try:
        run_pipeline(sequence, EvvoConfig.model_validate(config), run_out / "run", data_root)
    except EvvoError as err:
        return _failed_entry(str(run_out / "run"), sequence, str(err))
    except Exception as err:
        return _failed_entry(
            str(run_out / "run"), sequence, f"internal error: {type(err).__name__}: {err}"
        )
    return evaluate_run(run_out / "run", run_out, data_root, options)


def _sequence_of(key: str, run_dir: Path) -> str | None:
    """The sequence of a batch target: given (``sequence:<seq>``), else its run.json's."""
    if key.startswith("sequence:"):
        return key.removeprefix("sequence:")
    try:
        return read_run_info(run_dir)["sequence"]
    except EvvoError:
        return None


def _failed_entry(run: str, sequence: str | None, error: str) -> dict:
    return {
        "run": run,
        "sequence": sequence,
        "status": "failed",
        "error": error.splitlines()[0] if error else "failed",
        "ate_trans_rmse_m": None,
        "path_length_m": None,
        "realtime_factor": None,
    }


def evaluate_batch(
    run_dirs: list[Path],
    out_dir: Path,
    data_root: Path | None = None,
    workers: int = 2,
    resume: bool = False,
    options: dict | None = None,
    sequences: list[str] | None = None,
    config: dict | None = None,
    executor: ExecutorConfig | None = None,
) -> dict:
    """Evaluate run folders, and run then evaluate ``sequences`` (with ``config``, a dict of
    :class:`~evvo.config.EvvoConfig`), in ``workers`` parallel processes or as the tasks of
    ``executor`` (e.g. Ray); writes summary.json and summary.md.

    A run that fails, or whose worker process dies, is reported as failed and the others go on.
    With ``resume``, results saved by an earlier batch for the same run files, options (and, for
    sequences, config) are reused. Paths (folders, sequence files, data root, checkpoints) are
    made absolute here, on the driver; ``m3ed/<name>`` and the default data root are resolved
    by the worker.
    """
    executor = executor or ExecutorConfig(workers=workers)
    out_dir = Path(out_dir).resolve()
    data_root = Path(data_root).resolve() if data_root is not None else None
    config = _absolute_checkpoints(config or {})
    prepare_out_dir(out_dir)
    options = options or {}
    # key -> (job, job arguments, run folder, output folder)
    targets: dict[str, tuple] = {}
    for r in run_dirs:
        run_dir = Path(r).resolve()
        run_out = out_dir / _output_name(run_dir)
        targets[str(run_dir)] = (
            evaluate_run,
            (run_dir, run_out, data_root, options),
            run_dir,
            run_out,
        )
    result_config = {k: v for k, v in config.items() if k != "batch"}  # the resume key's part
    for sequence in sequences or []:
        if not sequence.startswith("m3ed/") and Path(sequence).exists():
            sequence = str(Path(sequence).resolve())
        digest = hashlib.sha1(
            json.dumps([sequence, result_config], sort_keys=True, default=str).encode()
        ).hexdigest()[:8]
        run_out = out_dir / f"{Path(sequence).name.removesuffix('_data.h5')}-{digest}"
        targets[f"sequence:{sequence}"] = (
            run_and_evaluate,
            (sequence, run_out, data_root, config, options),
            run_out / "run",
            run_out,
        )
    results: dict[str, dict] = {}
    todo = []
    for key, (_, _, run_dir, run_out) in targets.items():
        saved = _saved_entry(run_dir.resolve(), run_out, options) if resume else None
        if saved is not None:
            results[key] = saved
        else:
            run_out.mkdir(parents=True, exist_ok=True)
            todo.append(key)
    done = run_jobs({key: Job(targets[key][0], targets[key][1]) for key in todo}, executor)
    for key, result in done.items():
        if isinstance(result, JobFailure):  # the worker died: no entry of its own
            run_dir = targets[key][2]
            result = _failed_entry(str(run_dir), _sequence_of(key, run_dir), result.error)
        results[key] = result
    ordered = [results[key] for key in targets]
    ok = [r for r in ordered if r["status"] == "ok"]
    summary = {
        "results": ordered,
        "summary": {
            "num_ok": len(ok),
            "num_failed": len(ordered) - len(ok),
            "mean_ate_trans_rmse_m": float(np.mean([r["ate_trans_rmse_m"] for r in ok]))
            if ok
            else None,
        },
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    (out_dir / "summary.md").write_text(format_summary(summary))
    return summary


def _absolute_checkpoints(config: dict) -> dict:
    """``config`` with its network checkpoint paths absolute (workers may run elsewhere)."""
    out = dict(config)
    for section in ("tracker", "disparity"):
        path = (out.get(section) or {}).get("checkpoint")
        if path is not None:
            out[section] = {**out[section], "checkpoint": str(Path(path).resolve())}
    return out


def format_summary(summary: dict) -> str:
    lines = [
        "| sequence | status | ATE trans RMSE [m] | path [m] | realtime factor | error |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["results"]:
        ate = "" if r["ate_trans_rmse_m"] is None else f"{r['ate_trans_rmse_m']:.4f}"
        path = "" if r["path_length_m"] is None else f"{r['path_length_m']:.2f}"
        rtf = "" if r["realtime_factor"] is None else f"{r['realtime_factor']:.2f}"
        lines.append(
            f"| {r['sequence'] or r['run']} | {r['status']} | {ate} | {path} | {rtf} | "
            f"{r['error'] or ''} |"
        )
    s = summary["summary"]
    mean = "n/a" if s["mean_ate_trans_rmse_m"] is None else f"{s['mean_ate_trans_rmse_m']:.4f} m"
    lines.append(f"\n{s['num_ok']} ok, {s['num_failed']} failed; mean ATE trans RMSE {mean}")
    return "\n".join(lines)
