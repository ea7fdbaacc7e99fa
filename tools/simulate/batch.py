"""``evvo simulate-batch``: many sequences with distinct seeds, simulated in parallel (local
processes or Ray tasks). A sequence whose ``<name>_simulation.json`` records the same config is
finished and not simulated again; one that fails is reported and the others go on."""

from __future__ import annotations

import json
import time
from pathlib import Path

from evvo.errors import ConfigError
from evvo.sequence.naming import paths_for
from evvo.tools.distributed.executors import ExecutorConfig, Job, JobFailure, run_jobs
from evvo.tools.simulate.config import SimulationConfig
from evvo.tools.simulate.run import SIMULATOR_VERSION


def batch_configs(count: int, first_seed: int, prefix: str, build: dict) -> list[SimulationConfig]:
    """``count`` configs named ``<prefix>_s<seed>``, seeds ``first_seed`` onwards; ``build``
    holds the other arguments of :func:`~evvo.tools.simulate.config.build_config`."""
    from evvo.tools.simulate.config import build_config, name_problem

    if count < 1:
        raise ConfigError(f"--count {count}: must be at least 1")
    if name_problem(prefix):
        raise ConfigError(f"--name {prefix!r}: {name_problem(prefix)}")
    return [
        build_config(name=f"{prefix}_s{seed}", seed=seed, **build)
        for seed in range(first_seed, first_seed + count)
    ]


def simulate_one(config_json: str, out_root: str) -> dict:
    """One sequence (runs on a worker; paths resolved there)."""
    from evvo.tools.simulate.run import simulate

    cfg = SimulationConfig.model_validate_json(config_json)
    result = simulate(cfg, Path(out_root))
    return {"name": cfg.name, "seed": cfg.seed, "status": "ok", **result.to_dict(cfg.duration_s)}


def _finished(cfg: SimulationConfig, out_root: Path) -> dict | None:
    """The saved result of a finished sequence of ``cfg`` (its ``<name>_simulation.json``,
    which :func:`~evvo.tools.simulate.run.simulate` writes last, beside every file it wrote),
    or ``None``: simulate it."""
    paths = paths_for(out_root / cfg.name / f"{cfg.name}_data.h5")
    if not all(p.is_file() for p in (paths.data, paths.pose_gt, paths.depth_gt, paths.tracks_gt)):
        return None  # a file deleted since, or a folder another run left half-written
    path = out_root / cfg.name / f"{cfg.name}_simulation.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    try:
        if SimulationConfig.model_validate(saved.get("config")) != cfg:
            return None  # another config (one written before a setting existed still matches)
    except ValueError:
        return None
    if saved.get("simulator_version") != SIMULATOR_VERSION:
        return None  # written by another simulator version: simulate again
    entry = {k: v for k, v in saved.items() if k not in ("config", "simulator_version")}
    return {"name": cfg.name, "seed": cfg.seed, "status": "ok", "reused": True, **entry}


def simulate_batch(
    configs: list[SimulationConfig], out_root: Path, executor: ExecutorConfig
) -> dict:
    """Simulate ``configs`` into ``out_root``; writes and returns ``simulate_batch.json``."""
    out_root = Path(out_root).resolve()  # workers may run elsewhere: an absolute path
    try:
        out_root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{out_root}: cannot create the output folder ({err.strerror})") from None
    start = time.perf_counter()
    results: dict[str, dict] = {}
    jobs = {}
    for cfg in configs:
        saved = _finished(cfg, out_root)
        if saved is not None:
            results[cfg.name] = saved
        else:
            jobs[cfg.name] = Job(simulate_one, (cfg.model_dump_json(), str(out_root)))
    for name, result in run_jobs(jobs, executor).items():
        if isinstance(result, JobFailure):
            seed = next(c.seed for c in configs if c.name == name)
            result = {"name": name, "seed": seed, "status": "failed", "error": result.error}
        results[name] = result
    ordered = [results[c.name] for c in configs]
    summary = {
        "out": str(out_root),
        "backend": executor.backend,
        "results": ordered,
        "num_ok": sum(r["status"] == "ok" for r in ordered),
        "num_failed": sum(r["status"] != "ok" for r in ordered),
        "num_reused": sum(bool(r.get("reused")) for r in ordered),
        "wall_s": round(time.perf_counter() - start, 3),
    }
    (out_root / "simulate_batch.json").write_text(json.dumps(summary, indent=2))
    return summary


def format_batch(summary: dict) -> str:
    lines = ["| sequence | seed | status | events | wall s | note |", "|---|---|---|---|---|---|"]
    for r in summary["results"]:
        note = "reused" if r.get("reused") else r.get("error", "")
        events = f"{r['num_events']:,}" if "num_events" in r else ""
        wall = f"{r['wall_s']:.1f}" if "wall_s" in r else ""
        lines.append(f"| {r['name']} | {r['seed']} | {r['status']} | {events} | {wall} | {note} |")
    lines.append(
        f"\n{summary['num_ok']} ok ({summary['num_reused']} reused), {summary['num_failed']} "
        f"failed in {summary['wall_s']:.1f} s ({summary['backend']}); data root {summary['out']}"
    )
    return "\n".join(lines)
