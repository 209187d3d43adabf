"""``opal evaluate [SECTION LOG_OR_DIR]``: measure a pipeline section against ground truth, or with no
section the whole thesis reproduction into a report folder."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import RUNS, app, fail, handled


@app.command(rich_help_panel=RUNS)
@handled
def evaluate(
    section: str = typer.Argument(None, help="what to evaluate: discovery, classes, shapes, actions, tasks, real "
                                             "(sections register in stages.evaluate.SECTIONS); none = the whole "
                                             "reproduction"),
    log_or_dir: Path = typer.Argument(None, help="a simulated MCAP log (the stages run into a work folder), "
                                                 "or a folder of artifacts beside its log"),
    out: Path = typer.Option(None, "--out", "-o", help="report folder (default: beside the log, "
                                                       "LOG-evaluation/; for a folder, the folder; with no "
                                                       "section, report/)"),
    work: Path = typer.Option(None, "--work", help="folder for the stages' artifacts when given a log "
                                                  "(default: REPORT_DIR/SECTION/work)"),
    params: Path = typer.Option(None, "--params", help="TOML file overriding the discovery parameters "
                                                       "(the discovery, classes, shapes and real sections)"),
    refine_poses: str = typer.Option(None, "--refine-poses", help="the discovery and classes sections: ingest "
                                                                  "the logs with --refine-poses none or map "
                                                                  "(default: discovery none, classes map)"),
    quick: bool = typer.Option(False, "--quick", help="with no section: the quick reproduction (few seeds, "
                                                      "short logs, every section present)"),
    sections: str = typer.Option(None, "--sections", help="with no section: a comma-separated subset to run"),
    force: bool = typer.Option(False, help="overwrite an existing report"),
) -> None:
    """Run the pipeline on a simulated log (or read its artifacts), compare with the ground truth and
    write REPORT_DIR/SECTION/report.md and results.json. With no SECTION: simulate what is needed,
    run every section and write REPORT/index.md, index.html and results.json."""
    from stages.errors import ParameterError
    from stages.evaluate import SECTIONS, run_section, target_status

    if section is None:
        # the reproduction runs every section with the defaults: an option it would ignore is refused
        for flag, given in (("--params", params), ("--work", work), ("--refine-poses", refine_poses)):
            if given is not None:
                raise ParameterError(f"{flag} applies to one section (`opal evaluate SECTION LOG_OR_DIR {flag} "
                                     f"{given}`); the reproduction runs every section with the defaults")
        _reproduce(out or Path("report"), "quick" if quick else "full", sections, force)
        return
    for flag, given in (("--quick", quick or None), ("--sections", sections)):
        if given is not None:
            raise ParameterError(f"{flag} applies only to the reproduction (`opal evaluate` with no SECTION), "
                                 f"not to the {section} section")
    if section not in SECTIONS:
        raise ParameterError(f"unknown evaluation section {section!r}; valid: {', '.join(sorted(SECTIONS))}")
    if log_or_dir is None:
        raise ParameterError(f"opal evaluate {section} needs a LOG_OR_DIR")
    if out is None:
        out = log_or_dir if log_or_dir.is_dir() else log_or_dir.with_name(log_or_dir.stem + "-evaluation")
    options = {"work": work, "force": force}
    if params is not None:
        from stages.evaluate import check_section_params
        from stages.track import load_params

        check_section_params(section, params)
        options["params"] = load_params(params)
    if refine_poses is not None:
        options.update(_refine_option(section, refine_poses))
    res = run_section(section, log_or_dir, out, **options)
    typer.echo(f"{out / section}: report.md, results.json")
    if section == "discovery":
        status = target_status(res)
    else:  # the issues' targets of this section (data/reference/targets.toml), on this one log
        from stages.reproduce import section_status

        status = section_status(section, res)
    for what, v, ok in status:
        mark = "ok  " if ok else ("FAIL" if ok is False else "n/a ")
        typer.echo(f"  {mark} {what}: {v:.4f}" if isinstance(v, float) else f"  {mark} {what}: {v}")


def _refine_option(section: str, value: str) -> dict[str, object]:
    """The section's keyword for ``--refine-poses`` (a ParameterError for a section that ingests
    nothing of its own; a value that is not one is refused by the parameters, named by the option)."""
    from stages.errors import ParameterError
    from stages.evaluate_classes import ClassesEvalParams
    from stages.ingest import IngestParams

    from .app import from_options

    option = {"refine_poses": "--refine-poses"}
    if section == "discovery":
        return {"ingest": from_options(IngestParams, option, refine_poses=value)}
    if section == "classes":
        return {"ev": from_options(ClassesEvalParams, option, refine_poses=value)}
    raise ParameterError(f"--refine-poses applies to the discovery and classes sections, not to the {section} "
                         "section")


def _reproduce(out: Path, profile: str, sections: str | None, force: bool) -> None:
    import time

    from stages.artifacts import of_text
    from stages.reproduce import SECTION_ORDER, reproduce

    chosen = tuple(s.strip() for s in sections.split(",") if s.strip()) if sections is not None else SECTION_ORDER
    t0 = time.perf_counter()

    def on_section(name: str, outcome) -> None:  # type: ignore[no-untyped-def]
        if outcome is None:
            typer.echo(f"[{time.perf_counter() - t0:6.0f} s] {name} ...")
        elif outcome.error:
            typer.echo(f"[{time.perf_counter() - t0:6.0f} s] {name}: FAILED: {outcome.error}", err=True)
        elif outcome.skipped:
            typer.echo(f"[{time.perf_counter() - t0:6.0f} s] {name}: skipped: {outcome.skipped}", err=True)
        else:
            typer.echo(f"[{time.perf_counter() - t0:6.0f} s] {name}: done in {outcome.seconds:.0f} s")

    flat, outcomes = reproduce(out, profile, sections=chosen, force=force, on_section=on_section)
    typer.echo(f"{out}: index.md, index.html, results.json ({profile}, {flat['seconds_total'] / 60:.1f} min): "
               f"targets {flat['targets_met']} met, {flat['targets_not_met']} not met, "
               f"{flat['targets_unknown']} not measured"
               + "".join(f"; {o.name} skipped" for o in outcomes if o.skipped))
    failed = [o for o in outcomes if o.error]
    if failed:
        fail(f"{of_text(len(failed), len(outcomes), 'section')} failed: {', '.join(o.name for o in failed)}", code=1)
