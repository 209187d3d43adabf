"""``opal simulate``, ``opal ingest``, ``opal scenarios``, ``opal demo``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from .app import Progress, app, handled, warn


@app.command()
@handled
def simulate(
    scenario: str = typer.Argument(..., help="scenario name (discovery, circling, babbling, tasks) or a .toml path"),
    seed: int = typer.Option(1, help="random seed: the same seed gives the same log"),
    out: Path = typer.Option(..., "--out", "-o", help="the MCAP log to write"),
    duration: float = typer.Option(None, help="simulated seconds at most: the log ends there or when the "
                                   "scenario's programme does (default: the scenario's duration)"),
    force: bool = typer.Option(False, help="overwrite an existing log"),
) -> None:
    """Simulate a scenario and record it as a Foxglove-readable MCAP log."""
    from simulator.scenario import load_scenario, simulate as run

    total = duration if duration is not None else load_scenario(scenario, seed).duration
    bar = Progress(f"simulate {scenario}", total, "s")
    t0 = time.monotonic()
    try:
        s = run(scenario, seed, out, duration=duration, force=force, progress=bar)
    finally:
        bar.close()
    wall = time.monotonic() - t0
    if duration is not None and s["simulated_s"] < duration - 1.0:
        warn(f"{scenario}: its programme ended at {s['simulated_s']:.1f} s, before --duration {duration:g} s; "
             "the log ends with it")
    typer.echo(f"{s['path']}: {s['scans']} scans, {s['simulated_s']:.1f} s simulated in {wall:.1f} s "
               f"({s['simulated_s'] / max(wall, 1e-9):.0f}× real time), {s['objects']} objects, "
               f"{s['pedestrians']} pedestrians, seed {s['seed']}")


@app.command()
@handled
def ingest(
    log: Annotated[Path, typer.Argument(help="the log: our simulator's MCAP, a ROS 2 .mcap or .db3 file or rosbag2 "
                                             "folder, a ROS 1 bag, or a CARMEN log (.log or .log.gz)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="the scan table (Parquet) to write")],
    scan_topic: Annotated[str, typer.Option(
        help="topic of the laser scans (CARMEN: FLASER, RLASER, ROBOTLASER1 or ROBOTLASER2); default: the only "
             "LaserScan topic (simulator logs: /scan)")] = "",
    pose: Annotated[str, typer.Option(
        help="the laser's pose: tf:FRAME (the tf tree, FRAME fixed), an Odometry or PoseWithCovarianceStamped "
             "topic, or static:x,y,theta (CARMEN: corrected, odom or static); default: tf when the log's tf tree "
             "reaches the laser frame, else static:0,0,0 (warned)")] = "",
    pose_tolerance: Annotated[float, typer.Option(
        help="seconds: a scan farther than this from every pose sample is dropped and counted")] = 0.2,
    force: Annotated[bool, typer.Option(help="overwrite an existing table")] = False,
) -> None:
    """Read a log into the scan table every later stage reads."""
    from stages.ingest import IngestParams, ingest as run

    params = IngestParams(scan_topic=scan_topic, pose=pose, pose_tolerance=pose_tolerance)
    report = run(log, out, params, force=force)
    for w in report.warnings(str(log)):
        warn(w)
    typer.echo(f"{out}: {report.scans} scans from {log} ({report.format}, {report.scan_topic}, "
               f"pose {report.pose_source})")


@app.command()
@handled
def scenarios() -> None:
    """List the built-in scenarios."""
    from simulator.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        typer.echo(f"{name:10s} {sc.duration:7.0f} s  {sc.description}")


@app.command()
@handled
def demo(
    out: Path = typer.Option(Path("out/demo"), help="folder for the demo's artifacts"),
    scenario: str = typer.Option("discovery", help="scenario to run"),
    seed: int = typer.Option(1, help="random seed"),
    duration: float = typer.Option(None, help="simulated seconds at most: the log ends there or when the "
                                   "scenario's programme does (default: the scenario's duration)"),
    force: bool = typer.Option(False, help="overwrite earlier demo artifacts"),
) -> None:
    """The main job on the built-in default scenario: simulate, ingest, summarise, then discover
    objects (individuate, track, with Figs. 4.1 and 4.6) and evaluate discovery against the truth."""
    from stages.artifacts import artifact_file
    from stages.summary import demo_window_of, summarise

    from .cmd_discover import individuate
    from .cmd_evaluate import evaluate
    from .cmd_track import track

    log = out / f"{scenario}.mcap"
    table = out / artifact_file("scans")
    work = out / "discovery"
    simulate(scenario=scenario, seed=seed, out=log, duration=duration, force=force)
    ingest(log=log, out=table, scan_topic="", pose="", pose_tolerance=0.2, force=force)
    for line in summarise(table):
        typer.echo(line)
    # Fig. 4.1 at 75 s and Fig. 4.6 over 55-75 s show the two pedestrians passing each other
    scan, t_from, t_to = demo_window_of(table)
    individuate(scans=table, out=work, params=None, hindsight=False, force=force, overlay=work / "overlay.mcap",
                grid_period=5.0, figure_scan=scan)
    track(folder=work, params=None, force=force, overlay=None, figure=work / "fig_4_6.png", t_from=t_from, t_to=t_to)
    if scenario == "discovery":
        evaluate(section="discovery", log_or_dir=log, out=out / "report", work=out / "evaluation", params=None,
                 force=force)


