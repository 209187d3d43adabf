"""The whole-reproduction report: targets, the index, the self-contained page."""

from __future__ import annotations

import json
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
