"""Library entry points of ``evvo eval`` and ``evvo eval-batch``."""

from __future__ import annotations

import json
import logging
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from evvo.tools.evaluate.align import AlignMode
from evvo.tools.evaluate.metrics import DeltaUnit, Evaluation, evaluate
from evvo.tools.evaluate.report import write_report
from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError, read_tum

from evvo.errors import EvvoError
from evvo.sequence.m3ed import Sequence

log = logging.getLogger(__name__)

RUN_TRAJECTORY = "trajectory.tum"
RUN_INFO = "run.json"


def reference_from_sequence(sequence: str, data_root: Path | None, est: Trajectory) -> Trajectory:
    """GT poses of ``sequence`` interpolated (SE3) to the estimate's stamps inside the GT range."""
    with Sequence.open(sequence, data_root) as seq:
        gt = seq.pose_gt
        if gt is None:
            raise TrajectoryError(f"sequence '{sequence}': no pose ground truth (a test sequence?)")
    t_us = est.t_s * 1e6
    inside = gt.covers(t_us)
    if not inside.any():
        raise TrajectoryError(
            f"{est.name}: no stamp inside the GT range [{gt.t_us[0] / 1e6:.3f}, "
            f"{gt.t_us[-1] / 1e6:.3f}] s of '{sequence}'"
        )
    if not inside.all():
        log.info("%s: %d stamps outside the GT range ignored", est.name, int((~inside).sum()))
    return Trajectory(est.t_s[inside], gt.interpolate(t_us[inside]), name=f"{sequence} GT")


def evaluate_files(
    est_path: Path,
    gt_path: Path | None = None,
    sequence: str | None = None,
    data_root: Path | None = None,
    align_mode: AlignMode = AlignMode.se3,
    max_diff_s: float = 0.01,
    rpe_delta: float = 1.0,
    rpe_unit: DeltaUnit = DeltaUnit.s,
) -> Evaluation:
    """Evaluate a TUM estimate against a TUM reference or a sequence's GT."""
    if (gt_path is None) == (sequence is None):
        raise TrajectoryError("give exactly one of --gt FILE.tum and --sequence SEQ")
    est = read_tum(est_path, name="estimate")
    if gt_path is not None:
        ref = read_tum(gt_path, name="ground truth")
    else:
        ref = reference_from_sequence(sequence, data_root, est)
    return evaluate(ref, est, align_mode, max_diff_s, rpe_delta, rpe_unit)


def evaluate_run(run_dir: Path, out_dir: Path, data_root: Path | None, options: dict) -> dict:
    """Evaluate one run folder (``trajectory.tum`` + ``run.json`` naming its sequence).

    Never raises for bad input: a failure is returned as ``status: failed`` with a one-line error.
    """
    run_dir = Path(run_dir)
    entry = {
        "run": str(run_dir),
        "sequence": None,
        "status": "failed",
        "error": None,
        "ate_trans_rmse_m": None,
        "path_length_m": None,
        "realtime_factor": None,
    }
    try:
        info = _read_run_info(run_dir)
        entry["sequence"] = info["sequence"]
        entry["realtime_factor"] = info.get("realtime_factor")
        root = Path(info["data_root"]) if info.get("data_root") else data_root
        evaluation = evaluate_files(
            run_dir / RUN_TRAJECTORY, sequence=info["sequence"], data_root=root, **options
        )
        report = write_report(evaluation, out_dir, title=str(info["sequence"]))
        entry.update(
            status="ok",
            ate_trans_rmse_m=report["ate_trans_rmse_m"],
            path_length_m=report["path_length_m"],
            report=str(out_dir / "report.json"),
        )
    except EvvoError as err:
        entry["error"] = str(err).splitlines()[0]
    except Exception as err:
        entry["error"] = f"internal error: {type(err).__name__}: {err}".splitlines()[0]
    return entry


def _read_run_info(run_dir: Path) -> dict:
    path = run_dir / RUN_INFO
    if not run_dir.is_dir():
        raise TrajectoryError(f"{run_dir}: run folder not found")
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: not found (a run folder holds run.json)") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise TrajectoryError(f"{path}: not valid JSON") from None
    if not isinstance(info, dict) or not isinstance(info.get("sequence"), str):
        raise TrajectoryError(f"{path}: missing key 'sequence'")
    return info


def evaluate_batch(
    run_dirs: list[Path],
    out_dir: Path,
    data_root: Path | None = None,
    workers: int = 2,
    resume: bool = False,
    options: dict | None = None,
) -> dict:
    """Evaluate run folders in parallel processes; writes summary.json and summary.md."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    options = options or {}
    targets = {}
    for k, run_dir in enumerate(run_dirs):
        name = f"{k:03d}_{Path(run_dir).name}"
        targets[name] = (Path(run_dir), out_dir / name)
    results: dict[str, dict] = {}
    todo = []
    for name, (_, run_out) in targets.items():
        previous = run_out / "entry.json"
        if resume and previous.is_file():
            results[name] = json.loads(previous.read_text())
        else:
            todo.append(name)
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo)))) as pool:
            futures = {
                name: pool.submit(evaluate_run, *targets[name], data_root, options) for name in todo
            }
            for name, future in futures.items():
                results[name] = future.result()
                if results[name]["status"] == "ok":
                    (targets[name][1] / "entry.json").write_text(json.dumps(results[name]))
    ordered = [results[name] for name in targets]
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
