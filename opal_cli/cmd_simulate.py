"""``opal simulate``, ``opal ingest``, ``opal scenarios``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from .app import LOGS, Progress, app, from_options, handled, output_file, warn


@app.command(rich_help_panel=LOGS)
@handled
def simulate(
    scenario: str = typer.Argument(..., help="a built-in scenario (`opal scenarios` lists them) or a .toml path"),
    seed: int = typer.Option(1, help="random seed: the same seed gives the same log"),
    out: Path = typer.Option(..., "--out", "-o", parser=output_file, metavar="<path>", help="the MCAP log to write"),
    duration: float = typer.Option(None, help="simulated seconds at most: the log ends there or when the "
                                   "scenario's programme does (default: the scenario's duration)"),
    force: bool = typer.Option(False, help="overwrite an existing log"),
    set_: list[str] = typer.Option([], "--set", metavar="TABLE.KEY=VALUE",
                                   help="set a parameter of the scenario's [laser], [robot], [localisation], [sim] "
                                        "or [pedestrian_params] over the file's (repeatable; a TOML value), e.g. "
                                        "--set localisation.trans_sigma=0"),
) -> None:
    """Simulate a scenario and record it as a Foxglove-readable MCAP log."""
    from simulator.scenario import load_scenario, parse_overrides, simulate as run
    from stages.artifacts import count_text

    overrides = parse_overrides(set_)
    total = duration if duration is not None else load_scenario(scenario, seed, overrides=overrides).duration
    bar = Progress(f"simulate {scenario}", total, "s")
    t0 = time.monotonic()
    try:
        s = run(scenario, seed, out, duration=duration, force=force, progress=bar, overrides=overrides)
    finally:
        bar.close()
    wall = time.monotonic() - t0
    if duration is not None and s["simulated_s"] < duration - 1.0:
        warn(f"{scenario}: its programme ended at {s['simulated_s']:.1f} s, before --duration {duration:g} s; "
             "the log ends with it")
    for who, (t, dist) in s["pedestrian_contacts"].items():
        warn(f"{scenario}: {who} walked into the robot at {t:.1f} s ({dist:.2f} m from its centre): "
             "pedestrians follow their routes and do not avoid the robot, so the log holds legs inside it; "
             "move the pedestrian's start or waypoints")
    n, k = s["objects"], s["object_models"]
    objects = count_text(k, "object") + (f" ({n} placements)" if n != k else "")
    typer.echo(f"{s['path']}: {s['scans']} scans, {s['simulated_s']:.1f} s simulated in {wall:.1f} s "
               f"({s['simulated_s'] / max(wall, 1e-9):.0f}× real time), {objects}, "
               f"{count_text(s['pedestrians'], 'pedestrian')}, seed {s['seed']}")


@app.command(rich_help_panel=LOGS)
@handled
def ingest(
    log: Annotated[Path, typer.Argument(help="the log: our simulator's MCAP, a ROS 2 .mcap or .db3 file or rosbag2 "
                                             "folder, a ROS 1 bag, or a CARMEN log (.log or .log.gz)")],
    out: Annotated[Path, typer.Option("--out", "-o", parser=output_file, metavar="<path>",
                                      help="the scan table (Parquet) to write")],
    scan_topic: Annotated[str, typer.Option(
        help="topic of the laser scans (CARMEN: FLASER, RLASER, ROBOTLASER1 or ROBOTLASER2); default: the only "
             "LaserScan topic (simulator logs: /scan)")] = "",
    pose: Annotated[str, typer.Option(
        help="the laser's pose: tf:FRAME (the tf tree, FRAME fixed), an Odometry or PoseWithCovarianceStamped "
             "topic, or static:x,y,theta (CARMEN: corrected, laser, odom or static); default: tf when the log's "
             "tf tree reaches the laser frame, else static:0,0,0 (warned)")] = "",
    pose_tolerance: Annotated[float, typer.Option(
        help="seconds: a scan farther than this from every pose sample is dropped and counted")] = 0.2,
    bad_reading: Annotated[str, typer.Option(
        help="a reading that is NaN, negative or below range_min (a laser's error codes): no_return (it clears "
             "its beam, as one beyond range_max) or no_reading (it clears nothing)")] = "no_return",
    refine_poses: Annotated[str, typer.Option(
        help="map: correct each scan's pose against a map of the log's own scans (the localiser's few cm of "
             "error; a static pose is not refined); none: the source's pose as it is")] = "none",
    force: Annotated[bool, typer.Option(help="overwrite an existing table")] = False,
) -> None:
    """Read a log into the scan table every later stage reads."""
    from stages.ingest import IngestParams, ingest as run

    params = from_options(IngestParams, {"pose_tolerance": "--pose-tolerance", "bad_reading": "--bad-reading",
                                         "pose": "--pose", "scan_topic": "--scan-topic",
                                         "refine_poses": "--refine-poses"},
                          scan_topic=scan_topic, pose=pose, pose_tolerance=pose_tolerance, bad_reading=bad_reading,
                          refine_poses=refine_poses)
    report = run(log, out, params, force=force)      # its warnings are printed as it issues them
    refined = ""
    if report.refined:
        r = report.refined
        refined = (f"; poses refined against the map: median shift {100 * r['shift_median_m']:.1f} cm, "
                   f"{r['kept']} of {r['scans']} kept")
    typer.echo(f"{out}: {report.scans} scans from {log} ({report.format}, {report.scan_topic}, "
               f"pose {report.pose_source}{refined})")


@app.command(rich_help_panel=LOGS)
@handled
def scenarios() -> None:
    """List the built-in scenarios: name, the most seconds a log of it lasts (its programme may end
    sooner) and what happens."""
    from simulator.scenario import list_scenarios, load_scenario

    names = list_scenarios()
    width = max(map(len, names), default=0)
    for name in names:
        sc = load_scenario(name)
        typer.echo(f"{name:<{width}}  up to {sc.duration:5.0f} s  {sc.description}")
