"""Data-parallel training: 2 CPU processes (gloo) on tiny configs."""

import json

import numpy as np
from typer.testing import CliRunner

from evvo.cli import app
from evvo.tools.distributed.ddp import DistContext

runner = CliRunner()


def test_shards_cover_every_sequence_once_per_round():
    shards = [DistContext(rank=r, world_size=2).shard([0, 1, 2]) for r in (0, 1)]
    assert shards == [[0, 2], [1, 0]]  # padded to equal length, as DistributedSampler does
    assert DistContext().shard([0, 1, 2]) == [0, 1, 2]


def test_disparity_ddp_lowers_the_loss_and_keeps_ranks_in_sync(tmp_path):
    cfg = tmp_path / "train.yaml"
    cfg.write_text(
        "data:\n  preset: tiny\n  duration_s: 0.5\n  seeds: [3, 4, 6]\n  speeds: [2.0]\n"
        f"  cache_dir: {tmp_path / 'cache'}\n"
        "iterations: 40\nbatch_frames: 2\nlog_every: 1\ncheckpoint_every: 20\n"
    )
    out = tmp_path / "run"
    args = ["train", "disparity", "--config", str(cfg), "--out", str(out), "--ddp", "2", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    ddp = summary["ddp"]
    assert ddp["world_size"] == 2 and ddp["backend"] == "gloo"
    assert len(ddp["weights_sha1"]) == 2 and ddp["ranks_in_sync"]
    losses = [float(line.split(",")[1]) for line in (out / "metrics.csv").read_text().split()[1:]]
    assert len(losses) == 40  # rank 0 alone writes the log
    # a clear drop: x0.52 on one of the project's machines, under x0.5 on another (the same
    # seeds; the CPUs' floating-point paths differ)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    assert summary["validation"]["num_points"] > 0
    assert (out / "disparity.pt").is_file() and (out / "last.pt").is_file()


def test_tracker_ddp_steps_in_sync_and_resumes(tmp_path):
    cfg = {
        "data": {"seeds": [2, 0], "speeds": [2.0], "duration_s": 0.6, "cache_dir": str(tmp_path)},
        "iterations": 2,
        "unroll_schedule": [[0, 2]],
        "checkpoint_every": 1,
        "log_every": 1,
        "batch_tracks": 8,
    }
    path = tmp_path / "train.yaml"
    path.write_text(json.dumps(cfg))
    out = tmp_path / "run"
    base = ["train", "tracker", "--config", str(path), "--out", str(out), "--ddp", "2", "--json"]
    first = runner.invoke(app, base)
    assert first.exit_code == 0, first.output
    summary = json.loads(first.stdout)
    assert summary["ddp"]["ranks_in_sync"], summary["ddp"]
    # the same resume logic: continue from rank 0's checkpoint for one more iteration
    path.write_text(json.dumps({**cfg, "iterations": 3}))
    again = runner.invoke(app, [*base, "--resume", str(out / "last.pt")])
    assert again.exit_code == 0, again.output
    resumed = json.loads(again.stdout)
    assert resumed["iterations"] == 3 and resumed["ddp"]["ranks_in_sync"]
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]


def test_under_torchrun(tmp_path):
    """torchrun starts the ranks; the command joins its group from the environment."""
    import subprocess
    import sys

    cfg = tmp_path / "train.yaml"
    cfg.write_text(
        "data:\n  preset: tiny\n  duration_s: 0.4\n  seeds: [3, 4, 6]\n  speeds: [2.0]\n"
        f"  cache_dir: {tmp_path / 'cache'}\n"
        "iterations: 3\nbatch_frames: 2\nlog_every: 1\nthreads: 1\n"
    )
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += ["-m", "evvo.cli", "train", "disparity", "-c", str(cfg), "--out", str(out), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ddp"]["world_size"] == 2 and summary["ddp"]["ranks_in_sync"]
    assert json.loads(done.stdout) == summary  # printed once, by rank 0


def test_cuda_without_a_gpu_is_a_clear_error(tmp_path):
    import torch

    if torch.cuda.is_available():
        return  # the error only exists without a GPU
    path = tmp_path / "train.yaml"
    path.write_text("iterations: 1\ndevice: cuda\n")
    result = runner.invoke(app, ["train", "disparity", "-c", str(path), "--out", str(tmp_path)])
    assert result.exit_code == 2 and "no CUDA GPU" in result.stderr


def _rank1_fails():
    from evvo.tools.distributed.ddp import joined

    with joined() as ctx:
        if ctx.rank == 1:
            raise ValueError("rank 1 has no data")
        ctx.mean(1.0)  # rank 0 waits here for rank 1, which never comes


def test_a_failing_rank_stops_the_group_with_its_error():
    import time

    import pytest

    from evvo.errors import DistributedError
    from evvo.tools.distributed.ddp import launch

    start = time.perf_counter()
    with pytest.raises(DistributedError, match="rank 1 has no data"):
        launch(_rank1_fails, 2)
    assert time.perf_counter() - start < 120  # no hang until the collective timeout


def test_bad_ddp_values(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("iterations: 1\n")
    result = runner.invoke(app, ["train", "tracker", "-c", str(path), "--ddp", "0"])
    assert result.exit_code == 2 and "--ddp 0" in result.stderr
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    args = ["train", "tracker", "-c", str(path), "--ddp", "2", "--resume", str(bad)]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not a readable checkpoint" in result.stderr
