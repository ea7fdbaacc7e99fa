import json

from typer.testing import CliRunner

from evvo.cli import app


def test_bench_quick_reports_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(
        app,
        [
            "bench",
            "--quick",
            "--events",
            "200000",
            "--workdir",
            str(tmp_path),
            "--json",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    full = json.loads(result.stdout)
    assert full == json.loads(out.read_text())
    report = full["data"]
    assert {r["file"] for r in report["read"]} == {"small", "large"}
    assert "h5py" in {r["reader"] for r in report["read"]}
    for r in report["read"]:
        assert r["events"] in (40_000, 200_000)
        assert r["events_per_s"] > 0 and r["peak_rss_mb"] > 0 and r["windows"] > 0
    assert report["decompress_only"]["events"] == 200_000
    assert report["machine"]["cpu_count"] >= 1
    assert report["machine"]["opencv"] and report["machine"]["gtsam"]
    patches = full["patches"]["rows"]
    assert [r["features"] for r in patches] == [16, 64]
    assert all(r["speedup"] > 1 and r["vectorised_ms"] > 0 for r in patches)
    latency = full["latency"]
    assert {(r["preset"], r["features"]) for r in latency["tracker"]} >= {
        ("cpu", 16),
        ("paper", 16),
    }
    assert {(r["preset"], r["tracks"]) for r in latency["disparity"]} >= {
        ("cpu", 16),
        ("paper", 16),
    }
    assert all(r["step_ms"] > 0 for r in latency["tracker"])
    # bfloat16 rows for the cpu preset where this CPU computes it natively (tracker.precision)
    from evvo.frontend.weights import native_bfloat16

    expected = {("cpu", "float32"), ("paper", "float32")}
    expected |= {("cpu", "bfloat16")} if native_bfloat16("cpu") else set()
    for rows in (latency["tracker"], latency["disparity"]):
        assert {(r["preset"], r["precision"]) for r in rows} == expected
    backend = full["backend"]["rows"]
    assert {r["smoother"] for r in backend} == {"incremental", "batch"}
    for r in backend:
        assert r["update_ms"] > 0 and r["window_keyframes"] >= 5 and r["window_landmarks"] > 0
        assert r["position_error_m"] < 0.1  # the smoother solved the synthetic window
    speed = full["speed"]
    assert [r["tracks"] for r in speed["rows"]] == ["gt", "klt"]
    for r in speed["rows"]:
        assert r["realtime_factor"] > 0 and r["peak_rss_mb"] > 0
        assert {"frontend", "depth", "backend"} <= set(r["stage_s_per_s"])
    (memory,) = speed["memory"]
    assert memory["long_s"] > 2 * memory["short_s"] and memory["long_peak_rss_mb"] > 0
    assert (
        "## Backend: smoother update per keyframe"
        in CliRunner().invoke(app, ["bench", "--quick", "--only", "backend"]).stdout
    )


def test_bench_rejects_unknown_section():
    result = CliRunner().invoke(app, ["bench", "--only", "gpu"])
    assert result.exit_code == 2 and "unknown bench section" in result.output
    assert "internal error" not in result.output


def test_tracking_benchmark_reports_every_figure(tmp_path, monkeypatch):
    import evvo.tools.bench.tracking as tb
    from evvo.config import TrackerConfig
    from evvo.frontend.nets.tracker_net import TrackerNet
    from evvo.tools.train.tracker import TrainTrackerConfig, save_checkpoint

    ckpt = tmp_path / "net.pt"
    save_checkpoint(ckpt, TrackerNet.from_preset("cpu"), None, TrainTrackerConfig(), 0, {})
    monkeypatch.setattr(tb, "SPEEDS", (2.0,))
    monkeypatch.setattr(tb, "SEEDS", (200,))
    monkeypatch.setattr(tb, "RIGS", ("aligned", "m3ed"))
    real_build = tb.build_config
    monkeypatch.setattr(
        tb, "build_config", lambda *a, **k: real_build(*a, **{**k, "duration_s": 0.2})
    )
    result = tb.run_tracking_benchmark(
        TrackerConfig(checkpoint=ckpt), tmp_path / "cache", latency_features=(2,), latency_repeats=1
    )
    assert [r["mode"] for r in result["rows"]] == ["klt", "events", "hybrid"] * 2
    assert [r["rig"] for r in result["rows"]] == ["aligned"] * 3 + ["m3ed"] * 3
    assert all(0 <= r["expected_feature_age"] <= 1 for r in result["rows"])
    assert {(r["preset"], r["features"]) for r in result["latency"]} == {("cpu", 2), ("paper", 2)}
    assert all(r["step_ms"] > 0 for r in result["latency"])
    assert "| hybrid |" in tb.format_tracking_report(result)


def _tiny_pipeline_benchmark(tmp_path, modes):
    from evvo.tools.bench.pipeline import run_pipeline_benchmark

    return run_pipeline_benchmark(
        tmp_path / "work",
        seeds=(300,),
        modes=modes,
        preset="tiny",
        duration_s=0.4,
        cache_dir=tmp_path / "cache",
    )


def test_pipeline_benchmark_reports_every_mode(tmp_path):
    from evvo.tools.bench.pipeline import format_pipeline_report

    result = _tiny_pipeline_benchmark(tmp_path, (("gt", "gt"), ("klt", "gt")))
    assert [(r["tracks"], r["disparity"]) for r in result["rows"]] == [("gt", "gt"), ("klt", "gt")]
    for r in result["rows"]:
        assert r["ate_trans_rmse_m"] >= 0 and r["realtime_factor"] > 0
        assert {"frontend", "backend", "total"} <= set(r["timings_s"])
    text = format_pipeline_report(result)
    assert "| klt | gt |" in text and "| 300 | gt | gt |" in text
    assert "held-out `tiny` sequences" in text
    assert (tmp_path / "work" / "s300-tiny" / "klt-gt" / "trajectory.tum").is_file()


def test_pipeline_benchmark_with_near_objects_simulates_them(tmp_path):
    """``near_objects`` reaches the simulation (its own cached sequence and run folder) and
    the report's header."""
    import json

    from evvo.tools.bench.pipeline import format_pipeline_report, run_pipeline_benchmark

    cache = tmp_path / "cache"
    result = run_pipeline_benchmark(
        tmp_path / "work",
        seeds=(300,),
        modes=(("gt", "gt"),),
        preset="tiny",
        duration_s=0.5,
        cache_dir=cache,
        near_objects=1,
    )
    (sim_json,) = cache.glob("vo_heldout_s300-*/vo_heldout_s300/*_simulation.json")
    assert json.loads(sim_json.read_text())["config"]["near_objects"] == 1
    assert (tmp_path / "work" / "s300-tiny-near1" / "gt-gt" / "trajectory.tum").is_file()
    assert result["near_objects"] == 1 and result["rows"][0]["ate_trans_rmse_m"] >= 0
    assert ", near objects: 1)" in format_pipeline_report(result)


def test_pipeline_benchmark_keeps_going_when_a_run_cannot_be_evaluated(tmp_path, monkeypatch):
    """A run whose trajectory cannot be evaluated (one that never moved) gives a row with no
    ATE and its reason; the other modes still run and the report is written."""
    import math

    import evvo.tools.bench.pipeline as bp
    from evvo.tools.evaluate.trajectory import TrajectoryError

    real = bp.evaluate_files

    def evaluate(path, sequence):
        if "klt-gt" in str(path):
            raise TrajectoryError("degenerate trajectory (all positions on a line or a point)")
        return real(path, sequence=sequence)

    monkeypatch.setattr(bp, "evaluate_files", evaluate)
    result = _tiny_pipeline_benchmark(tmp_path, (("klt", "gt"), ("gt", "gt")))
    bad, good = result["rows"]
    assert math.isnan(bad["ate_pct_of_path"]) and "degenerate" in bad["error"]
    assert good["error"] is None and good["ate_trans_rmse_m"] >= 0
    assert "(degenerate trajectory" in bp.format_pipeline_report(result)


def test_disparity_benchmark_reports_every_figure(tmp_path):
    import torch

    import evvo.tools.bench.disparity as bd
    from evvo.config import load_config
    from evvo.frontend.nets.disparity_net import DisparityNet
    from evvo.tools.train.checkpoints import save_checkpoint
    from evvo.tools.train.disparity import FORMAT, TrainDisparityConfig

    torch.manual_seed(0)
    ckpt = tmp_path / "d.pt"
    net = DisparityNet.from_preset("cpu", uncertainty=True)  # untrained: b = 1 px everywhere
    save_checkpoint(ckpt, net, None, TrainDisparityConfig(uncertainty=True), 0, {}, None, FORMAT)
    overrides = ["disparity.max_sigma_px=2.0", "disparity.learned_sigma_scale=1"]
    cfg = load_config(None, [f"disparity.checkpoint={ckpt}", *overrides])
    result = bd.run_disparity_benchmark(
        cfg,
        tmp_path / "cache",
        seeds=(310,),
        duration_s=0.3,
        preset="tiny",
        latency_tracks=(4,),
        latency_repeats=1,
    )
    assert [r["method"] for r in result["rows"]] == ["learned", "classical"]
    assert all(r["num_points"] > 0 for r in result["rows"])
    assert {(r["preset"], r["tracks"]) for r in result["latency"]} == {("cpu", 4), ("paper", 4)}
    text = bd.format_disparity_report(result)
    assert "| learned |" in text and "| classical |" in text and "paper" in text
    # what the pipeline keeps: every point (sigma sqrt(2) and 0.5 px)
    kept = {r["method"]: r for r in bd.summarise(result)}
    assert kept["learned, sigma <= 2 px"]["num_points"] == kept["learned"]["num_points"]
    assert "| learned, sigma <= 2 px |" in text and "| classical, sigma <= 2 px |" in text


def test_pipeline_bench_takes_seeds_and_modes(monkeypatch, tmp_path):
    import evvo.tools.bench.pipeline as tp

    seen = {}

    def fake(work, overrides=(), **chosen):
        seen.update(chosen, overrides=overrides)
        return {"rows": []}

    monkeypatch.setattr(tp, "run_pipeline_benchmark", fake)
    monkeypatch.setattr(tp, "format_pipeline_report", lambda result: "report")
    args = ["bench", "--pipeline", "--workdir", str(tmp_path), "--seed", "305", "--seed", "306"]
    args += ["--mode", "hybrid/learned", "--set", "disparity.learned_sigma_px=2", "--speed", "4"]
    args += ["--preset", "m3ed", "--duration", "2", "--near-objects", "2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert seen == {
        "seeds": (305, 306),
        "modes": (("hybrid", "learned"),),
        "overrides": ("disparity.learned_sigma_px=2",),
        "speed": 4.0,
        "preset": "m3ed",
        "duration_s": 2.0,
        "near_objects": 2,
    }
    bad = CliRunner().invoke(app, ["bench", "--pipeline", "--mode", "hybrid"])
    assert bad.exit_code == 2 and "TRACKS/DISPARITY" in bad.output
