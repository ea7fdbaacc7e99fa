"""eval-batch as Ray tasks on a local 2-CPU instance; the executors' failure handling."""

import json
import sys

import pytest
from typer.testing import CliRunner

from evvo.cli import app
from evvo.errors import ConfigError
from evvo.tools.distributed.executors import ExecutorConfig, Job, JobFailure, run_jobs

runner = CliRunner()


def _square(x):
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x * x


def _square_or_die(x):
    if x == 0:
        import os

        os._exit(3)  # the worker process dies: the pool breaks for every running job
    return x * x


def test_a_dying_local_worker_fails_only_its_job():
    jobs = {k: Job(_square_or_die, (x,)) for k, x in (("a", 2), ("b", 0), ("c", 3), ("d", 4))}
    out = run_jobs(jobs, ExecutorConfig(workers=2))
    assert [out[k] for k in "acd"] == [4, 9, 16]
    assert isinstance(out["b"], JobFailure) and "process died" in out["b"].error


def _torch_threads(_):
    import torch

    return torch.get_num_threads()


def test_local_workers_share_the_cores():
    import os

    out = run_jobs({k: Job(_torch_threads, (k,)) for k in "ab"}, ExecutorConfig(workers=2))
    assert set(out.values()) == {max(1, (os.cpu_count() or 1) // 2)}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("raysim")
    for name, seed in (("r1", 11), ("r2", 12)):
        simulate(build_config("tiny", name=name, seed=seed, duration_s=0.3, pose_rate_hz=100), root)
    broken = root / "broken" / "broken_data.h5"
    broken.parent.mkdir()
    broken.write_bytes(b"not hdf5")
    return root


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    yield ray
    ray.shutdown()


def test_local_jobs_keep_order_and_report_failures():
    jobs = {"a": Job(_square, (3,)), "b": Job(_square, (-1,)), "c": Job(_square, (4,))}
    out = run_jobs(jobs, ExecutorConfig(workers=2))
    assert list(out) == ["a", "b", "c"]
    assert out["a"] == 9 and out["c"] == 16
    assert isinstance(out["b"], JobFailure) and "negative: -1" in out["b"].error


def test_executor_options_are_checked():
    with pytest.raises(ConfigError, match="choose local or ray"):
        ExecutorConfig(backend="spark")
    with pytest.raises(ConfigError, match="only used with --backend ray"):
        ExecutorConfig(address="auto")


def test_ray_missing_gives_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    result = runner.invoke(
        app, ["eval-batch", "-s", "m3ed/x", "--backend", "ray", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2
    assert "pip install 'evvo[ray]'" in result.stderr


def test_eval_batch_on_ray(local_ray, tiny_root, tmp_path):
    """3 sequences, one broken: 2 results and 1 reported failure; resume skips finished."""
    args = ["eval-batch", "-s", "m3ed/r1", "-s", "m3ed/broken", "-s", "m3ed/r2"]
    args += ["--data-root", str(tiny_root), "--tracks", "gt", "--disparity", "gt"]
    args += ["--backend", "ray", "--workers", "2", "--out", str(tmp_path / "b"), "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert [r["status"] for r in summary["results"]] == ["ok", "failed", "ok"], summary
    assert "broken" in summary["results"][1]["error"]
    assert summary["summary"]["num_ok"] == 2 and summary["summary"]["num_failed"] == 1
    for r in (summary["results"][0], summary["results"][2]):
        assert r["ate_trans_rmse_m"] < 0.02
    # the tasks ran in Ray workers, not in this process
    assert local_ray.is_initialized()
    runs = sorted((tmp_path / "b").glob("r*-*/run/run.json"))
    assert len(runs) == 2
    stamps = [p.stat().st_mtime_ns for p in runs]
    again = runner.invoke(app, [*args, "--resume"])
    assert again.exit_code == 0, again.output
    resumed = json.loads(again.stdout)
    assert resumed["results"][0] == summary["results"][0]
    assert resumed["results"][2] == summary["results"][2]
    assert [p.stat().st_mtime_ns for p in runs] == stamps  # finished runs not run again
    assert resumed["results"][1]["status"] == "failed"


def test_ray_task_failure_is_reported(local_ray):
    jobs = {"ok": Job(_square, (2,)), "bad": Job(_square, (-2,))}
    out = run_jobs(jobs, ExecutorConfig(backend="ray", workers=2))
    assert out["ok"] == 4
    assert isinstance(out["bad"], JobFailure) and "negative: -2" in out["bad"].error
