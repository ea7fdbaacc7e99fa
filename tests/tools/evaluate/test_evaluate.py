import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.sequence.m3ed import Sequence
from evvo.tools.evaluate.align import AlignMode
from evvo.tools.evaluate.evaluate import evaluate_batch
from evvo.tools.evaluate.trajectory import Trajectory, write_tum

runner = CliRunner()
KEYS = (
    "num_pairs",
    "align",
    "path_length_m",
    "ate_trans_rmse_m",
    "ate_trans_mean_m",
    "ate_trans_max_m",
    "ate_rot_rmse_deg",
    "rpe_trans_rmse_m",
    "rpe_rot_rmse_deg",
)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("evalsim")
    for name, seed in (("s1", 1), ("s2", 2)):
        simulate(build_config("tiny", name=name, seed=seed, duration_s=0.3, pose_rate_hz=100), root)
    return root


def _noisy_estimate(root, name, noise_m, path):
    """The sequence's GT at 100 Hz, moved to another frame, with position noise."""
    with Sequence.open(f"m3ed/{name}", root) as seq:
        gt = seq.pose_gt
        t_us = np.arange(gt.t_us[0], gt.t_us[-1], 10_000)
        T = gt.interpolate(t_us)
    rng = np.random.default_rng(0)
    T[:, :3, 3] += rng.normal(0, noise_m, (len(T), 3))
    offset = np.eye(4)
    offset[:3, 3] = [5.0, 1.0, -2.0]
    return write_tum(path, Trajectory(t_us / 1e6, offset @ T))


def test_eval_against_sequence_gt(sim_root, tmp_path):
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "est.tum")
    out = tmp_path / "report"
    result = runner.invoke(
        app,
        [
            "eval",
            "--est",
            str(est),
            "-s",
            "m3ed/s1",
            "--data-root",
            str(sim_root),
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert all(k in report for k in KEYS)
    assert report["num_pairs"] == 30
    assert 0.008 < report["ate_trans_rmse_m"] < 0.03  # the noise, sigma 1 cm per axis
    assert report["align"] == "se3"
    for name in ("report.json", "report.md", "trajectory.png"):
        assert (out / name).stat().st_size > 100
    assert json.loads((out / "report.json").read_text()) == report
    none = runner.invoke(
        app,
        [
            "eval",
            "--est",
            str(est),
            "-s",
            "m3ed/s1",
            "--data-root",
            str(sim_root),
            "--align",
            "none",
            "--json",
        ],
    )
    assert json.loads(none.stdout)["ate_trans_rmse_m"] > 4.0  # the 5.5 m offset stays


def test_eval_errors(sim_root, tmp_path):
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "est.tum")
    cases = [
        (["--est", str(est)], "exactly one of"),
        (
            ["--est", str(est), "-s", "m3ed/s1", "--data-root", str(sim_root), "--align", "x"],
            "--align 'x'",
        ),
        (["--est", str(tmp_path / "none.tum"), "--gt", str(est)], "file not found"),
    ]
    far = tmp_path / "far.tum"
    far.write_text("100.0 0 0 0 0 0 0 1\n100.1 1 0 0 0 0 0 1\n100.2 1 1 0 0 0 0 1\n")
    cases.append(
        (
            ["--est", str(far), "-s", "m3ed/s1", "--data-root", str(sim_root)],
            "no stamp inside the GT range",
        )
    )
    cases.append((["--est", str(far), "--gt", str(est)], "no matching timestamps"))
    for args, message in cases:
        result = runner.invoke(app, ["eval", *args])
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr and "Traceback" not in result.output


def test_eval_at_the_stamps_of_another_run(sim_root, tmp_path):
    """--common: two runs of different pose rates evaluated at the same GT stamps, over the
    same path; against a TUM GT file too; no common stamp is a one-line error."""
    fast = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "fast.tum")  # 100 Hz
    rows = np.loadtxt(fast)
    slow = tmp_path / "slow.tum"
    np.savetxt(slow, rows[::4], fmt="%.9f")  # 25 Hz, the same poses

    def ate(*args):
        base = ["eval", "--json", "-s", "m3ed/s1", "--data-root", str(sim_root)]
        result = runner.invoke(app, [*base, *args])
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout)

    alone, common, slow_alone = (
        ate("--est", str(fast)),
        ate("--est", str(fast), "--common", str(slow)),
        ate("--est", str(slow)),
    )
    assert alone["num_pairs"] == 30 and common["num_pairs"] == slow_alone["num_pairs"] < 10
    # at the common stamps the 100 Hz run has exactly the 25 Hz one's poses
    assert np.isclose(common["ate_trans_rmse_m"], slow_alone["ate_trans_rmse_m"])
    # the path over the span of those stamps, at all the GT's stamps: the same for both runs
    assert common["path_length_m"] == slow_alone["path_length_m"] < alone["path_length_m"]
    # against a TUM GT file (the sequence's GT at 100 Hz): the estimate's poses at those stamps
    with Sequence.open("m3ed/s1", sim_root) as seq:
        gt = seq.pose_gt
        t_us = np.arange(gt.t_us[0], gt.t_us[-1], 10_000)
        gt_tum = write_tum(tmp_path / "gt.tum", Trajectory(t_us / 1e6, gt.interpolate(t_us)))
    by_file = runner.invoke(
        app, ["eval", "--json", "--est", str(fast), "--gt", str(gt_tum), "--common", str(slow)]
    )
    assert by_file.exit_code == 0, by_file.output
    by_file = json.loads(by_file.stdout)
    slow_by_file = runner.invoke(app, ["eval", "--json", "--est", str(slow), "--gt", str(gt_tum)])
    slow_by_file = json.loads(slow_by_file.stdout)
    assert by_file["num_pairs"] == slow_by_file["num_pairs"] == len(rows[::4])
    assert np.isclose(by_file["ate_trans_rmse_m"], slow_by_file["ate_trans_rmse_m"])
    assert by_file["common"] == str(slow) and "common" not in slow_by_file
    # the other way round: the same stamps
    swapped = ate("--est", str(slow), "--common", str(fast))
    assert swapped["num_pairs"] == common["num_pairs"]
    assert np.isclose(swapped["ate_trans_rmse_m"], common["ate_trans_rmse_m"])
    far = tmp_path / "far.tum"
    far.write_text("0.105 0 0 0 0 0 0 1\n0.205 1 0 0 0 0 0 1\n")  # between the GT stamps
    seq = ["-s", "m3ed/s1", "--data-root", str(sim_root), "--max-diff", "0.001"]
    bad = runner.invoke(app, ["eval", "--est", str(fast), *seq, "--common", str(far)])
    assert bad.exit_code == 2 and f"{far}: no estimate within" in bad.stderr
    first, second = tmp_path / "first.tum", tmp_path / "second.tum"
    np.savetxt(first, rows[:12], fmt="%.9f")
    np.savetxt(second, rows[15:], fmt="%.9f")
    for ref in (seq, ["--gt", str(gt_tum)]):  # no stamp in common
        bad = runner.invoke(app, ["eval", "--est", str(first), *ref, "--common", str(second)])
        assert bad.exit_code == 2 and str(second) in bad.stderr and "Traceback" not in bad.output
    gap, middle = tmp_path / "gap.tum", tmp_path / "middle.tum"
    np.savetxt(gap, np.concatenate([rows[:5], rows[20:]]), fmt="%.9f")
    np.savetxt(middle, rows[8:15], fmt="%.9f")
    bad = runner.invoke(app, ["eval", "--est", str(gap), *seq, "--common", str(middle)])
    assert bad.exit_code == 2 and "where both" in bad.stderr


def _run_folder(root, name, sequence, est_path=None):
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"sequence": sequence, "realtime_factor": 1.5}))
    if est_path is not None:
        (folder / "trajectory.tum").write_bytes(est_path.read_bytes())
    return folder


def test_eval_batch_reports_failures_and_resumes(sim_root, tmp_path):
    runs = [
        _run_folder(
            tmp_path, "a", "m3ed/s1", _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e1.tum")
        ),
        _run_folder(
            tmp_path, "b", "m3ed/s2", _noisy_estimate(sim_root, "s2", 0.02, tmp_path / "e2.tum")
        ),
        _run_folder(tmp_path, "c", "m3ed/s2"),  # broken: no trajectory
    ]
    out = tmp_path / "batch"
    result = runner.invoke(
        app,
        [
            "eval-batch",
            *[arg for r in runs for arg in ("--run", str(r))],
            "--data-root",
            str(sim_root),
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    status = [r["status"] for r in summary["results"]]
    assert status == ["ok", "ok", "failed"]
    assert "trajectory.tum: file not found" in summary["results"][2]["error"]
    assert summary["summary"]["num_ok"] == 2 and summary["summary"]["num_failed"] == 1
    mean = np.mean([r["ate_trans_rmse_m"] for r in summary["results"][:2]])
    assert summary["summary"]["mean_ate_trans_rmse_m"] == pytest.approx(mean)
    assert summary["results"][0]["realtime_factor"] == 1.5
    assert (out / "summary.md").read_text().count("| ok |") == 2
    # resume: finished runs are not evaluated again
    report_a = Path(summary["results"][0]["report"])
    stamp = report_a.stat().st_mtime_ns
    again_cli = runner.invoke(
        app,
        [
            "eval-batch",
            *[a for r in runs for a in ("--run", str(r))],
            "--data-root",
            str(sim_root),
            "--out",
            str(out),
            "--resume",
            "--json",
        ],
    )
    again = json.loads(again_cli.stdout)
    assert report_a.stat().st_mtime_ns == stamp
    assert [r["status"] for r in again["results"]] == status


def test_eval_batch_all_failed_exits_1(tmp_path):
    run = _run_folder(tmp_path, "x", "m3ed/missing")
    result = runner.invoke(app, ["eval-batch", "--run", str(run), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1


def test_resume_follows_the_run_not_its_position(sim_root, tmp_path):
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e.tum")
    good = _run_folder(tmp_path / "x", "a", "m3ed/s1", est)
    bad = _run_folder(tmp_path / "y", "a", "m3ed/nope", est)  # same folder name, no such sequence
    out = tmp_path / "batch"
    first = evaluate_batch([good, bad], out, sim_root, workers=1)
    assert [r["status"] for r in first["results"]] == ["ok", "failed"]
    swapped = evaluate_batch([bad, good], out, sim_root, workers=1, resume=True)
    assert [r["status"] for r in swapped["results"]] == ["failed", "ok"]
    assert swapped["results"][1]["run"] == str(good.resolve())
    # other options: the saved result does not apply
    other = evaluate_batch(
        [good], out, sim_root, workers=1, resume=True, options={"align_mode": AlignMode.none}
    )
    assert other["results"][0]["ate_trans_rmse_m"] > 4.0


def test_a_dying_worker_fails_only_its_run(sim_root, tmp_path, monkeypatch):
    import os

    import evvo.tools.evaluate.evaluate as ev

    real = ev.evaluate_run

    def crash_on_b(run_dir, *args):
        if Path(run_dir).name == "b":
            os._exit(3)
        return real(run_dir, *args)

    monkeypatch.setattr(ev, "evaluate_run", crash_on_b)
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e.tum")
    runs = [_run_folder(tmp_path, "a", "m3ed/s1", est), _run_folder(tmp_path, "b", "m3ed/s1", est)]
    from evvo.tools.distributed.executors import ExecutorConfig

    # "fork": the monkeypatched closure reaches the workers only by forking
    executor = ExecutorConfig(workers=2, start_method="fork")
    summary = ev.evaluate_batch(runs, tmp_path / "out", sim_root, executor=executor)
    statuses = {Path(r["run"]).name: r["status"] for r in summary["results"]}
    assert statuses["b"] == "failed"
    assert [r["sequence"] for r in summary["results"]] == ["m3ed/s1", "m3ed/s1"]
    assert (tmp_path / "out" / "summary.json").exists()


def test_relative_paths_in_run_json_resolve_against_the_run_folder(sim_root, tmp_path):
    import shutil

    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e.tum")
    data = tmp_path / "data"
    shutil.copytree(sim_root / "s1", data / "s1")
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    (run / "trajectory.tum").write_bytes(est.read_bytes())
    (run / "run.json").write_text(json.dumps({"sequence": "m3ed/s1", "data_root": "../../data"}))
    summary = evaluate_batch([run], tmp_path / "out", None, workers=1)
    assert summary["results"][0]["status"] == "ok", summary["results"][0]["error"]


def test_eval_batch_option_errors(tmp_path):
    cases = [
        (["--run", str(tmp_path), "--address", "auto"], "only used with --backend ray"),
        (["--run", str(tmp_path), "--backend", "spark"], "choose local or ray"),
        ([], "at least one --run DIR or --sequence"),
        (["--sequence", "m3ed/x", "--tracks", "fast"], "config key 'tracker.mode'"),
        (["--run", str(tmp_path), "--max-diff", "nan"], "--max-diff nan"),
    ]
    for args, message in cases:
        result = runner.invoke(app, ["eval-batch", *args, "--out", str(tmp_path / "o")])
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr


def test_max_diff_zero_and_rpe_in_seconds(sim_root, tmp_path):
    est = _noisy_estimate(sim_root, "s1", 0.0, tmp_path / "e.tum")
    result = runner.invoke(
        app,
        [
            "eval",
            "--est",
            str(est),
            "--gt",
            str(est),
            "--max-diff",
            "0",
            "--rpe-delta",
            "0.1",
            "--rpe-unit",
            "s",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["ate_trans_rmse_m"] == pytest.approx(0.0, abs=1e-6)
    assert report["rpe_num_pairs"] == 2  # 0.29 s of poses at 100 Hz, pairs 0.1 s apart
    bad = runner.invoke(
        app,
        ["eval", "--est", str(est), "--gt", str(est), "--rpe-unit", "frames", "--rpe-delta", "1.5"],
    )
    assert bad.exit_code == 2 and "integer" in bad.stderr


def test_unwritable_output(sim_root, tmp_path):
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e.tum")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = runner.invoke(
        app, ["eval", "--est", str(est), "--gt", str(est), "--out", str(blocker)]
    )
    assert result.exit_code == 2 and "cannot write the report" in result.stderr


def test_eval_batch_runs_the_pipeline(sim_root, tmp_path):
    """--sequence: run then evaluate each; a broken one is reported, resume skips finished."""
    broken = tmp_path / "broken" / "broken_data.h5"
    broken.parent.mkdir()
    broken.write_bytes(b"not hdf5")
    args = ["eval-batch", "-s", "m3ed/s1", "-s", "m3ed/s2", "-s", str(broken)]
    args += ["--data-root", str(sim_root), "--tracks", "gt", "--disparity", "gt"]
    args += ["--out", str(tmp_path / "b")]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    status = [r["status"] for r in summary["results"]]
    assert status == ["ok", "ok", "failed"], summary
    assert "broken_data.h5" in summary["results"][2]["error"]
    for r in summary["results"][:2]:
        assert r["ate_trans_rmse_m"] < 0.02 and r["realtime_factor"] > 0
    # what each finished run wrote, and when: a run folder per sequence (its name is a hash of
    # the sequence and the config, so a second run would write into the same folder)
    written = {
        path: path.stat().st_mtime_ns
        for name in ("s1", "s2")
        for path in (tmp_path / "b").glob(f"{name}-*/run/*")
        if path.name in ("run.json", "trajectory.tum")
    }
    assert len(written) == 4
    again = runner.invoke(app, [*args, "--json", "--resume"])
    assert json.loads(again.stdout)["results"][:2] == summary["results"][:2]
    # resumed: the finished runs were not run again (their files untouched)
    assert {path: path.stat().st_mtime_ns for path in written} == written


def _helix(t_s):
    """(N, 4, 4) poses of a helix (0.2 m radius, 2 rad/s, 0.3 m/s along z), turning at a
    constant rate: not on a line (se3 needs that), 0.2 mm off its 40 ms chords at most."""
    from scipy.spatial.transform import Rotation

    t_s = np.asarray(t_s, np.float64)
    T = np.tile(np.eye(4), (len(t_s), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(t_s, [0.1, -0.2, 0.3])).as_matrix()
    T[:, :3, 3] = np.column_stack([0.2 * np.cos(2 * t_s), 0.2 * np.sin(2 * t_s), 0.3 * t_s])
    return T


def _off_grid_sequence(make_sequence):
    """2 s of ``make_sequence`` (frames at 1234 us + 40 ms k, 25 Hz) with a 10 Hz GT of the
    helix at 500 us + 100 ms k, off the frame grid as M3ED's; world: the camera at its first
    stamp."""
    from evvo.sequence.calib import invert_se3
    from evvo.sequence.writer import write_pose_gt

    data = make_sequence(duration_us=2_000_000)
    t_us = np.arange(0, 2_000_000, 100_000, dtype=np.int64) + 500
    T = _helix(t_us / 1e6)
    write_pose_gt(data.parent / f"{data.parent.name}_pose_gt.h5", t_us, invert_se3(T[0]) @ T)
    return data


def _frame_rate_estimate(seq_path, path, first_frame=0, first_s=None, t_us=None):
    """A 25 Hz estimate of the helix at the sequence's frame stamps (from ``first_frame``; or
    at ``t_us``), in the frame of the camera at its first stamp, as `evvo run` writes it
    (cli-contract.md); ``first_s``: one more pose before, at that stamp."""
    from evvo.sequence.calib import invert_se3

    if t_us is None:
        with Sequence.open(str(seq_path)) as seq:
            t_us = seq.frames("ovc/left").ts_us[first_frame:]
    if first_s is not None:
        t_us = np.concatenate([[round(first_s * 1e6)], t_us])
    T = _helix(t_us / 1e6)
    return write_tum(path, Trajectory(t_us / 1e6, invert_se3(T[0]) @ T))


def test_a_25hz_estimate_against_10hz_gt_off_the_frame_grid(make_sequence, tmp_path):
    """M3ED's GT (10 Hz, lidar) is not on the 25 Hz frame grid: a `klt` run has no pose within
    --max-diff of any GT stamp. It is interpolated across its 40 ms gaps (--max-gap, 0.08 s)."""
    data = _off_grid_sequence(make_sequence)
    est = _frame_rate_estimate(data, tmp_path / "est.tum")

    def ev(*args):
        return runner.invoke(app, ["eval", "--est", str(est), "-s", str(data), "--json", *args])

    result = ev()
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["num_pairs"] == 19  # GT 0.1005 .. 1.9005 s (0.0005 s is before the first pose)
    # the interpolation's error only: rotations slerp-exact, positions 0.2 mm off at most
    # (se3 fits the positions: their error tilts the rotation by a hundredth of a degree)
    assert report["ate_trans_rmse_m"] < 2e-4 and report["ate_rot_rmse_deg"] < 0.05
    assert report["rpe_trans_rmse_m"] < 3e-4
    off = ev("--max-gap", "0")  # the rule before --max-gap
    assert off.exit_code == 2 and "no estimate within 0.01 s of any GT stamp" in off.stderr
    short = ev("--max-gap", "0.03")  # 40 ms between the poses: too far apart
    assert short.exit_code == 2 and "nor two poses at most 0.03 s apart" in short.stderr
    bad = ev("--max-gap", "-1")
    assert bad.exit_code == 2 and "--max-gap -1" in bad.stderr
    # one frame missing: an 80 ms gap is still bridged, a 120 ms one is not
    rows = np.loadtxt(est)
    holes = tmp_path / "holes.tum"
    np.savetxt(holes, np.delete(rows, [10, 30, 31], axis=0), fmt="%.9f")
    with_holes = runner.invoke(app, ["eval", "--est", str(holes), "-s", str(data), "--json"])
    assert with_holes.exit_code == 0, with_holes.output
    # GT 1.2005 s lies between the poses at 1.161234 and 1.281234 s (120 ms apart)
    assert json.loads(with_holes.stdout)["num_pairs"] == 18
    # eval-batch has the same default: the run is evaluated
    run = tmp_path / "run"
    run.mkdir()
    (run / "trajectory.tum").write_bytes(est.read_bytes())
    (run / "run.json").write_text(json.dumps({"sequence": str(data), "status": "ok"}))
    summary = evaluate_batch([run], tmp_path / "batch", workers=1)
    assert summary["results"][0]["status"] == "ok", summary["results"][0]["error"]
    assert summary["results"][0]["ate_trans_rmse_m"] == report["ate_trans_rmse_m"]


def test_the_gap_rule_leaves_gt_on_the_estimates_stamps_as_before():
    """Where every GT stamp is an estimate stamp (a 100 Hz run, 10 or 100 Hz GT), or every
    estimate stamp a GT stamp (100 Hz GT, a 25 Hz run: compared at the run's own stamps), the
    estimate at the GT stamps is what it was without --max-gap, to the bit."""
    from evvo.tools.evaluate.evaluate import estimate_at

    rng = np.random.default_rng(5)

    def walk(t_s):
        T = np.tile(np.eye(4), (len(t_s), 1, 1))
        T[:, :3, 3] = np.cumsum(rng.normal(0, 0.01, (len(t_s), 3)), axis=0)
        return Trajectory(t_s, T)

    t100 = np.round(np.arange(0, 2.0, 0.01), 6)
    cases = [
        (walk(t100), t100[::10]),  # 100 Hz estimate, 10 Hz GT on its stamps
        (walk(t100), t100),  # the same stamps
        (walk(t100[::4]), t100),  # 25 Hz estimate, 100 Hz GT
        (walk(np.delete(t100[::4], [7, 20])), t100),  # ... with two frames missing
    ]
    for est, gt_t in cases:
        old = estimate_at(est, gt_t, 0.01, max_gap_s=0.0)
        new = estimate_at(est, gt_t, 0.01, max_gap_s=0.08)
        assert np.array_equal(old.t_s, new.t_s)
        assert np.array_equal(old.T_world_cam, new.T_world_cam)
    # 10 Hz GT half off a 25 Hz estimate's grid (the simulator's default rates): the stamps on
    # it are as before, the ones between two frames are added
    est = walk(t100[::4])
    old = estimate_at(est, t100[::10], 0.01, max_gap_s=0.0)
    new = estimate_at(est, t100[::10], 0.01, max_gap_s=0.08)
    assert len(old) == 10 and len(new) == 20
    on = np.isin(new.t_s, old.t_s)
    assert np.array_equal(new.T_world_cam[on], old.T_world_cam)


def test_align_none_compares_in_the_estimates_frame(make_sequence, tmp_path):
    """trajectory.tum's frame is the camera at the first processed time, the GT's the camera at
    the first GT stamp: with --t0 > 0 they differ, and --align none re-bases the GT at the
    estimate's first stamp (interpolated). The aligned modes do not depend on it."""
    data = _off_grid_sequence(make_sequence)
    # 100 Hz from 0.5205 s, on the GT stamps (500 us + 100 ms k), the first one between two
    late_us = np.arange(520_500, 2_000_000, 10_000)
    late = _frame_rate_estimate(data, tmp_path / "late.tum", t_us=late_us)

    def ev(est, align):
        result = runner.invoke(
            app, ["eval", "--est", str(est), "-s", str(data), "--align", align, "--json"]
        )
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout)

    none = ev(late, "none")
    # before: the GT in its own frame, the camera there 0.52 s into the helix (0.3 m, 12 deg
    # from the GT's origin); now the GT interpolated at that stamp (1 mm off its 100 ms chord
    # at most) is the origin
    assert none["num_pairs"] == 14
    assert none["ate_trans_rmse_m"] < 2e-3 and none["ate_rot_rmse_deg"] < 1e-3
    for align in ("origin", "se3"):
        assert ev(late, align)["ate_trans_rmse_m"] < 2e-3
    # noise: the aligned modes' figures are those of the GT in its own frame
    from evvo.tools.evaluate.evaluate import estimate_at, reference_from_sequence
    from evvo.tools.evaluate.metrics import evaluate
    from evvo.tools.evaluate.trajectory import read_tum

    rows = np.loadtxt(late)
    rows[:, 1:4] += np.random.default_rng(1).normal(0, 0.01, (len(rows), 3))
    noisy = tmp_path / "noisy.tum"
    np.savetxt(noisy, rows, fmt="%.9f")
    est = read_tum(noisy)
    own = reference_from_sequence(str(data), None, est)
    based = reference_from_sequence(str(data), None, est, in_estimate_frame=True)
    assert not np.allclose(own.T_world_cam, based.T_world_cam, atol=0.1)
    est_at = estimate_at(est, own.t_s, 0.01, 0.08)
    for align in (AlignMode.origin, AlignMode.se3, AlignMode.sim3):
        a = evaluate(own, est_at, align).to_dict()
        b = evaluate(based, est_at, align).to_dict()
        for key in ("ate_trans_rmse_m", "ate_rot_rmse_deg", "rpe_trans_rmse_m", "drift_pct"):
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), (align, key)
        assert ev(noisy, align.value)["ate_trans_rmse_m"] == a["ate_trans_rmse_m"]
    # an estimate whose first stamp is before the GT's first: no GT pose to re-base at
    early = _frame_rate_estimate(data, tmp_path / "early.tum", first_s=0.0)
    bad = runner.invoke(app, ["eval", "--est", str(early), "-s", str(data), "--align", "none"])
    assert bad.exit_code == 2 and "outside the GT range" in bad.stderr
    assert ev(early, "se3")["num_pairs"] == 20  # GT 0.0005 s too, between 0 and 1.234 ms


def test_eval_batch_a_failed_or_interrupted_run_is_no_success(sim_root, tmp_path):
    """run.json's status: a run that failed or was interrupted is reported failed with its
    error; its partial trajectory's ATE is shown but not averaged into the summary."""
    est = _noisy_estimate(sim_root, "s1", 0.01, tmp_path / "e.tum")
    good = _run_folder(tmp_path, "good", "m3ed/s1", est)
    runs = [good]
    for status, error in (("interrupted", "interrupted (Ctrl-C)"), ("failed", "gtsam: boom")):
        run = _run_folder(tmp_path, status, "m3ed/s1", _noisy_estimate(sim_root, "s1", 0.05, est))
        (run / "run.json").write_text(
            json.dumps({"sequence": "m3ed/s1", "status": status, "error": error})
        )
        runs.append(run)
    killed = _run_folder(tmp_path, "killed", "m3ed/s1", est)
    (killed / "run.json").write_text(json.dumps({"sequence": "m3ed/s1", "status": "running"}))
    gone = _run_folder(tmp_path, "gone", "m3ed/s1")  # failed before it wrote a pose
    (gone / "run.json").write_text(
        json.dumps({"sequence": "m3ed/s1", "status": "failed", "error": "no frames"})
    )
    runs += [killed, gone]
    out = tmp_path / "batch"
    summary = evaluate_batch(runs, out, sim_root, workers=1)
    results = summary["results"]
    assert [r["status"] for r in results] == ["ok", "failed", "failed", "failed", "failed"]
    assert results[1]["error"] == "run interrupted: interrupted (Ctrl-C)"
    assert results[2]["error"] == "run failed: gtsam: boom"
    assert "run running" in results[3]["error"] and "killed" in results[3]["error"]
    assert results[4]["error"].startswith("run failed: no frames; not evaluated: ")
    assert results[4]["ate_trans_rmse_m"] is None
    assert all(r["ate_trans_rmse_m"] > 0 for r in results[:4])  # the partial ATE is kept
    s = summary["summary"]
    assert s["num_ok"] == 1 and s["num_failed"] == 4
    assert s["mean_ate_trans_rmse_m"] == results[0]["ate_trans_rmse_m"]
    # resume evaluates them again (only successes are saved)
    again = evaluate_batch(runs, out, sim_root, workers=1, resume=True)
    assert [r["status"] for r in again["results"]] == [r["status"] for r in results]
    assert not list(out.glob("interrupted-*/entry.json"))
