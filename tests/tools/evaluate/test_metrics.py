"""ATE / RPE agree with evo (the reference implementation) on exact cases, random and real data."""

import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evvo.tools.evaluate.align import AlignMode
from evvo.tools.evaluate.metrics import DeltaUnit, evaluate
from evvo.tools.evaluate.trajectory import Trajectory, read_tum, write_tum

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402
from evo.tools import file_interface  # noqa: E402

REAL = Path(__file__).resolve().parents[3].parent / "shared" / "testdata" / "real-trajectories"
REAL_PAIRS = [
    (f"gt_rpg/{n}.txt", f"est_rpg/stamped_traj_estimate_{n}.txt")
    for n in ("bin", "box2", "desk2", "monitor", "reader")
] + [
    (
        f"gt_mvsec/stamped_groundtruth_of_indoorflying{i}.txt",
        f"est_mvsec/stamped_traj_indoor{i}.txt",
    )
    for i in range(1, 5)
]
EVO_REFERENCE_CM = {
    "bin": 2.3,
    "box2": 4.3,
    "desk2": 1.6,
    "monitor": 2.3,
    "reader": 2.7,
    "indoor1": 7.6,
    "indoor2": 10.1,
    "indoor3": 7.3,
    "indoor4": 5.6,
}


def _random_walk(rng, n=300, dt=0.05):
    t = np.cumsum(rng.uniform(0.8, 1.2, n) * dt)
    pos = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.03, (n, 3)), axis=0)).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = rot, pos
    return Trajectory(t, T)


def _to_evo(traj: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(poses_se3=list(traj.T_world_cam), timestamps=traj.t_s.copy())


def _evo_ate(ref, est, max_diff, mode, relation):
    r, e = sync.associate_trajectories(_to_evo(ref), _to_evo(est), max_diff=max_diff)
    e = copy.deepcopy(e)
    if mode == AlignMode.se3:
        e.align(r)
    elif mode == AlignMode.sim3:
        e.align(r, correct_scale=True)
    elif mode == AlignMode.origin:
        e.align_origin(r)
    ape = evo_metrics.APE(relation)
    ape.process_data((r, e))
    return ape.get_statistic(evo_metrics.StatisticsType.rmse), r.num_poses, (r, e)


def _perturbed(rng, ref, scale=1.0, jitter_s=0.004, noise_m=0.02):
    T = ref.T_world_cam.copy()
    T[:, :3, 3] = T[:, :3, 3] * scale + rng.normal(0, noise_m, (len(ref), 3))
    T[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, 0.01, (len(ref), 3))).as_matrix() @ T[:, :3, :3]
    )
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    offset[:3, 3] = [1.0, -2.0, 0.5]
    t = ref.t_s + rng.uniform(-jitter_s, jitter_s, len(ref))
    keep = np.concatenate([[True], np.diff(t) > 0])
    return Trajectory(t[keep], (offset @ T)[keep])


def test_exact_cases_from_method_notes():
    rng = np.random.default_rng(0)
    ref = _random_walk(rng)
    shifted = ref.transformed(np.eye(4))
    T = shifted.T_world_cam.copy()
    T[:, 0, 3] += 0.1
    off = Trajectory(ref.t_s, T)
    assert evaluate(ref, off, AlignMode.none).ate_trans.rmse == pytest.approx(0.1, abs=1e-12)
    assert evaluate(ref, off, AlignMode.se3).ate_trans.rmse == pytest.approx(0.0, abs=1e-9)
    assert evaluate(ref, off, AlignMode.sim3).ate_trans.rmse == pytest.approx(0.0, abs=1e-9)
    doubled = ref.transformed(np.eye(4), scale=2.0)
    assert evaluate(ref, doubled, AlignMode.se3).ate_trans.rmse > 0.01
    sim3 = evaluate(ref, doubled, AlignMode.sim3)
    assert sim3.ate_trans.rmse == pytest.approx(0.0, abs=1e-9)
    assert sim3.scale == pytest.approx(0.5)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mode", [AlignMode.se3, AlignMode.sim3, AlignMode.none, AlignMode.origin])
def test_random_trajectories_agree_with_evo(seed, mode):
    rng = np.random.default_rng(seed)
    ref = _random_walk(rng, n=int(rng.integers(50, 400)))
    est = _perturbed(rng, ref, scale=rng.uniform(0.5, 2.0) if mode == AlignMode.sim3 else 1.0)
    if seed % 2:  # a sparser estimate: association starts from the shorter one
        est = est.subset(np.arange(0, len(est), 3))
    ours = evaluate(ref, est, mode, max_diff_s=0.01)
    rmse, pairs, (r, e) = _evo_ate(ref, est, 0.01, mode, evo_metrics.PoseRelation.translation_part)
    assert ours.num_pairs == pairs
    assert ours.ate_trans.rmse == pytest.approx(rmse, rel=1e-6)
    rot, _, _ = _evo_ate(ref, est, 0.01, mode, evo_metrics.PoseRelation.rotation_angle_deg)
    assert ours.ate_rot.rmse == pytest.approx(rot, rel=1e-6)
    # RPE with the same aligned pair
    for delta, unit, evo_unit in (
        (1, DeltaUnit.frames, evo_metrics.Unit.frames),
        (5, DeltaUnit.frames, evo_metrics.Unit.frames),
        (0.3, DeltaUnit.m, evo_metrics.Unit.meters),
    ):
        rpe = evo_metrics.RPE(
            evo_metrics.PoseRelation.translation_part,
            delta,
            evo_unit,
            rel_delta_tol=0.1,
            all_pairs=False,
            pairs_from_reference=False,
        )
        rpe.process_data((r, e))
        mine = evaluate(ref, est, mode, max_diff_s=0.01, rpe_delta=delta, rpe_unit=unit)
        assert mine.rpe_trans.rmse == pytest.approx(
            rpe.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6
        )


@pytest.mark.parametrize(("gt_name", "est_name"), REAL_PAIRS)
def test_real_trajectories_agree_with_evo(gt_name, est_name):
    gt_path, est_path = REAL / gt_name, REAL / est_name
    if not gt_path.exists():
        pytest.skip("shared/testdata not available")
    r = file_interface.read_tum_trajectory_file(str(gt_path))
    e = file_interface.read_tum_trajectory_file(str(est_path))
    r, e = sync.associate_trajectories(r, e, max_diff=0.02)
    e = copy.deepcopy(e)
    e.align(r)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    ours = evaluate(read_tum(gt_path), read_tum(est_path), AlignMode.se3, max_diff_s=0.02)
    assert ours.num_pairs == r.num_poses
    evo_rmse = ape.get_statistic(evo_metrics.StatisticsType.rmse)
    assert ours.ate_trans.rmse == pytest.approx(evo_rmse, rel=1e-6)
    key = est_name.split("_")[-1].removesuffix(".txt")
    assert ours.ate_trans.rmse * 100 == pytest.approx(EVO_REFERENCE_CM[key], abs=0.06)


def test_tum_round_trip(tmp_path):
    ref = _random_walk(np.random.default_rng(3), n=40)
    back = read_tum(write_tum(tmp_path / "t.tum", ref))
    np.testing.assert_allclose(back.t_s, ref.t_s, atol=1e-6)
    np.testing.assert_allclose(back.T_world_cam, ref.T_world_cam, atol=1e-8)


def test_path_is_the_references_whole_path_over_the_matched_span():
    """A zig-zag reference at 10 Hz and an estimate matching only every other stamp (as a
    25 Hz estimate against 10 Hz GT): the path is the reference's, not the pairs' chords,
    and it stops at the last pair."""
    t = np.arange(11) * 0.1
    T = np.tile(np.eye(4), (11, 1, 1))
    T[:, 0, 3] = t  # 1 m along x ...
    T[1::2, 1, 3] = 0.1  # ... with a 10 cm step sideways at every odd stamp
    ref = Trajectory(t, T)
    est = ref.subset(np.arange(0, 9, 2))  # stamps 0.0, 0.2, ..., 0.8
    result = evaluate(ref, est, AlignMode.none)
    assert result.num_pairs == 5
    assert result.ate_trans.rmse == pytest.approx(0.0, abs=1e-12)
    zigzag = 8 * np.hypot(0.1, 0.1)  # the 8 segments from 0.0 to 0.8 s
    assert result.path_length_m == pytest.approx(zigzag)
    assert result.path_length_m > 1.3 * est.path_length_m  # the chords: 0.8 m


def test_rpe_in_seconds_measures_each_span_from_its_anchor():
    """60 s at 100 Hz, delta 0.1 s: every pair spans 10 poses. Summed float steps (the old
    rule) fall short of 0.1 after ten steps now and then and took an eleventh (0.11 s).

    evo has no seconds unit to compare with (``evo_rpe --delta_unit`` takes f, d, r, m;
    ``id_pairs_from_delta`` refuses ``Unit.seconds``); on a uniform-rate trajectory, delta 0.1 s
    must be evo's delta of 10 frames: the same pairs (``filter_pairs_by_index``) and the same
    RPE (``evo.core.metrics.RPE``, translation and rotation) of a noisy estimate."""
    from evo.core import filters

    from evvo.tools.evaluate.metrics import rpe_pairs

    rng = np.random.default_rng(3)
    n = 6000
    ref = _random_walk(rng, n=n)
    ref = Trajectory(np.arange(n) * 0.01, ref.T_world_cam)
    T = ref.T_world_cam.copy()
    T[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_matrix()
    est = Trajectory(ref.t_s, T)
    pairs = rpe_pairs(est, 0.1, DeltaUnit.s)
    spans = np.diff(est.t_s[pairs], axis=1)[:, 0]
    assert np.all(spans >= 0.1 - 1e-9) and np.all(spans < 0.105), np.unique(spans.round(4))
    evo_pairs = filters.filter_pairs_by_index(list(est.T_world_cam), 10)
    assert pairs.tolist() == [list(p) for p in evo_pairs]
    ours = evaluate(ref, est, AlignMode.none, 0.001, 0.1, DeltaUnit.s)
    for relation, mine in (
        (evo_metrics.PoseRelation.translation_part, ours.rpe_trans.rmse),
        (evo_metrics.PoseRelation.rotation_angle_deg, ours.rpe_rot.rmse),
    ):
        rpe = evo_metrics.RPE(relation, delta=10, delta_unit=evo_metrics.Unit.frames)
        rpe.process_data((_to_evo(ref), _to_evo(est)))
        assert mine == pytest.approx(rpe.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    # stamps at a Unix-epoch offset (float64 resolves ~0.24 us there): still 10 poses a pair
    epoch = Trajectory(est.t_s + 1.5e9, est.T_world_cam)
    assert rpe_pairs(epoch, 0.1, DeltaUnit.s).tolist() == pairs.tolist()
