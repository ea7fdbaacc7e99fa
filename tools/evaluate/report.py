"""Evaluation reports: report.json, report.md and a trajectory plot (PNG, headless matplotlib)."""

from __future__ import annotations

import json
from pathlib import Path

from evvo.tools.evaluate.metrics import Evaluation

PLOT_NAME = "trajectory.png"


def format_table(result: dict) -> str:
    """The ATE/RPE table as markdown."""

    def fmt(value: float | None, scale: float = 1.0, digits: int = 4) -> str:
        return "n/a" if value is None else f"{value * scale:.{digits}f}"

    rows = [
        ("pairs", str(result["num_pairs"])),
        ("alignment", result["align"]),
        ("path length [m]", fmt(result["path_length_m"], digits=3)),
        ("ATE trans RMSE [m]", fmt(result["ate_trans_rmse_m"])),
        (
            "ATE trans mean / median / max [m]",
            " / ".join(
                fmt(result[k])
                for k in ("ate_trans_mean_m", "ate_trans_median_m", "ate_trans_max_m")
            ),
        ),
        ("ATE rot RMSE [deg]", fmt(result["ate_rot_rmse_deg"], digits=3)),
        (
            f"RPE trans RMSE [m] (delta {result['rpe_delta']:g} {result['rpe_unit']})",
            fmt(result["rpe_trans_rmse_m"]),
        ),
        ("RPE rot RMSE [deg]", fmt(result["rpe_rot_rmse_deg"], digits=3)),
        ("drift [% of path]", fmt(result["drift_pct"], digits=2)),
    ]
    lines = ["| metric | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines)


def write_report(
    evaluation: Evaluation, out_dir: Path, title: str, extra: dict | None = None
) -> dict:
    """Write report.json, report.md and the plot into ``out_dir``; returns the JSON content."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = dict(evaluation.to_dict(), **(extra or {}))
    plot_trajectories(evaluation, out_dir / PLOT_NAME, title)
    (out_dir / "report.json").write_text(json.dumps(result, indent=2))
    (out_dir / "report.md").write_text(
        f"# {title}\n\n{format_table(result)}\n\n![trajectory]({PLOT_NAME})\n"
    )
    return result


def plot_trajectories(evaluation: Evaluation, path: Path, title: str) -> Path:
    """Top view (x-z, the camera's ground plane), positions per axis and error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref, est = evaluation.ref, evaluation.est_aligned
    t = ref.t_s - ref.t_s[0]
    fig = plt.figure(figsize=(12, 7), constrained_layout=True)
    grid = fig.add_gridspec(3, 2)
    top = fig.add_subplot(grid[:, 0])
    top.plot(ref.positions[:, 0], ref.positions[:, 2], "k-", label="ground truth")
    top.plot(
        est.positions[:, 0],
        est.positions[:, 2],
        "C1-",
        label=f"estimate ({evaluation.align.value})",
    )
    top.plot(*ref.positions[0, [0, 2]], "go", label="start")
    top.set_xlabel("x [m]")
    top.set_ylabel("z [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(loc="best")
    top.set_title(f"{title}: top view")
    axes = fig.add_subplot(grid[0:2, 1])
    for k, name in enumerate("xyz"):
        axes.plot(t, ref.positions[:, k], f"C{k}-", label=f"{name} GT")
        axes.plot(t, est.positions[:, k], f"C{k}--", label=f"{name} est")
    axes.set_ylabel("position [m]")
    axes.legend(ncol=3, fontsize="small")
    err = fig.add_subplot(grid[2, 1], sharex=axes)
    err.plot(t, evaluation.ate_trans_errors, "C3-")
    rmse = evaluation.ate_trans.rmse
    err.axhline(rmse, color="C3", ls=":", label=f"RMSE {rmse:.4f} m")
    err.set_xlabel("time [s]")
    err.set_ylabel("ATE [m]")
    err.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
