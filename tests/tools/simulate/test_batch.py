"""evvo simulate-batch: distinct seeds in parallel, failures reported, finished ones reused."""

import json

import pytest
from typer.testing import CliRunner

from evvo.cli import app

runner = CliRunner()
ARGS = ["simulate-batch", "--preset", "tiny", "--duration", "0.2", "--count", "3", "--seed", "7"]


def test_simulate_batch_local_reports_failures_and_reuses(tmp_path):
    out = tmp_path / "sim"
    out.mkdir()
    (out / "tiny_s8").write_text("a file where the sequence folder goes")  # seed 8 must fail
    result = runner.invoke(app, [*ARGS, "--out", str(out), "--workers", "2", "--json"])
    assert result.exit_code == 1, result.output
    summary = json.loads(result.stdout)
    assert [r["name"] for r in summary["results"]] == ["tiny_s7", "tiny_s8", "tiny_s9"]
    assert [r["status"] for r in summary["results"]] == ["ok", "failed", "ok"]
    assert summary["results"][1]["error"]
    assert summary["results"][0]["num_events"] != summary["results"][2]["num_events"]
    assert (out / "tiny_s7" / "tiny_s7_data.h5").is_file()
    assert json.loads((out / "simulate_batch.json").read_text()) == summary
    (out / "tiny_s8").unlink()
    again = json.loads(runner.invoke(app, [*ARGS, "--out", str(out), "--json"]).stdout)
    assert [r["status"] for r in again["results"]] == ["ok"] * 3
    assert again["num_reused"] == 2 and not again["results"][1].get("reused")


def test_simulate_batch_on_ray(tmp_path):
    ray = pytest.importorskip("ray")
    try:
        result = runner.invoke(
            app, [*ARGS, "--out", str(tmp_path), "--backend", "ray", "--workers", "2", "--json"]
        )
    finally:
        ray.shutdown()
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["backend"] == "ray" and summary["num_ok"] == 3
    for r in summary["results"]:
        assert (tmp_path / r["name"] / f"{r['name']}_tracks_gt.h5").is_file()


def test_simulate_batch_bad_count(tmp_path):
    result = runner.invoke(app, [*ARGS[:-4], "--count", "0", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--count 0" in result.stderr
