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
    patches = full["patches"]["rows"]
    assert [r["features"] for r in patches] == [16, 64]
    assert all(r["speedup"] > 1 and r["vectorised_ms"] > 0 for r in patches)
