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
    again = runner.invoke(app, [*args, "--json", "--resume"])
    assert json.loads(again.stdout)["results"][:2] == summary["results"][:2]
    entries = sorted((tmp_path / "b").glob("s1-*/run/run.json"))
    assert len(entries) == 1  # resumed: no second run folder for the same config
