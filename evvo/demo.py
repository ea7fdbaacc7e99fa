"""``evvo demo``: simulate the embedded demo sequence (cached), run the pipeline in the modes
that run on its side-by-side rig, evaluate each against the GT and tabulate the ATE."""

from __future__ import annotations

from pathlib import Path

from evvo.config import load_config
from evvo.outputs import TRAJECTORY
from evvo.pipeline import run_pipeline

# (tracks, disparity): GT reference, KLT with GT depth, and the default (KLT + classical)
DEMO_MODES = (("gt", "gt"), ("klt", "gt"), ("klt", "classical"))


def run_demo(out_dir: Path, cache_dir: Path | None = None, progress: bool = False) -> dict:
    """Returns the evaluation of the default mode (klt + classical) with ``runs``: one row per
    mode."""
    from evvo.tools.evaluate.evaluate import evaluate_files, write_outputs
    from evvo.tools.simulate.config import preset
    from evvo.tools.simulate.run import cached_sequence

    data = cached_sequence(preset("demo"), cache_dir, progress=progress)
    rows = []
    for tracks, disparity in DEMO_MODES:
        cfg = load_config(None, [f"tracker.mode={tracks}", f"disparity.method={disparity}"])
        run_dir = Path(out_dir) / f"{tracks}-{disparity}"
        info = run_pipeline(str(data), cfg, run_dir, progress=progress)
        evaluation = evaluate_files(run_dir / TRAJECTORY, sequence=str(data))
        report = write_outputs(evaluation, run_dir / "eval", f"demo, {tracks} + {disparity}")
        rows.append(
            {
                "tracks": tracks,
                "disparity": disparity,
                "run_dir": str(run_dir),
                "ate_trans_rmse_m": report["ate_trans_rmse_m"],
                "ate_pct_of_path": 100 * report["ate_trans_rmse_m"] / report["path_length_m"],
                "rpe_trans_rmse_m": report["rpe_trans_rmse_m"],
                "path_length_m": report["path_length_m"],
                "realtime_factor": info["realtime_factor"],
                "num_failures": info["num_failures"],
                "report": report,
            }
        )
    default = next(r for r in rows if (r["tracks"], r["disparity"]) == ("klt", "classical"))
    return {**default["report"], "sequence": str(data), "runs": [_row(r) for r in rows]}


def _row(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "report"}


def format_demo(result: dict) -> str:
    lines = [
        f"demo sequence: {result['sequence']} (path {result['path_length_m']:.2f} m)",
        "",
        "| tracks | disparity | ATE RMSE [m] | ATE [% path] | RPE trans [m/s] | real-time factor "
        "| failures |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        rpe = "" if r["rpe_trans_rmse_m"] is None else f"{r['rpe_trans_rmse_m']:.4f}"
        lines.append(
            f"| {r['tracks']} | {r['disparity']} | {r['ate_trans_rmse_m']:.4f} | "
            f"{r['ate_pct_of_path']:.2f} | {rpe} | {r['realtime_factor']:.2f} | "
            f"{r['num_failures']} |"
        )
    lines += [
        "",
        "ATE after SE3 alignment; real-time factor = compute time / sequence time.",
        "Outputs (trajectory.tum, run.json, eval/report.md, eval/trajectory.png): "
        + ", ".join(r["run_dir"] for r in result["runs"]),
        "More modes (hybrid/events tracks, learned disparity): evvo run --tracks ... "
        "--disparity ..., and evvo bench --pipeline for the held-out table.",
    ]
    return "\n".join(lines)
