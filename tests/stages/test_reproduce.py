"""The whole-reproduction report: targets, the index, the self-contained page."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages import reproduce as rp
from stages.errors import OpalError, ParameterError

runner = CliRunner()


def test_targets_file_is_complete_and_judges_each_comparison():
    targets = rp.load_targets()
    sections = {t.section for t in targets}
    assert sections == set(rp.SECTION_ORDER)
    assert all(t.what and t.figure for t in targets)
    t = rp.Target("x", "f", "within", 12.0, "near 12", tolerance=0.25)
    assert t.judge({"f": 14.9}) == (14.9, True) and t.judge({"f": 15.1}) == (15.1, False)
    assert rp.Target("x", "f", "<=", 0.0, "none").judge({"f": 0}) == (0.0, True)
    assert rp.Target("x", "f", ">=", 1, "yes").judge({"f": True}) == (1.0, True)
    assert rp.Target("x", "f", "<", 1, "").judge({"f": float("nan")}) == (None, None)
    assert rp.Target("x", "f", "<", 1, "").judge({}) == (None, None)


def test_worst_seed_aggregation_follows_the_comparison():
    targets = [rp.Target("d", "mota_worst", ">=", 0.85, ""), rp.Target("d", "fdr_worst", "<=", 0.01, "")]
    agg = rp._aggregate_seeds({1: {"mota": 0.9, "fdr": 0.001}, 2: {"mota": 0.8, "fdr": 0.02}}, targets, "d")
    assert agg["mota_worst"] == 0.8 and agg["fdr_worst"] == 0.02
    assert agg["mota_seed2"] == 0.8 and agg["mota_mean"] == pytest.approx(0.85)


def test_shapes_targets_are_judged_on_the_worst_of_every_circling_seed(tmp_path: Path, monkeypatch):
    """The named seed's figures keep their names; each held-out seed runs first, into
    shapes/heldout/seedN, and a target is judged on the worst seed (here seed 3's Table 5.2)."""
    from stages import evaluate

    ran: list[tuple[str, Path]] = []

    def fake_shapes(log: Path, out: Path, force: bool = False) -> dict:
        seed = int(log.stem.split("seed")[1])
        ran.append((log.name, Path(out)))
        res = {"seed": seed, "max_exterior_error_m": 0.005 + 0.001 * seed,
               "table_5_2_separable_except_bins": int(seed != 3), "nn_accuracy_fc_aligned": 0.99, "models.x.e": 1.0}
        (Path(out) / "shapes").mkdir(parents=True, exist_ok=True)
        (Path(out) / "shapes" / "report.md").write_text(f"# Shapes, seed {seed}\n")
        return res

    monkeypatch.setitem(evaluate.SECTIONS, "shapes", fake_shapes)
    monkeypatch.setattr(rp, "simulate_log",
                        lambda scenario, seed, logs, duration=0.0: logs / f"{scenario}_seed{seed}.mcap")
    targets = [t for t in rp.load_targets() if t.section == "shapes"]
    params = rp.ReproParams(circling_seed=1, circling_heldout_seeds=(3, 4, 1))
    out = rp.run_shapes(tmp_path, tmp_path / "logs", params, False, targets)
    assert ran == [("circling_seed3.mcap", tmp_path / "shapes" / "heldout" / "seed3"),
                   ("circling_seed4.mcap", tmp_path / "shapes" / "heldout" / "seed4"),
                   ("circling_seed1.mcap", tmp_path)]
    assert out["seed"] == 1 and out["max_exterior_error_m"] == pytest.approx(0.006) and out["seeds"] == "1,3,4"
    assert out["max_exterior_error_m_worst"] == out["max_exterior_error_m_seed4"] == pytest.approx(0.009)
    assert out["table_5_2_separable_except_bins_worst"] == 0 and out["nn_accuracy_fc_aligned_worst"] == 0.99
    assert "models.x.e_seed3" not in out                     # a seed's other figures stay in its own results.json
    verdict = {t.figure: t.judge(out)[1] for t in targets}
    assert verdict["max_exterior_error_m_worst"] is True and verdict["table_5_2_separable_except_bins_worst"] is False
    assert verdict["max_exterior_error_no_rejection_m_worst"] is None            # not given: not measured
    assert json.loads((tmp_path / "shapes" / "results.json").read_text()) == out
    md = (tmp_path / "shapes" / "report.md").read_text()
    assert md.startswith("# Shapes, seed 1\n") and "held out: seed 3 (`heldout/seed3/shapes/report.md`), seed 4" in md
    assert re.search(r"^\| Table 5\.2[^|]*\| 1 \| 0 \| 1 \| 0 \| \*\*no\*\* \|$", md, re.M), md


def test_one_log_of_a_section_is_judged_on_its_own_figures():
    """`opal evaluate shapes LOG` judges targets.toml's shapes targets, which take the worst of the
    reproduction's seeds (FIGURE_worst), on the one log's FIGURE; they read as not measured before."""
    got = {what: (v, ok) for what, v, ok in rp.section_status("shapes", {"max_exterior_error_m": 0.005,
                                                                         "perimeter_sigma_max_cm": 3.0})}
    targets = {t.figure: t.what for t in rp.load_targets() if t.section == "shapes"}
    assert got[targets["max_exterior_error_m_worst"]] == (0.005, True)
    assert got[targets["perimeter_sigma_max_cm_worst"]] == (3.0, False)
    assert got[targets["nn_accuracy_fc_aligned_worst"]] == (None, None)
    # a reproduction's results, which hold FIGURE_worst, are judged on it
    both = {"max_exterior_error_m": 0.005, "max_exterior_error_m_worst": 0.02}
    assert dict((w, ok) for w, _, ok in rp.section_status("shapes", both))[targets["max_exterior_error_m_worst"]] \
        is False


def test_links_of_a_section_are_rebased_and_headings_demoted():
    md = "# T\n\n![a](fig.png) [b](http://x/y.png) ![c](/abs.png)\n## U"
    out = rp._demote(rp._relink(md, "shapes"))
    assert "![a](shapes/fig.png)" in out and "(http://x/y.png)" in out and "(/abs.png)" in out
    assert out.startswith("## T") and "### U" in out


def test_html_page_embeds_its_figures(tmp_path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (tmp_path / "s").mkdir()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    fig.savefig(tmp_path / "s" / "f.png")
    html = rp.to_html("# R\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![f](s/f.png)\n", tmp_path)
    assert "<table>" in html and "<td>1</td>" in html
    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) == 1 and srcs[0].startswith("data:image/png;base64,")


def test_quick_reproduction_of_one_section_writes_index_page_and_flat_results(tmp_path: Path):
    report = tmp_path / "report"
    flat, outcomes = rp.reproduce(report, "quick", sections=("discovery",), overrides={"discovery_duration": 60.0})
    assert [o.error for o in outcomes] == [None]
    for name in ("index.md", "index.html", "results.json", "discovery/report.md", "discovery/results.json"):
        assert (report / name).exists(), name
    res = json.loads((report / "results.json").read_text())
    assert res["profile"] == "quick" and res["repro.discovery_seeds"] == "1"
    assert res["target.discovery.false_dynamic_rate_worst"] in (0, 1)
    assert isinstance(res["discovery.mota_worst"], float)
    md = (report / "index.md").read_text()
    assert "## Summary of targets" in md and "| discovery | MOTA ≥ 0.85" in md
    assert "opal_version" in md and "[discovery]" in md  # environment and parameters
    assert res["targets_met"] + res["targets_not_met"] + res["targets_unknown"] == md.count("\n| discovery |") + 1
    with pytest.raises(OpalError, match="already exists"):
        rp.reproduce(report, "quick", sections=("discovery",), overrides={"discovery_duration": 60.0})


def test_reproduction_bad_input(tmp_path: Path):
    with pytest.raises(ParameterError, match="unknown profile"):
        rp.reproduce(tmp_path, "huge")
    with pytest.raises(ParameterError, match="unknown section"):
        rp.reproduce(tmp_path, "quick", sections=("shapez",))
    r = runner.invoke(app, ["evaluate", "--quick", "--sections", "nope", "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "unknown section" in r.output and "Traceback" not in r.output
    for given, line in ((",", "no sections to run; valid: "), ("", "no sections to run"),
                        ("tasks,real,tasks", "section(s) tasks given twice")):
        r = runner.invoke(app, ["evaluate", "--quick", "--sections", given, "--out", str(tmp_path / "r")])
        assert r.exit_code == 2 and line in r.output and r.output.count("\n") == 1, (given, r.output)
    assert not (tmp_path / "r").exists()
    r = runner.invoke(app, ["evaluate", "discovery"])
    assert r.exit_code == 2 and "needs a LOG_OR_DIR" in r.output


def test_repro_params_check_every_seed():
    from stages.reproduce import ReproParams

    with pytest.raises(ParameterError, match=r"ReproParams.babbling_seeds = -2 is below its minimum 0"):
        ReproParams(babbling_seeds=(1, -2))


def test_within_is_inclusive_and_relative_to_the_size_of_the_threshold():
    # |15 − 12| = 3 = 0.25 × 12: on the bound is within; a negative threshold's band is 0.5 × |−2| = 1
    assert rp.Target("x", "f", "within", 12.0, "", tolerance=0.25).judge({"f": 15.0}) == (15.0, True)
    t = rp.Target("x", "f", "within", -2.0, "", tolerance=0.5)
    assert t.judge({"f": -2.5}) == (-2.5, True) and t.judge({"f": -3.5}) == (-3.5, False)


def test_worst_seed_of_a_strict_comparison_and_seeds_that_did_not_measure():
    # ">" is judged on the smallest seed like ">="; a seed whose figure is NaN (e.g. no real merge in
    # it) is left out of the worst and the mean instead of making them NaN
    targets = [rp.Target("d", "p_worst", ">", 0.5, ""), rp.Target("d", "q_worst", "<=", 0.3, "")]
    agg = rp._aggregate_seeds({1: {"p": 0.9, "q": float("nan")}, 2: {"p": 0.6, "q": 0.2}}, targets, "d")
    assert agg["p_worst"] == 0.6 and agg["q_worst"] == 0.2 and agg["q_mean"] == 0.2


def test_discovery_shares_of_real_merges_found_are_unmeasured_without_any():
    extra = rp._discovery_extra({"merges_true": 0, "merges_true_found": 0, "splits_true": 2, "splits_true_found": 1})
    assert math.isnan(extra["merges_found_share"]) and extra["splits_found_share"] == 0.5


def test_targets_file_agrees_with_the_sections_own_targets():
    # `opal evaluate SECTION` judges the section's own list; the reproduction judges targets.toml:
    # the same figures, comparisons and thresholds (discovery's and shapes' over the worst seed)
    from stages.evaluate import TARGETS as DISCOVERY
    from stages.evaluate_classes import TARGETS as CLASSES
    from stages.evaluate_shapes import SHAPES_TARGETS

    file = {(t.section, t.figure): (t.op, t.threshold) for t in rp.load_targets()}
    for sec, own, suffix in (("discovery", DISCOVERY, "_worst"), ("classes", CLASSES, ""),
                             ("shapes", SHAPES_TARGETS, "_worst")):
        for fig, op, thr, _ in own:
            assert file[(sec, fig + suffix)] == (op, pytest.approx(thr)), (sec, fig)
    assert file[("discovery", "merges_found_share_worst")] == file[("discovery", "splits_found_share_worst")] == \
        (">=", 1.0)


def test_index_counts_targets_met_not_met_and_not_measured(tmp_path: Path):
    """Hand-built outcomes: recall 0.95 ≥ 0.9 met, identical 0 ≥ 1 not met, a figure the section did
    not give and a section that failed: not measured; the quick profile's 10 minutes met in 30 s."""
    targets = [rp.Target("real", "positive1_recall", ">=", 0.9, "recall"),
               rp.Target("real", "demo_tables_identical", ">=", 1, "identical"),
               rp.Target("real", "absent", ">=", 1, "absent"), rp.Target("tasks", "wall_s", "<=", 600, "tasks time")]
    outcomes = [rp.SectionOutcome("real", {"positive1_recall": 0.95, "demo_tables_identical": 0}),
                rp.SectionOutcome("tasks", error="boom | bad")]
    env = {"opal_version": "0", "cpus": 1}
    flat = rp.write_index(tmp_path, outcomes, targets, env, rp.PROFILES["quick"], 30.0, "quick")
    assert (flat["targets_met"], flat["targets_not_met"], flat["targets_unknown"]) == (1, 1, 3)
    assert flat["target.real.positive1_recall"] == 1 and flat["target.real.demo_tables_identical"] == 0
    assert flat["target.real.absent"] is None and flat["target.tasks.wall_s"] is None
    # a run that lost a section and left the others out: not complete, so its time is not measured
    # (it was 'met' in 30 s, the time of two sections, one of them failed)
    assert flat["target.reproduction.seconds_total"] is None
    assert (flat["complete"], flat["sections_failed"], flat["tasks.section_failed"], flat["real.section_failed"]) == \
        (0, 1, 1, 0)
    assert flat["sections_not_run"] == len(rp.SECTION_ORDER) - 2
    md = (tmp_path / "index.md").read_text()
    assert "| tasks | tasks time | boom / bad | error |" in md and "| real | identical | 0 | **no** |" in md
    assert "**This reproduction is incomplete**: failed: tasks; not run: " in md
    every = [rp.SectionOutcome(n) for n in rp.SECTION_ORDER]
    flat = rp.write_index(tmp_path, every, [], env, rp.PROFILES["quick"], 30.0, "quick")
    assert flat["complete"] == 1 and flat["target.reproduction.seconds_total"] == 1
    assert "This reproduction is incomplete" not in (tmp_path / "index.md").read_text()
    flat = rp.write_index(tmp_path, every, [], env, rp.PROFILES["quick"], 601.0, "quick")
    assert flat["target.reproduction.seconds_total"] == 0 and flat["targets_not_met"] == 1


def test_index_reports_a_skipped_section_and_leaves_its_targets_unmeasured(tmp_path: Path):
    targets = [rp.Target("real", "positive1_recall", ">=", 0.9, "recall")]
    outcomes = [rp.SectionOutcome("real", skipped="no real-data folder at /x | y")]
    env = {"opal_version": "0", "cpus": 1}
    flat = rp.write_index(tmp_path, outcomes, targets, env, rp.PROFILES["quick"], 30.0, "quick")
    assert flat["target.real.positive1_recall"] is None and flat["real.section_skipped"] == 1
    assert (flat["targets_met"], flat["targets_not_met"], flat["targets_unknown"]) == (0, 0, 2)
    md = (tmp_path / "index.md").read_text()
    assert "| real | recall | skipped: no real-data folder at /x / y | skipped |" in md
    assert "| [real](#real) | 0 | skipped: no real-data folder at /x / y |" in md
    assert "This section was skipped: no real-data folder at /x | y. Its targets are not measured." in md


def test_the_reproduction_skips_the_real_section_without_a_real_data_folder(tmp_path: Path, monkeypatch):
    """An installed opal, or a clone without the shared folder beside it, and no $OPAL_REAL_DATA: the
    real section is skipped with a line saying why, the command succeeds. With $OPAL_REAL_DATA set to a
    missing folder it is refused instead (test_evaluate_real)."""
    from stages import evaluate_real as er

    missing = tmp_path / "shared" / "data" / "real"
    monkeypatch.delenv("OPAL_REAL_DATA", raising=False)
    monkeypatch.setattr(er, "DEFAULT_DATA", missing)
    r = runner.invoke(app, ["evaluate", "--quick", "--sections", "real", "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    assert (f"real: skipped: no real-data folder at {missing} (set $OPAL_REAL_DATA to it, or run "
            "`opal evaluate real DIR`)") in r.output
    assert r.output.rstrip().endswith("; real skipped") and "Traceback" not in r.output
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["real.section_skipped"] == 1 and res["target.real.positive1_recall"] is None
    assert not (tmp_path / "r" / "real").exists()
    # a data path that exists but is no folder is an error, not a reason to skip
    missing.parent.mkdir(parents=True)
    missing.write_text("")
    r = runner.invoke(app, ["evaluate", "--quick", "--sections", "real", "--out", str(tmp_path / "r2")])
    assert r.exit_code == 2 and r.output == (f"opal: error: {missing}: a file, not a folder (the real section reads "
                                             "the real-data folder; set $OPAL_REAL_DATA to it)\n")
    assert not (tmp_path / "r2").exists()


def test_a_forced_run_cut_short_leaves_no_earlier_index_and_an_unfinished_one_is_refused(tmp_path: Path,
                                                                                       monkeypatch):
    """Ctrl-C in a --force re-run left the earlier index (its figures) beside sections already
    redone; a re-run without --force then ran every other section before failing on the first's
    earlier outputs, and wrote an index for that failed run."""
    report = tmp_path / "r"
    report.mkdir()
    for name in rp.INDEX_FILES:
        (report / name).write_text("an earlier run's")
    ran: list[str] = []

    def cut(report: Path, logs: Path, rp_: object, force: bool, targets: object) -> dict:
        (report / "discovery").mkdir(exist_ok=True)
        (report / "discovery" / "results.json").write_text("{}")
        raise KeyboardInterrupt

    def other(report: Path, logs: Path, rp_: object, force: bool, targets: object) -> dict:
        ran.append("classes")
        return {}

    monkeypatch.setitem(rp.RUNNERS, "discovery", cut)
    monkeypatch.setitem(rp.RUNNERS, "classes", other)
    with pytest.raises(KeyboardInterrupt):
        rp.reproduce(report, "quick", sections=("discovery", "classes"), force=True)
    assert not any((report / name).exists() for name in rp.INDEX_FILES)
    with pytest.raises(OpalError, match=rf"^{report / 'discovery'}: holds this section from an earlier run, and "
                                        rf"{report} has no index.md \(the last run there did not finish\); use "
                                        r"--force to replace it$"):
        rp.reproduce(report, "quick", sections=("classes", "discovery"))
    assert ran == [] and not (report / "index.md").exists()
