"""ATE and RPE as evo computes them, plus path length and drift.

- ATE (evo_ape): per matched pose ``E = inv(T_ref) @ T_est_aligned``; translation error
  ``|E_t|`` m, rotation error the angle of ``E_R`` in degrees.
- RPE (evo_rpe): pairs (i, j) picked on the estimate (evo's default) by frames, metres of path
  (evo's consecutive, non-overlapping pairs) or seconds (not in evo, whose ``--delta_unit``
  has no seconds: the first pose at least delta after the anchor's stamp);
  ``E = inv(inv(Q_i) Q_j) @ inv(P_i) P_j`` with Q the reference, P the aligned estimate.
- Path length: the reference's whole path between the first and last matched stamps, at all
  its own stamps (not only the matched ones, whose chords cut corners).
- Drift: end-point position error after aligning the first poses, in % of that path length.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from evvo.sequence.calib import invert_se3
from evvo.tools.evaluate.align import AlignMode, align
from evvo.tools.evaluate.associate import associate
from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError

# an RPE span in seconds this much short of the delta still counts: float stamps (TUM files
# carry microseconds; at Unix-epoch magnitudes a float64 resolves about 0.24 us)
SPAN_TOLERANCE_S = 1e-6


class DeltaUnit(str, enum.Enum):
    frames = "frames"
    m = "m"
    s = "s"


@dataclass(frozen=True)
class Stats:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, errors: np.ndarray) -> Stats:
        e = np.asarray(errors, dtype=np.float64)
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(e.mean()),
            median=float(np.median(e)),
            std=float(e.std()),
            min=float(e.min()),
            max=float(e.max()),
        )


def rotation_angles_deg(R: np.ndarray) -> np.ndarray:
    """(N,) rotation angles of (N, 3, 3) matrices, degrees."""
    return np.rad2deg(np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=1))


def ate_errors(ref: Trajectory, est: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose translation (m) and rotation (deg) errors of associated, aligned trajectories."""
    E = invert_se3(ref.T_world_cam) @ est.T_world_cam
    return np.linalg.norm(E[:, :3, 3], axis=1), rotation_angles_deg(E[:, :3, :3])


def rpe_pairs(traj: Trajectory, delta: float, unit: DeltaUnit) -> np.ndarray:
    """(P, 2) index pairs (i, j) on ``traj``, consecutive and non-overlapping, as evo's default.

    Frames and metres as evo (``filter_pairs_by_index``, ``filter_pairs_by_path``: the path
    summed from the anchor); seconds (evo has none) measured from the anchor's stamp: j is the
    first pose with ``t[j] - t[i] >= delta`` (less :data:`SPAN_TOLERANCE_S`: stamps 0.01 s
    apart in float are 0.09999999999999 s apart after ten steps), the next anchor is j.
    """
    n = len(traj)
    if unit == DeltaUnit.frames:
        if delta != int(delta) or delta < 1:
            raise TrajectoryError(f"RPE delta in frames must be an integer >= 1, got {delta}")
        ids = np.arange(0, n, int(delta))
    elif unit == DeltaUnit.m:
        steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
        ids = [0]
        acc = 0.0
        for i, step_len in enumerate(steps, start=1):
            acc += float(step_len)
            if acc >= delta:
                ids.append(i)
                acc = 0.0
        ids = np.array(ids)
    else:
        t = traj.t_s
        ids = [0]
        while True:
            j = int(np.searchsorted(t, t[ids[-1]] + delta - SPAN_TOLERANCE_S, side="left"))
            j = max(j, ids[-1] + 1)
            if j >= n:
                break
            ids.append(j)
        ids = np.array(ids)
    return np.column_stack([ids[:-1], ids[1:]]) if len(ids) > 1 else np.zeros((0, 2), int)


def rpe_errors(
    ref: Trajectory, est: Trajectory, delta: float, unit: DeltaUnit
) -> tuple[np.ndarray, np.ndarray]:
    pairs = rpe_pairs(est, delta, unit)
    if len(pairs) == 0:
        return np.zeros(0), np.zeros(0)
    i, j = pairs[:, 0], pairs[:, 1]
    Q = invert_se3(ref.T_world_cam[i]) @ ref.T_world_cam[j]
    P = invert_se3(est.T_world_cam[i]) @ est.T_world_cam[j]
    E = invert_se3(Q) @ P
    return np.linalg.norm(E[:, :3, 3], axis=1), rotation_angles_deg(E[:, :3, :3])


@dataclass
class Evaluation:
    """Everything ``evvo eval`` reports; ``to_dict`` gives the contract's JSON keys."""

    align: AlignMode
    max_diff_s: float
    num_pairs: int
    path_length_m: float  # the reference's path between the first and last pair, all its stamps
    ate_trans: Stats
    ate_rot: Stats
    rpe_delta: float
    rpe_unit: DeltaUnit
    rpe_trans: Stats | None
    rpe_rot: Stats | None
    drift_pct: float | None
    scale: float
    ref: Trajectory
    est_aligned: Trajectory
    ate_trans_errors: np.ndarray
    ate_rot_errors: np.ndarray

    rpe_num_pairs: int = 0

    def to_dict(self) -> dict:
        rpe = self.rpe_trans is not None and self.rpe_rot is not None
        return {
            "num_pairs": self.num_pairs,
            "align": self.align.value,
            "max_diff_s": self.max_diff_s,
            "path_length_m": self.path_length_m,
            "duration_s": float(self.ref.t_s[-1] - self.ref.t_s[0]),
            "ate_trans_rmse_m": self.ate_trans.rmse,
            "ate_trans_mean_m": self.ate_trans.mean,
            "ate_trans_median_m": self.ate_trans.median,
            "ate_trans_std_m": self.ate_trans.std,
            "ate_trans_max_m": self.ate_trans.max,
            "ate_rot_rmse_deg": self.ate_rot.rmse,
            "ate_rot_mean_deg": self.ate_rot.mean,
            "ate_rot_median_deg": self.ate_rot.median,
            "ate_rot_max_deg": self.ate_rot.max,
            "rpe_delta": self.rpe_delta,
            "rpe_unit": self.rpe_unit.value,
            "rpe_num_pairs": self.rpe_num_pairs,
            "rpe_trans_rmse_m": self.rpe_trans.rmse if rpe else None,
            "rpe_trans_mean_m": self.rpe_trans.mean if rpe else None,
            "rpe_rot_rmse_deg": self.rpe_rot.rmse if rpe else None,
            "rpe_rot_mean_deg": self.rpe_rot.mean if rpe else None,
            "drift_pct": self.drift_pct,
            "sim3_scale": self.scale,
        }


def evaluate(
    ref: Trajectory,
    est: Trajectory,
    align_mode: AlignMode = AlignMode.se3,
    max_diff_s: float = 0.01,
    rpe_delta: float = 1.0,
    rpe_unit: DeltaUnit = DeltaUnit.s,
    path_ref: Trajectory | None = None,
) -> Evaluation:
    """Associate, align and measure ``est`` against ``ref``; the path length on ``path_ref``
    (default ``ref``: a reference reduced to some stamps still has its path measured on all)."""
    ref_a, est_a = associate(ref, est, max_diff_s)
    aligned, alignment = align(est_a, ref_a, align_mode)
    t_err, r_err = ate_errors(ref_a, aligned)
    rpe_t, rpe_r = rpe_errors(ref_a, aligned, rpe_delta, rpe_unit)
    # the reference's whole path over the span the pairs cover, at all its own stamps: the
    # pairs alone (an estimate at 25 Hz matches every other 10 Hz GT stamp) cut corners
    path = (ref if path_ref is None else path_ref).within(ref_a.t_s[0], ref_a.t_s[-1]).path_length_m
    drift = None
    if path > 0:
        origin, _ = align(est_a, ref_a, AlignMode.origin)
        drift = float(100 * np.linalg.norm(origin.positions[-1] - ref_a.positions[-1]) / path)
    return Evaluation(
        align=align_mode,
        max_diff_s=max_diff_s,
        num_pairs=len(ref_a),
        path_length_m=path,
        ate_trans=Stats.of(t_err),
        ate_rot=Stats.of(r_err),
        rpe_delta=rpe_delta,
        rpe_unit=rpe_unit,
        rpe_trans=Stats.of(rpe_t) if len(rpe_t) else None,
        rpe_rot=Stats.of(rpe_r) if len(rpe_r) else None,
        drift_pct=drift,
        scale=alignment.scale,
        ref=ref_a,
        est_aligned=aligned,
        ate_trans_errors=t_err,
        ate_rot_errors=r_err,
        rpe_num_pairs=len(rpe_t),
    )
