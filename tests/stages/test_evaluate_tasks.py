"""The tasks section of ``opal evaluate`` (thesis §6.7, Tables 6.1–6.2): a small run end to end and
the bad-input rows."""

from __future__ import annotations

import json

import pytest

import stages.evaluate  # noqa: F401  (registers the sections)
from stages import evaluate_tasks as et


def test_tasks_section_writes_tables_and_mcap(tmp_path):
    res = et.evaluate_tasks(tmp_path, runs=1, laws=("closed",), tasks=("face",), workers=1)
    sec = tmp_path / "tasks"
    assert res["face_successes_closed"] == 1
    assert res["face_error_mean_deg_closed"] < 10.0
    assert 0.0 < res["face_time_mean_s_closed"] < 8.0
    report = (sec / "report.md").read_text()
    assert "## Table 6.1" in report and "## Table 6.2" in report and "| face | closed |" in report
    assert "4.38" in report                                   # the thesis's figure beside ours
    flat = json.loads((sec / "results.json").read_text())
    assert flat["face_successes_closed"] == 1 and flat["face_failures_closed"] == 0   # counts, not text
    assert {k for k, v in flat.items() if not isinstance(v, (int, float))} <= {"scenario", "actions"}
    assert (sec / "face_closed_0.mcap").stat().st_size > 1000
    from stages.errors import OutputError

    with pytest.raises(OutputError, match=r"tasks/results\.json: already exists \(use --force to overwrite\)"):
        et.evaluate_tasks(tmp_path, runs=1, laws=("closed",), tasks=("face",), workers=1)


def test_bad_goals_are_recorded_as_failures_with_their_reason(monkeypatch):
    """A goal on a percept no action controls and an unreachable goal give a failed row with the
    reason, not an exception or a hang."""
    monkeypatch.setitem(et.TASK_GOALS, "uncontrolled", "heading<0.5")
    monkeypatch.setitem(et.TASK_GOALS, "unreachable", "norm(location-(8,2))<0.15")
    row = et._task_run(("uncontrolled", "constant", 0, 0.0, None, None))
    assert row["success"] is False and "no action controls" in row["reason"]
    row = et._task_run(("unreachable", "closed", 0, 0.0, None, None))
    assert row["success"] is False and "unreachable" in row["reason"]
    assert row["time_s"] < 1.0


def test_force_rewrites_the_report_and_the_run_logs(tmp_path):
    et.evaluate_tasks(tmp_path, runs=1, laws=("constant",), tasks=("face",), workers=1)
    sec = tmp_path / "tasks"
    first = {n: (sec / n).read_bytes() for n in ("report.md", "results.json", "face_constant_0.mcap")}
    # stale files in their place: --force must write every one anew
    (sec / "report.md").write_text("stale")
    (sec / "results.json").write_text("{}")
    (sec / "face_constant_0.mcap").write_bytes(b"stale")
    res = et.evaluate_tasks(tmp_path, runs=1, laws=("constant",), tasks=("face",), workers=1, force=True)
    assert res["face_successes_constant"] == 1
    assert (sec / "report.md").read_text().startswith("# Tasks evaluation") and "| face | constant |" in \
        (sec / "report.md").read_text()
    assert json.loads((sec / "results.json").read_text())["face_successes_constant"] == 1
    mcap = (sec / "face_constant_0.mcap").read_bytes()
    assert mcap[:8] == b"\x89MCAP0\r\n" and len(mcap) > 1000
    # the run is deterministic: the rewritten log is the first one, byte for byte
    assert mcap == first["face_constant_0.mcap"]


def test_runs_turn_the_object_through_a_half_turn(tmp_path, monkeypatch):
    """Run k turns the object by π·k/runs: a rectangle repeats every half turn, so the runs spread
    over all its distinct placements (a quarter turn covered only half of them)."""
    import math

    seen = []

    def fake(job):
        task, law, k, theta, mcap, actions = job
        seen.append(theta)
        return {"task": task, "law": law, "run": k, "theta": theta, "success": True, "reason": "",
                "time_s": 1.0, "search_s": 0.0, "searches": 0, "localise_s": 0.0, "accuracy_robot": 0.0,
                "accuracy_true": 0.0, "trajectory": None}

    monkeypatch.setattr(et, "_task_run", fake)
    et.evaluate_tasks(tmp_path, runs=4, laws=("closed",), tasks=("move",), workers=1, record=False)
    assert sorted(seen) == pytest.approx([0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4])
    assert "turned by k·45°" in (tmp_path / "tasks" / "report.md").read_text()


def test_learned_actions_are_checked_before_the_report_folder_is_made(tmp_path):
    from stages.errors import InputError

    with pytest.raises(InputError, match="missing.json: no such file"):
        et.evaluate_tasks(tmp_path / "missing.json", tmp_path / "r", runs=1, workers=1)
    bad = tmp_path / "bad.json"
    bad.write_text('{"x": 1}')
    with pytest.raises(InputError, match="bad.json: not an actions file"):
        et.evaluate_tasks(bad, tmp_path / "r", runs=1, workers=1)
    none = tmp_path / "none.json"
    none.write_text('{"format": "opal.actions/1", "actions": []}')
    with pytest.raises(InputError, match="none.json: no actions in it, so no task can be planned"):
        et.evaluate_tasks(none, tmp_path / "r", runs=1, workers=1)
    assert not (tmp_path / "r").exists()


def test_a_log_is_refused_the_tasks_section_reads_none(tmp_path):
    from typer.testing import CliRunner

    from opal_cli.main import app

    log = tmp_path / "run.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")
    r = CliRunner().invoke(app, ["evaluate", "tasks", str(log)])
    assert r.exit_code == 2 and "run.mcap: a file, not a report folder or an actions.json" in r.output
    assert "Traceback" not in r.output and sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
