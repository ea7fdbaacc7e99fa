"""``evvo bench``: every performance figure in one run (or the sections asked for).

Sections (all by default): ``data`` (LZF event windows, M events/s, memory), ``patches``
(SBT-Max against the per-event loop), ``latency`` (tracker step and disparity forward for
16/64/256 features, ``cpu`` and ``paper`` presets; on the GPU too when one is available),
``backend`` (smoother update per keyframe by window size), ``speed`` (``evvo run`` real-time
factor, per-stage time and peak memory per tracking mode; peak memory of a 4x longer run).
The accuracy benchmarks (``--tracking``, ``--disparity``, ``--pipeline``) are separate: they
evaluate on held-out sequences and take longer.
"""

from __future__ import annotations

from pathlib import Path

import torch

from evvo.errors import ConfigError

SECTIONS = ("data", "patches", "latency", "backend", "speed")


def run_bench(
    sections: tuple[str, ...] = SECTIONS,
    quick: bool = False,
    num_events: int | None = None,
    workdir: Path | None = None,
    progress: bool = False,
) -> tuple[dict, str]:
    """Run ``sections``; returns the figures (JSON-able, with the machine info) and the
    markdown report."""
    from evvo.tools.bench.data_io import default_workdir, machine_info

    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ConfigError(
            f"--only: unknown bench section(s) {sorted(unknown)}; choose from {SECTIONS}"
        )
    work = Path(workdir) if workdir is not None else default_workdir()
    result: dict = {"machine": machine_info(), "quick": quick}
    texts = []
    for name in SECTIONS:
        if name in sections:
            figures, text = _SECTION_RUNNERS[name](quick, num_events, work, progress)
            result[name] = figures
            texts.append(f"## {_TITLES[name]}\n\n{text}")
    return result, "\n\n".join(texts)


def _data(quick, num_events, work, progress):
    from evvo.tools.bench.data_io import BenchSettings, format_report, run_data_benchmark

    settings = BenchSettings.quick() if quick else BenchSettings()
    if num_events is not None:
        settings = settings.with_events(num_events)
    figures = run_data_benchmark(settings, work, progress=progress)
    return figures, format_report(figures)


def _patches(quick, num_events, work, progress):
    from evvo.tools.bench.patches import format_patch_report, run_patch_benchmark

    if quick:
        figures = run_patch_benchmark((16, 64), num_events=30_000, loop_events=3_000, repeats=2)
    else:
        figures = run_patch_benchmark()
    return figures, format_patch_report(figures)


def _latency(quick, num_events, work, progress):
    from evvo.tools.bench.disparity import format_latency, latency
    from evvo.tools.bench.tracking import format_step_latency, step_latency

    sizes, repeats = ((16,), 1) if quick else ((16, 64, 256), 5)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    tracker = [r for d in devices for r in step_latency(sizes, repeats=repeats, device=d)]
    disparity = [r for d in devices for r in latency(sizes, repeats=repeats, device=d)]
    text = (
        "Tracker step (template encoded once; CPU: torch with 2 threads):\n\n"
        + format_step_latency(tracker)
        + "\n\nDisparity forward:\n\n"
        + format_latency(disparity)
    )
    return {"tracker": tracker, "disparity": disparity, "devices": devices}, text


def _backend(quick, num_events, work, progress):
    from evvo.tools.bench.backend import format_backend_report, run_backend_benchmark

    if quick:
        figures = run_backend_benchmark(lags_s=(0.5,), tracks=(64,), measured_updates=3)
    else:
        figures = run_backend_benchmark()
    return figures, format_backend_report(figures)


def _speed(quick, num_events, work, progress):
    from evvo.tools.bench.pipeline import format_speed_report, run_speed_benchmark

    run_dir = work / "speed"
    if quick:
        figures = run_speed_benchmark(
            run_dir,
            modes=("gt", "klt"),
            preset="tiny",
            duration_s=0.8,
            short_s=0.2,
            memory_modes=("klt",),
            cache_dir=work / "sequences",
        )
    else:
        figures = run_speed_benchmark(run_dir)
    return figures, format_speed_report(figures)


_SECTION_RUNNERS = {
    "data": _data,
    "patches": _patches,
    "latency": _latency,
    "backend": _backend,
    "speed": _speed,
}
_TITLES = {
    "data": "Data layer: reading time windows from an LZF M3ED file",
    "patches": "Events to patches: SBT-Max",
    "latency": "Network latency",
    "backend": "Backend: smoother update per keyframe",
    "speed": "Pipeline: real-time factor and memory",
}
