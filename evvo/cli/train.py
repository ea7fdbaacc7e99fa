"""``evvo train tracker|disparity``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from evvo.cli.base import (
    JsonOpt,
    app,
    handle_errors,
    print_json,
    show_progress,
)
from evvo.errors import ConfigError

train_app = typer.Typer(
    help="Train the frontend networks on simulated sequences.", no_args_is_help=True
)
app.add_typer(train_app, name="train")


TrainConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="training YAML")]
TrainOutOpt = Annotated[Path, typer.Option("--out", help="checkpoints, metrics.csv, summary.json")]
ResumeOpt = Annotated[Path | None, typer.Option("--resume", help="continue from a checkpoint")]


DdpOpt = Annotated[
    int | None,
    typer.Option(
        "--ddp",
        help="data-parallel processes on this machine (torch.distributed, gloo); "
        "or start the command under torchrun",
    ),
]


def _train(
    module: str,
    config_file: Path,
    out: Path,
    resume: Path | None,
    json_out: bool,
    ddp: int | None = None,
):
    """Run ``evvo.tools.train.<module>``'s trainer; returns its summary (printed with --json),
    or None on a torchrun rank other than 0."""
    from evvo.tools.train.launch import run_training, trainer

    cfg = trainer(module)[0](config_file)
    progress = show_progress(json_out)
    summary = run_training(module, cfg, out, resume, progress, ddp)
    if json_out and summary is not None:
        print_json(summary)
    return summary


@train_app.command("tracker")
@handle_errors
def train_tracker_cmd(
    config_file: TrainConfigOpt,
    out: TrainOutOpt = Path("runs/train_tracker"),
    resume: ResumeOpt = None,
    ddp: DdpOpt = None,
    validate: Annotated[
        Path | None,
        typer.Option(
            "--validate",
            help="no training: the held-out validation of the config, for these weights",
        ),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Train the tracker network (supervised by the simulator's GT tracks)."""
    if validate is not None:
        if resume is not None or ddp is not None:
            raise ConfigError("--validate trains nothing: it takes no --resume or --ddp")
        from evvo.tools.distributed.ddp import env_world_size

        if env_world_size() > 1:  # each torchrun rank would repeat it
            raise ConfigError("--validate runs in one process: start it without torchrun")
        _validate_tracker(config_file, validate, json_out)
        return
    summary = _train("tracker", config_file, out, resume, json_out, ddp)
    if json_out or summary is None:
        return
    typer.echo(
        f"trained {summary['iterations']} iterations in {summary['wall_s'] / 60:.1f} min; "
        f"{_endpoint_line(summary['validation'])}; weights {out / 'tracker.pt'}"
    )


def _endpoint_line(v: dict) -> str:
    """The tracker validation's figures (``validate``) in words."""
    zero = v["zero_motion_median_endpoint_px"]
    return (
        f"held-out median endpoint error after {v['steps']} steps "
        f"{v['median_endpoint_px']:.2f} px (zero motion {zero:.2f} px)"
    )


def _validate_tracker(config_file: Path, weights: Path, json_out: bool) -> None:
    from evvo.tools.train.tracker import load_train_config, validate_weights

    cfg = load_train_config(config_file)
    v = validate_weights(cfg, weights, progress=show_progress(json_out))
    if json_out:
        print_json(v)
        return
    typer.echo(f"{weights}: {_endpoint_line(v)}")


@train_app.command("disparity")
@handle_errors
def train_disparity_cmd(
    config_file: TrainConfigOpt,
    out: TrainOutOpt = Path("runs/train_disparity"),
    resume: ResumeOpt = None,
    ddp: DdpOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Train the disparity network (supervised by the simulator's GT disparity)."""
    summary = _train("disparity", config_file, out, resume, json_out, ddp)
    if json_out or summary is None:
        return
    v, c = summary["validation"], summary["validation"]["constant_median"]
    typer.echo(
        f"trained {summary['iterations']} iterations in {summary['wall_s'] / 60:.1f} min; held-out "
        f"MAE {v['mae_px']:.3f} px, 4PE {v['pe4']:.3f} (constant median: MAE {c['mae_px']:.3f} "
        f"px); weights {out / 'disparity.pt'}"
    )
