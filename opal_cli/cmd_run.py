"""``opal run LOG... --out DIR``: every stage each log needs, cached, on a process pool or Dask."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import RUNS, app, fail, handled, warn


@app.command(rich_help_panel=RUNS)
@handled
def run(
    logs: list[Path] = typer.Argument(..., help="logs (any format `opal ingest` reads), or folders of logs"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder: `DIR/<log name>/` per log, fleet results in DIR"),
    params: Path = typer.Option(None, "--params", help="TOML file: tables [ingest] [discovery] [shapes] "
                                                       "[structural] [filters] [actions] [recognize]"),
    workers: int = typer.Option(1, "--workers", "-j", help="logs processed in parallel (local process pool)"),
    scheduler: str = typer.Option(None, "--scheduler", help="a Dask distributed scheduler address "
                                                            "(tcp://HOST:PORT) to run the graph on instead"),
    distances: bool = typer.Option(False, "--distances", help="also the pairwise f_C matrix of every structural "
                                                              "model of every log (DIR/shape_distances.parquet)"),
    dry_run: bool = typer.Option(False, "--dry-run", help="print the plan (what is cached, what would run, why)"),
    command_topic: str = typer.Option(None, "--command-topic", help="ROS 1 / ROS 2 logs holding this velocity-"
                                                                    "command topic (Twist or TwistStamped) are "
                                                                    "babbling logs: percepts and actions too "
                                                                    "([filters] command_topic)"),
    force: bool = typer.Option(False, "--force", help="re-run every stage, overwriting what is there"),
) -> None:
    """Run ingest → individuate → track → shapes → models (→ percepts for babbling logs: simulated
    ones, and ROS logs with --command-topic) on every log, then the class set over all logs and the
    actions over the babbling logs. A stage re-runs
    only when its inputs, its parameters or opal's version changed."""
    import time

    from stages.artifacts import count_text, of_text
    from stages.pipeline import dry_run as plan, find_logs, load_run_params, log_folders, log_summary, run_pipeline

    p = load_run_params(params, {"filters": {"command_topic": command_topic}} if command_topic else None)
    found = find_logs(logs, named=True)     # once: run_pipeline takes the list as it is (files, rosbag2 folders)
    if dry_run:
        steps = plan(found, out, p, force, distances)
        failing = sum(1 for s in steps if s.state.startswith(("refused", "error")))
        n_run = sum(1 for s in steps if s.state != "cached") - failing
        names = [Path(lg).name for lg in found]
        # a name that two logs share (from two folders) is told apart by its path, as given, and the
        # folder each goes to; so is a log whose folder is not the one it would have alone
        folder = {str(lg): f.name for lg, f in zip(found, log_folders(found, out))}
        alone = {str(lg): log_folders([lg], out)[0].name for lg in found}
        for s in steps:
            where = Path(s.log).name if s.log else str(out)
            if s.log and (names.count(where) > 1 or folder.get(str(s.log)) != alone.get(str(s.log))):
                where = f"{s.log} -> {folder.get(str(s.log), where)}/"
            word = "skip" if s.state == "cached" else "fail" if s.state.startswith(("refused", "error")) else "run "
            typer.echo(f"{word}  {where:<28} {s.stage:<14} {s.state}"
                       f"{'' if not s.key else '  ' + s.key[:12]}")
        typer.echo(f"plan: {count_text(len(found), 'log')}, {count_text(len(steps), 'step')}, {n_run} to run, "
                   f"{len(steps) - n_run - failing} "
                   f"cached{f', {failing} will fail' if failing else ''}")
        return
    t0 = time.perf_counter()
    count = {"n": 0}
    total = len(found)

    def on_log(r) -> None:  # type: ignore[no-untyped-def]
        count["n"] += 1
        if r.error is not None:
            typer.echo(f"[{count['n']}/{total}] {r.log}: FAILED: {_reason(r.log, r.error)}", err=True)
            return
        for w in r.warnings:
            warn(f"{r.folder}: {w}")
        ran = ", ".join(f"{n} {s:.1f} s" for n, s in r.ran) or "nothing to do"
        typer.echo(f"[{count['n']}/{total}] {r.folder}: {ran}"
                   + (f" ({len(r.cached)} cached)" if r.cached else "") + f"  [{time.perf_counter() - t0:.1f} s]")
        if summary := log_summary(r.folder):
            typer.echo(f"      {summary}")

    def on_stage(folder: str, stage: str) -> None:
        typer.echo(f"      {folder}: {stage} ...  [{time.perf_counter() - t0:.1f} s]")

    def on_fleet(name: str, state: str) -> None:
        typer.echo(f"      {out}: {name}: {state}")

    rep = run_pipeline(found, out, p, workers=workers, scheduler=scheduler, force=force, distances=distances,
                       on_log=on_log, on_fleet=on_fleet, on_stage=on_stage)
    n_ok = len(rep.logs) - len(rep.failed)
    typer.echo(f"{out}: {of_text(n_ok, len(rep.logs), 'log')} done, {count_text(rep.work_done, 'stage')} run, "
               f"in {rep.seconds:.1f} s")
    errs = [s for _, s in rep.fleet if s.startswith("error")]
    if rep.failed or errs:
        if len(rep.failed) + len(errs) > 1:     # one failure is the last line's alone
            for r in rep.failed:
                typer.echo(f"  failed: {r.log}: {_reason(r.log, r.error)}", err=True)
            for e in errs:
                typer.echo(f"  failed: {e}", err=True)
        more = f", {count_text(len(errs), 'fleet step')} failed" if errs else ""
        if len(rep.failed) + len(errs) == 1:     # the one failure in full, on the last line alone
            what = f": {rep.failed[0].log}: {_reason(rep.failed[0].log, rep.failed[0].error)}" if rep.failed \
                else f": {errs[0]}"
        else:                                    # each said above once: here which, not why again
            names = [str(r.log) for r in rep.failed] + (["fleet steps"] if errs else [])
            what = f" (each above): {', '.join(names[:3])}" + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        fail(f"{of_text(len(rep.failed), len(rep.logs), 'log')} failed{more}{what}", code=1)


def _reason(log: object, error: str | None) -> str:
    """A failed log's error after its name: the stage and the problem, without the log's path again
    (``ingest: a.mcap: not an MCAP file`` after ``a.mcap:``); another file it names is kept."""
    text = str(error)
    stage, sep, rest = text.partition(": ")
    if sep and rest.startswith(f"{log}: "):
        return f"{stage}: {rest[len(str(log)) + 2:]}"
    return text[len(str(log)) + 2:] if text.startswith(f"{log}: ") else text
