import pytest


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    from evvo.tools.simulate.config import build_config
    from evvo.tools.simulate.run import simulate

    root = tmp_path_factory.mktemp("disp")
    cfg = build_config("demo", name="held", seed=320, duration_s=0.4, speed=2.0)
    return simulate(cfg, root).data_path


def test_committed_checkpoint_beats_the_classical_baseline(held_out):
    from evvo.frontend.weights import DEFAULT_DISPARITY
    from evvo.tools.evaluate.disparity import evaluate_disparity

    assert all(p.is_file() for p in DEFAULT_DISPARITY.values())
    learned = evaluate_disparity(str(held_out), None, "learned")
    classical = evaluate_disparity(str(held_out), None, "classical")
    assert learned["num_points"] >= 0.9 * classical["num_points"]  # no silent rejection
    # the acceptance metrics (docs/benchmarks.md, "Disparity")
    assert learned["mae_px"] < classical["mae_px"]
    assert learned["pe4"] < classical["pe4"]
    assert learned["rmse_px"] < classical["rmse_px"]


def test_learned_disparity_in_the_pipeline(held_out, tmp_path):
    import json

    from typer.testing import CliRunner

    from evvo.cli import app

    out = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        [
            "run",
            "-s",
            str(held_out),
            "--tracks",
            "klt",
            "--disparity",
            "learned",
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["disparity"] == "learned" and info["num_landmarks"] > 10
    assert info["timings_s"]["depth"] > 0
