"""The whole thesis reproduction: ``opal evaluate`` with no section.

It simulates what it needs with fixed seeds into ``REPORT/logs/``, runs every evaluation section
(discovery on several seeds, classes, shapes, actions, tasks, real logs), and writes

* ``REPORT/<section>/report.md`` and ``results.json`` (each section's own tables and figures,
  with the thesis's numbers beside ours where the thesis has them);
* ``REPORT/index.md``: the environment (opal version, commit, Python and package versions, the
  machine, seeds, every parameter), a summary table of every target of the issues with its
  measured value and pass/fail (targets from ``data/reference/targets.toml``), then every
  section's report with its figures;
* ``REPORT/index.html``: the same as one self-contained page (figures embedded as data URIs);
* ``REPORT/results.json``: a flat object of every section's figures as ``SECTION.FIGURE``, the
  target verdicts as ``target.SECTION.FIGURE`` (1 met, 0 not met) and the seeds.

Two profiles (:data:`PROFILES`): ``full`` (the thesis's experiment sizes: five seeds each, the
whole circling experiment, ten runs per task) and ``quick`` (one or two seeds, shortened logs and
two runs per task: every section present, for ``make demo`` and CI-sized checks). A section that
fails is reported with its error in the summary; the others still run; the command's exit code
says so.
"""

from __future__ import annotations

import base64
import math
import os
import platform
import re
import subprocess
import sys
import time
import tomllib
import warnings
from dataclasses import dataclass, field as dc_field, replace
from pathlib import Path
from typing import Any

from .artifacts import (OPAL_VERSION, atomic_path, check_destination, flat_results, make_folder, renamed_together,
                        write_results_json)
from .data_files import DATA_DIR
from .errors import InputError, OpalError, ParameterError, SectionSkipped
from .evaluate import _COMPARE
from .params import field, to_dict, validate

ROOT = Path(__file__).resolve().parents[1]
TARGETS_FILE = DATA_DIR / "reference" / "targets.toml"
SECTION_ORDER = ("discovery", "classes", "shapes", "actions", "tasks", "real")


@dataclass(frozen=True)
class ReproParams:
    """What the reproduction simulates and runs (ours; the thesis's experiment sizes by default)."""

    discovery_seeds: tuple[int, ...] = field((1, 2, 3, 4, 5), lo=0, doc="seeds of the discovery scenario (ch. 4)")
    discovery_duration: float = field(0.0, unit="s", lo=0.0, doc="length of each discovery log (the classes "
                                                                 "section's discovery_twins and discovery_pairs "
                                                                 "logs too: its in-view move is at 314 s, its last "
                                                                 "circle ends at 437 s); 0 = the whole scenario")
    classes_seeds: tuple[int, ...] = field((1, 2, 3, 4, 5), lo=0,
                                           doc="discovery seeds of the classes section (its discovery_pairs seeds too)")
    circling_scenario: str = field("circling", doc="the chapter-5 scenario: circling (ten objects) or "
                                                   "circling_quick (four)")
    circling_seed: int = field(1, lo=0, doc="seed of the circling scenario (ch. 5) whose figures the shapes "
                                            "section names (the structural parameters were chosen on seeds 1 and 2)")
    circling_heldout_seeds: tuple[int, ...] = field((3, 4), lo=0, doc="circling seeds run beside it, held out from "
                                                                      "that choice; the shapes targets are judged on "
                                                                      "the worst seed")
    circling_duration: float = field(0.0, unit="s", lo=0.0, doc="length of the circling log; 0 = all ten "
                                                                "objects × five observations")
    babbling_seeds: tuple[int, ...] = field((1, 2, 3, 4, 5), lo=0, doc="seeds of the babbling scenario (ch. 6)")
    babbling_duration: float = field(0.0, unit="s", lo=0.0, doc="length of each babbling log; 0 = the whole "
                                                                "scenario (about 10 min)")
    sweep_params: tuple[str, ...] = field((), doc="parameters of the classes section's ±20 % sweep (empty: all)")
    task_runs: int = field(10, unit="runs", lo=1, hi=100,
                           doc="runs of each task with each control law (Tables 6.1, 6.2)")
    real_parts: tuple[str, ...] = field(("positive1", "demo", "freiburg", "intel"), doc="real-log parts")
    workers: int = field(2, unit="processes", lo=1, hi=256, doc="worker processes the sections may use")

    def __post_init__(self) -> None:
        validate(self)


PROFILES: dict[str, ReproParams] = {
    "full": ReproParams(),
    "quick": ReproParams(discovery_seeds=(1,), classes_seeds=(1,), circling_scenario="circling_quick",
                         circling_heldout_seeds=(),
                         babbling_seeds=(1, 2), sweep_params=("delta_C", "delta_I", "delta_T"),
                         task_runs=2, real_parts=("positive1", "demo")),
}

#: what a profile's whole run may take (s): the issue's targets
TIME_TARGETS = {"full": 45 * 60.0, "quick": 10 * 60.0}


# ---------------------------------------------------------------------------------------------
# targets

#: the comparisons of :func:`stages.evaluate.check_targets`, and "within" (|v − t| ≤ tolerance × |t|)
_OPS = (*_COMPARE, "within")


@dataclass(frozen=True)
class Target:
    section: str
    figure: str
    op: str
    threshold: float
    what: str
    tolerance: float = 0.0

    def judge(self, results: dict[str, Any]) -> tuple[float | None, bool | None]:
        v = results.get(self.figure)
        if isinstance(v, bool):
            v = float(v)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            return None, None
        v = float(v)
        if self.op == "within":
            return v, abs(v - self.threshold) <= self.tolerance * abs(self.threshold)
        return v, bool(_COMPARE[self.op](v, self.threshold))


def load_targets(path: str | Path = TARGETS_FILE) -> list[Target]:
    with Path(path).open("rb") as fh:
        doc = tomllib.load(fh)
    out = []
    for sec, entries in doc.items():
        for e in entries:
            if e["op"] not in _OPS:
                raise ParameterError(f"{path}: [{sec}] {e['figure']}: unknown comparison {e['op']!r}")
            out.append(Target(sec, e["figure"], e["op"], float(e["threshold"]), e["what"],
                              float(e.get("tolerance", 0.0))))
    return out


def section_status(section: str, results: dict[str, Any], targets: list[Target] | None = None
                   ) -> list[tuple[str, float | None, bool | None]]:
    """``(what, value, met)`` of each of ``section``'s targets judged on one run of the section (`opal
    evaluate SECTION LOG`): a target on the worst of several seeds (FIGURE_worst) is judged on the one
    log's FIGURE."""
    out = []
    for t in targets if targets is not None else load_targets():
        if t.section != section:
            continue
        if t.figure.endswith("_worst") and t.figure not in results:
            t = replace(t, figure=t.figure[: -len("_worst")])
        out.append((t.what, *t.judge(results)))
    return out


# ---------------------------------------------------------------------------------------------
# logs

def simulate_log(scenario: str, seed: int, logs: Path, duration: float = 0.0) -> Path:
    """``logs/SCENARIO_seedN[_Ds].mcap``, simulated unless it is already there (deterministic)."""
    from simulator.scenario import simulate

    name = f"{scenario}_seed{seed}" + (f"_{duration:g}s" if duration else "") + ".mcap"
    p = logs / name
    if not p.exists():
        make_folder(logs)
        with atomic_path(p) as tmp:
            simulate(scenario, seed, tmp, duration=duration or None)
    return p


# ---------------------------------------------------------------------------------------------
# sections

def _aggregate_seeds(per_seed: dict[int, dict[str, Any]], targets: list[Target], section: str) -> dict[str, Any]:
    """Per-seed figures as FIGURE_seedN, and FIGURE_worst / FIGURE_mean over the seeds for every
    target figure ending in ``_worst`` (the worst in the direction of its comparison)."""
    out: dict[str, Any] = {"seeds": ",".join(str(s) for s in per_seed)}
    for s, res in per_seed.items():
        for k, v in res.items():
            if not k.startswith(("params.", "eval.")) and isinstance(v, (int, float)) and not isinstance(v, bool):
                out[f"{k}_seed{s}"] = v
    for t in targets:
        if t.section != section or not t.figure.endswith("_worst"):
            continue
        base = t.figure[: -len("_worst")]
        vals = [float(r[base]) for r in per_seed.values()
                if isinstance(r.get(base), (int, float)) and math.isfinite(float(r[base]))]
        if vals:
            out[t.figure] = min(vals) if t.op in (">=", ">") else max(vals)
            out[base + "_mean"] = sum(vals) / len(vals)
    return out


def _discovery_extra(res: dict[str, Any]) -> dict[str, Any]:
    m, s = res.get("merges_true", 0), res.get("splits_true", 0)
    return {"merges_found_share": res.get("merges_true_found", 0) / m if m else math.nan,
            "splits_found_share": res.get("splits_true_found", 0) / s if s else math.nan}


def run_discovery(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    from .evaluate import evaluate_discovery

    sec = report / "discovery"
    per: dict[int, dict[str, Any]] = {}
    for seed in rp.discovery_seeds:
        log = simulate_log("discovery", seed, logs, rp.discovery_duration)
        res = evaluate_discovery(log, sec / f"seed{seed}", force=force)
        per[seed] = {**res, **_discovery_extra(res)}
    agg = {"scenario": "discovery", **_aggregate_seeds(per, targets, "discovery")}
    first = per[rp.discovery_seeds[0]]
    agg.update({k: v for k, v in first.items() if k.startswith("params.")})
    keys = ["false_dynamic_rate", "snapshot_purity_mean", "mota", "mota_pedestrians", "idf1",
            "idf1_without_permanence", "object_tracked_share_min", "merges_found_share", "splits_found_share"]
    lines = ["# Discovery (chapter 4): individuation and tracking, over seeds", "",
             f"The discovery scenario, seeds {', '.join(map(str, rp.discovery_seeds))}; each seed's own report is in "
             "`seedN/discovery/report.md` (the thesis gives no discovery figures to set beside ours: the "
             "targets are the project's).", "",
             "| figure | " + " | ".join(f"seed {s}" for s in per) + " | worst |",
             "|---|" + "---|" * (len(per) + 1)]
    for k in keys:
        worst = agg.get(k + "_worst", "")
        lines.append(f"| `{k}` | " + " | ".join(_fmt(per[s].get(k)) for s in per) + f" | {_fmt(worst)} |")
    # each seed's report inline (the first seed's figures are the section's figures)
    for s in per:
        body = (sec / f"seed{s}" / "discovery" / "report.md").read_text()
        lines += ["", _demote(_relink(body, f"seed{s}/discovery"))]
    _write_section(sec, agg, lines, force=True)
    return agg


def run_classes(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    from .evaluate_classes import ClassesEvalParams, evaluate_classes

    ev = ClassesEvalParams(seeds=tuple(rp.classes_seeds), pairs_seeds=tuple(rp.classes_seeds),
                           duration=rp.discovery_duration or None,
                           sweep_params=rp.sweep_params or None)
    if rp.discovery_duration:  # the section names its logs by seed only: keep shortened ones apart
        logs = logs / f"classes_{rp.discovery_duration:g}s"
    make_folder(logs)
    return evaluate_classes(logs, report, ev=ev, force=force, workers=rp.workers)


def run_shapes(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    """The shapes section on ``circling_seed``'s log (its report, figures and figure names are the
    section's), then on each held-out seed (``shapes/heldout/seedN/shapes/``); the section's results add
    FIGURE_seedN for every seed and, for each target, FIGURE_worst over them (:func:`_aggregate_seeds`),
    and its report a table of the targets' figures per seed."""
    from .evaluate import SECTIONS

    held = [s for s in dict.fromkeys(rp.circling_heldout_seeds) if s != rp.circling_seed]
    per: dict[int, dict[str, Any]] = {}
    for seed in held:   # first, so that a failure leaves no section report claiming them
        log = simulate_log(rp.circling_scenario, seed, logs, rp.circling_duration)
        per[seed] = SECTIONS["shapes"](log, report / "shapes" / "heldout" / f"seed{seed}", force=force)
    log = simulate_log(rp.circling_scenario, rp.circling_seed, logs, rp.circling_duration)
    first = SECTIONS["shapes"](log, report, force=force)
    per = {rp.circling_seed: first, **per}
    mine = [t for t in targets if t.section == "shapes"]
    # per seed only the targets' figures (a seed's own results.json, beside its report, holds the rest)
    bases = {t.figure[: -len("_worst")] for t in mine if t.figure.endswith("_worst")}
    agg = _aggregate_seeds({s: {k: v for k, v in r.items() if k in bases} for s, r in per.items()}, targets, "shapes")
    out = {**first, **agg}
    sec = report / "shapes"
    lines = ["", "## Every seed: the targets judged on the worst",
             "",
             f"Seed {rp.circling_seed} above (the structural parameters were chosen on seeds 1 and 2)"
             + (f"; held out: {', '.join(f'seed {s} (`heldout/seed{s}/shapes/report.md`)' for s in held)}"
                if held else "; no seed held out in this profile") + ".", "",
             "| target | " + " | ".join(f"seed {s}" for s in per) + " | worst | met |",
             "|---|" + "---|" * (len(per) + 2)]
    for t in mine:
        base = t.figure[: -len("_worst")] if t.figure.endswith("_worst") else t.figure
        v, ok = t.judge(out)
        lines.append(f"| {t.what} | " + " | ".join(_fmt(per[s].get(base)) for s in per)
                     + f" | {_fmt(v)} | {'–' if ok is None else ('yes' if ok else '**no**')} |")
    body = (sec / "report.md").read_text()
    with atomic_path(sec / "report.md") as tmp:
        tmp.write_text(body.rstrip("\n") + "\n" + "\n".join(lines) + "\n")
    write_results_json(sec / "results.json", out)
    return out


def run_actions(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    from .evaluate import SECTIONS

    folder = logs / ("babbling" + (f"_{rp.babbling_duration:g}s" if rp.babbling_duration else ""))
    return SECTIONS["actions"](folder, report, force=force, seeds=rp.babbling_seeds,
                               duration=rp.babbling_duration or None, workers=rp.workers)


def run_tasks(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    from .evaluate import SECTIONS

    return SECTIONS["tasks"](report, report, runs=rp.task_runs, workers=rp.workers, force=force)


def _check_real_data() -> None:
    """Before anything runs: a real-data folder given ($OPAL_REAL_DATA) that is not there, or a default
    path that is a file, is bad input (a missing default is not: the section is skipped)."""
    from .evaluate_real import DEFAULT_DATA

    if os.environ.get("OPAL_REAL_DATA") and not DEFAULT_DATA.is_dir():
        what = "a file, not a folder" if DEFAULT_DATA.exists() else "no such folder"
        raise InputError(f"$OPAL_REAL_DATA = {DEFAULT_DATA}: {what} (the real section's data; unset it to skip "
                         "the section)")
    if DEFAULT_DATA.exists() and not DEFAULT_DATA.is_dir():
        raise InputError(f"{DEFAULT_DATA}: a file, not a folder (the real section reads the real-data folder; "
                         "set $OPAL_REAL_DATA to it)")


def run_real(report: Path, logs: Path, rp: ReproParams, force: bool, targets: list[Target]) -> dict[str, Any]:
    from .evaluate import SECTIONS

    from .evaluate_real import DEFAULT_DATA

    if not os.environ.get("OPAL_REAL_DATA") and not DEFAULT_DATA.exists():
        raise SectionSkipped(f"no real-data folder at {DEFAULT_DATA} (set $OPAL_REAL_DATA to it, or run "
                             "`opal evaluate real DIR`)")
    return SECTIONS["real"](DEFAULT_DATA, report, force=force, parts=rp.real_parts)


RUNNERS = {"discovery": run_discovery, "classes": run_classes, "shapes": run_shapes, "actions": run_actions,
           "tasks": run_tasks, "real": run_real}


# ---------------------------------------------------------------------------------------------
# the report

def _fmt(v: Any) -> str:
    if v is None or v == "":
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


_LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s]+)(\))")


def _relink(md: str, prefix: str) -> str:
    """Relative links and images of a section's report, made relative to the report folder."""
    def fix(m: re.Match[str]) -> str:
        target = m.group(2)
        if re.match(r"^[a-z]+:|^/|^#", target):
            return m.group(0)
        return f"{m.group(1)}{prefix}/{target}{m.group(3)}"
    return _LINK.sub(fix, md)


def _demote(md: str) -> str:
    """Headings one level down (a section's report becomes a part of the index)."""
    return re.sub(r"^(#+) ", lambda m: "#" + m.group(1) + " ", md, flags=re.M)


def _write_section(sec: Path, results: dict[str, Any], lines: list[str], force: bool) -> None:
    make_folder(sec)
    check_destination(sec / "report.md", force)
    with atomic_path(sec / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    write_results_json(sec / "results.json", results)


def environment(rp: ReproParams, profile: str) -> dict[str, Any]:
    """opal's version and commit, Python, key packages, the machine."""
    from importlib import metadata

    env: dict[str, Any] = {"opal_version": OPAL_VERSION, "profile": profile, "python": sys.version.split()[0],
                           "platform": platform.platform(), "machine": platform.machine(),
                           "cpus": os.cpu_count() or 0}
    env["commit"] = "unknown"       # an installed wheel: no checkout (nor some other repository's commit)
    if (ROOT / ".git").exists():
        try:
            env["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                           text=True, timeout=5).stdout.strip() or "unknown"
        except (OSError, subprocess.SubprocessError):
            pass
    for pkg in ("numpy", "scipy", "pyarrow", "pymunk", "mcap", "motmetrics", "dask", "distributed"):
        try:
            env[f"package.{pkg}"] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            env[f"package.{pkg}"] = "not installed"
    try:
        with open("/proc/meminfo") as fh:
            env["memory_gb"] = round(int(fh.readline().split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return env


@dataclass
class SectionOutcome:
    name: str
    results: dict[str, Any] = dc_field(default_factory=dict)
    seconds: float = 0.0
    error: str | None = None
    skipped: str | None = None  # why the section did not run (SectionSkipped): its targets not measured
    warnings: list[str] = dc_field(default_factory=list)

    @property
    def not_run(self) -> tuple[str, str] | None:
        """``("error", why)`` or ``("skipped", why)`` when the section gave no figures, else None."""
        if self.error:
            return "error", self.error
        if self.skipped:
            return "skipped", self.skipped
        return None


def _figures(sec: Path, body: str) -> list[str]:
    """PNG figures of a section folder that its report does not show already."""
    shown = set(re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", body))
    return [p.name for p in sorted(sec.glob("*.png")) if p.name not in shown]


def write_index(report: Path, outcomes: list[SectionOutcome], targets: list[Target], env: dict[str, Any],
                rp: ReproParams, seconds: float, profile: str) -> dict[str, Any]:
    """``index.md``, ``index.html`` and ``results.json`` of the whole reproduction."""
    from .pipeline import load_run_params, params_fingerprint

    flat: dict[str, Any] = {"profile": profile, "seconds_total": seconds}
    for k, v in to_dict(rp).items():
        flat[f"repro.{k}"] = ",".join(map(str, v)) if isinstance(v, list) else v
    rows: list[tuple[str, str, float | None, bool | None, tuple[str, str] | None]] = []  # ..., not_run
    for o in outcomes:
        for k, v in flat_results(o.results).items():
            if isinstance(v, (int, float, str, bool)) or v is None:
                flat[f"{o.name}.{k}"] = v
        flat[f"{o.name}.section_seconds"] = o.seconds
        flat[f"{o.name}.section_skipped"] = int(o.skipped is not None)
        flat[f"{o.name}.section_failed"] = int(o.error is not None)
        for t in (t for t in targets if t.section == o.name):
            v, ok = t.judge(o.results) if o.not_run is None else (None, None)
            rows.append((o.name, t.what, v, ok, o.not_run))
            flat[f"target.{o.name}.{t.figure}"] = None if ok is None else int(ok)
    failed_sections = [o.name for o in outcomes if o.error]
    skipped_sections = [o.name for o in outcomes if o.skipped]
    left_out = [s for s in SECTION_ORDER if s not in {o.name for o in outcomes}]
    complete = not (failed_sections or skipped_sections or left_out)
    flat.update({"complete": int(complete), "sections_failed": len(failed_sections),
                 "sections_skipped": len(skipped_sections), "sections_not_run": len(left_out)})
    limit = TIME_TARGETS[profile] if profile in TIME_TARGETS else math.inf
    # the time of the whole reproduction: not measured by a run that left sections out or lost some
    ok_time = (seconds <= limit) if complete else None
    rows.append(("reproduction", f"the {profile} reproduction within {limit / 60:.0f} minutes",
                 seconds if complete else None, ok_time, None))
    flat["target.reproduction.seconds_total"] = None if ok_time is None else int(ok_time)
    met = sum(1 for r in rows if r[3] is True)
    failed = sum(1 for r in rows if r[3] is False)
    unknown = sum(1 for r in rows if r[3] is None)
    flat.update({"targets_met": met, "targets_not_met": failed, "targets_unknown": unknown})

    L = [f"# opal: reproduction of the thesis ({profile})", "",
         f"opal {env['opal_version']} (commit {env.get('commit', '?')}), "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
         f"{seconds / 60:.1f} minutes on {env['cpus']} CPUs. Every figure below was measured by this run; the "
         "thesis's numbers appear only as reference columns inside the sections.", "",
         f"**Targets: {met} met, {failed} not met, {unknown} not measured** (of {len(rows)}).", "",
         *([] if complete else [
             "**This reproduction is incomplete**: " + "; ".join(part for part in (
                 f"failed: {', '.join(failed_sections)}" if failed_sections else "",
                 f"skipped: {', '.join(skipped_sections)}" if skipped_sections else "",
                 f"not run: {', '.join(left_out)}" if left_out else "") if part)
             + ". Its targets there are not measured, nor is the reproduction's time.", ""]),
         "## Summary of targets", "", "| section | target | measured | met |", "|---|---|---|---|"]
    for sec, what, v, ok, not_run in rows:
        if not_run is None:
            measured, mark = _fmt(v), "yes" if ok else ("**no**" if ok is False else "–")
        else:  # the error as such; a skip says so
            why = not_run[1] if not_run[0] == "error" else f"skipped: {not_run[1]}"
            measured, mark = why.replace("|", "/"), not_run[0]
        L.append(f"| {sec} | {what} | {measured} | {mark} |")
    L += ["", "## Sections", "", "| section | time (s) | status |", "|---|---|---|"]
    for o in outcomes:
        status = "done" if o.not_run is None else f"{o.not_run[0]}: {o.not_run[1]}".replace("|", "/")
        L.append(f"| [{o.name}](#{o.name}) | {o.seconds:.0f} | {status} |")
    L += ["", "## Environment", "", "| | |", "|---|---|"]
    L += [f"| {k} | {v} |" for k, v in env.items()]
    L += ["", "### What was run", "", "| | |", "|---|---|"]
    L += [f"| `{k}` | {', '.join(map(str, v)) if isinstance(v, (list, tuple)) else v} |"
          for k, v in to_dict(rp).items()]
    L += ["", "### Parameters (defaults of every stage, unless a section says otherwise)", ""]
    for table, values in params_fingerprint(load_run_params()).items():
        L.append(f"- `[{table}]` " + ", ".join(f"{k} = {v}" for k, v in values.items()))
    for o in outcomes:
        L += ["", f"<a id=\"{o.name}\"></a>", ""]
        sec = report / o.name
        if o.error:
            L += [f"## {o.name}", "", f"This section failed: {o.error}"]
            continue
        if o.skipped:
            L += [f"## {o.name}", "", f"This section was skipped: {o.skipped}. Its targets are not measured."]
            continue
        body = (sec / "report.md").read_text() if (sec / "report.md").exists() else f"## {o.name}\n\n(no report)"
        L.append(_demote(_relink(body, o.name)))
        if o.warnings:
            L += ["", f"Warnings raised while {o.name} ran:", ""] + [f"- {w}" for w in o.warnings]
        figs = _figures(sec, body)
        if figs:
            L += ["", f"### Figures of {o.name}", ""] + [f"![{f}]({o.name}/{f})" for f in figs]
    md = "\n".join(L) + "\n"
    with renamed_together():            # the index and its figures: all of this run's, or the last's
        with atomic_path(report / "index.md") as tmp:
            tmp.write_text(md)
        with atomic_path(report / "index.html") as tmp:
            tmp.write_text(to_html(md, report, title=f"opal reproduction ({profile})"))
        write_results_json(report / "results.json", flat)
    return flat


_CSS = """body{font-family:system-ui,sans-serif;max-width:70em;margin:2em auto;padding:0 1em;line-height:1.4}
table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #ccc;padding:.2em .5em}
th{background:#f3f3f3}img{max-width:100%}code{background:#f6f6f6;padding:0 .2em}"""


def to_html(md: str, base: Path, title: str = "opal") -> str:
    """One self-contained HTML page of a Markdown report: images become data URIs."""
    from markdown_it import MarkdownIt

    def embed(m: re.Match[str]) -> str:
        target = m.group(2)
        p = base / target
        if m.group(1).startswith("!") and p.suffix.lower() == ".png" and p.exists():
            return f"{m.group(1)}data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}{m.group(3)}"
        return m.group(0)

    body = MarkdownIt("commonmark", {"html": True}).enable("table").render(_LINK.sub(embed, md))
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title>"
            f"<style>{_CSS}</style></head><body>\n{body}</body></html>\n")


INDEX_FILES = ("index.md", "index.html", "results.json")


def reproduce(report: str | Path, profile: str = "full", *, sections: tuple[str, ...] = SECTION_ORDER,
              force: bool = False, overrides: dict[str, Any] | None = None,
              on_section: Any = None) -> tuple[dict[str, Any], list[SectionOutcome]]:
    """Run the reproduction into ``report`` (see the module docstring). ``overrides`` replace
    fields of the profile's :class:`ReproParams`."""
    if profile not in PROFILES:
        raise ParameterError(f"unknown profile {profile!r}; valid: {', '.join(PROFILES)}")
    unknown = [s for s in sections if s not in RUNNERS]
    if unknown:
        raise ParameterError(f"unknown section(s) {', '.join(unknown)}; valid: {', '.join(RUNNERS)}")
    if not sections:
        raise ParameterError(f"no sections to run; valid: {', '.join(RUNNERS)}")
    twice = sorted({s for s in sections if sections.count(s) > 1})
    if twice:
        raise ParameterError(f"section(s) {', '.join(twice)} given twice")
    rp = replace(PROFILES[profile], **(overrides or {}))
    if "real" in sections:
        _check_real_data()
    report = Path(report)
    if (report / "index.md").exists() and not force:
        raise OpalError(f"{report / 'index.md'}: already exists (use --force to overwrite)")
    if not force:
        # a section folder with no index beside it: a run that was cut short or failed (each section
        # refuses its earlier outputs without --force, so this one would fail there, after the others)
        for name in sections:
            if (report / name).is_dir() and any((report / name).iterdir()):
                raise OpalError(f"{report / name}: holds this section from an earlier run, and {report} has no "
                                "index.md (the last run there did not finish); use --force to replace it")
    make_folder(report)
    if force:
        # the earlier index goes before any section is redone: cut short, this run leaves no index
        # that claims the earlier figures beside sections already replaced
        for name in INDEX_FILES:
            (report / name).unlink(missing_ok=True)
    targets = load_targets()
    logs = report / "logs"
    t0 = time.perf_counter()
    outcomes = []
    for name in sections:
        if on_section is not None:
            on_section(name, None)
        t1 = time.perf_counter()
        o = SectionOutcome(name)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                o.results = RUNNERS[name](report, logs, rp, force, targets)
        except SectionSkipped as why:
            o.skipped = str(why)
        except OpalError as err:
            o.error = str(err)
        o.warnings = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
        o.seconds = time.perf_counter() - t1
        outcomes.append(o)
        if on_section is not None:
            on_section(name, o)
    flat = write_index(report, outcomes, targets, environment(rp, profile), rp, time.perf_counter() - t0, profile)
    return flat, outcomes
