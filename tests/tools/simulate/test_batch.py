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


def test_a_folder_the_batch_did_not_finish_is_simulated_again(tmp_path, monkeypatch):
    """The batch reuses a sequence only when its simulation record and all its files are
    there: a simulation that stopped half-way (here after the data file, before the GT tracks)
    leaves no record, even over an older finished one; a file deleted since is noticed."""
    from evvo.tools.simulate import run
    from evvo.tools.simulate.batch import _finished
    from evvo.tools.simulate.config import build_config

    first = build_config("tiny", name="s", seed=7, duration_s=0.1)
    run.simulate(first, tmp_path)
    assert _finished(first, tmp_path)["reused"] is True

    def fail(*args):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(run._Simulation, "write_tracks", fail)
    with pytest.raises(RuntimeError, match="interrupted"):  # another seed over the same folder
        run.simulate(build_config("tiny", name="s", seed=8, duration_s=0.1), tmp_path)
    assert not (tmp_path / "s" / "s_simulation.json").exists()
    assert _finished(first, tmp_path) is None  # its data file is seed 8's now
    monkeypatch.undo()
    run.simulate(first, tmp_path)
    assert _finished(first, tmp_path)["reused"] is True
    (tmp_path / "s" / "s_tracks_gt.h5").unlink()
    assert _finished(first, tmp_path) is None
