"""``opal learn-actions``: actions for the object from motor-babbling logs (thesis §6.4–§6.5, Fig. 6.2)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import STAGES, app, from_options, handled, output_file, warn


@app.command("learn-actions", rich_help_panel=STAGES)
@handled
def learn_actions_cmd(
    logs: list[Path] = typer.Argument(..., help="babbling logs (simulated MCAP, or ROS 1 / ROS 2 with velocity "
                                               "commands), folders of them, or folders of a log's artifacts "
                                               "(holding its scans.parquet)"),
    out: Path = typer.Option(..., "--out", "-o", parser=output_file, metavar="<path>",
                             help="the actions JSON to write"),
    utility: str = typer.Option("u", "--utility", help="utility function: u, u_no_repeatability, f_measure, "
                                                        "accuracy, weighted_accuracy (§6.7.2)"),
    work: Path = typer.Option(None, "--work", help="folder for each log's artifacts (default: OUT-work/ beside "
                                                  "--out)"),
    force: bool = typer.Option(False, "--force", help="overwrite --out and recompute every log's artifacts in --work"),
    workers: int = typer.Option(1, "--workers", help="processes for the percepts: a log each, or one log's trials"),
    command_topic: str = typer.Option("", "--command-topic", help="ROS logs: the velocity-command topic (Twist or "
                                                                  "TwistStamped; default: the only one, or /cmd_vel)"),
    trial_gap: float = typer.Option(5.0, "--trial-gap", help="ROS logs: seconds without a command that end a trial"),
    object_model: Path = typer.Option(None, "--object-model", help="a folder `opal build-models` wrote from a log of "
                                                                  "the object (models.parquet, scans.parquet): "
                                                                  "localise the object against its model"),
    object_model_id: int = typer.Option(None, "--object-model-id", help="which model of --object-model (default: "
                                                                        "the one with most scans used)"),
) -> None:
    """Run ingest → individuate → track → percepts on each log, learn the object's actions from the
    concatenated percepts and write them; print them laid out like Fig. 6.2."""
    from stages.errors import ParameterError
    from stages.filters import FilterParams, learn_from_logs
    from stages.learn_actions import render_actions

    if object_model_id is not None and object_model is None:
        raise ParameterError("--object-model-id needs --object-model")
    fp = from_options(FilterParams, {"trial_gap_s": "--trial-gap", "command_topic": "--command-topic"},
                      command_topic=command_topic, trial_gap_s=trial_gap)
    res = learn_from_logs(logs, out, work=work, utility=utility, force=force, workers=workers, filter_params=fp,
                          object_model=(object_model, object_model_id) if object_model is not None else None)
    for n in res.notes:
        typer.echo(n)
    for u in res.unlearned:
        warn(f"not learned: {u}")
    typer.echo(render_actions(res.actions, details=True))
    typer.echo(f"{res.path}: {len(res.actions)} actions ({res.percepts.num_rows} steps)")
