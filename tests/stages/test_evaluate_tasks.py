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
    # σ is the sample standard deviation: of one run, not measured (null), not 0
    assert all(flat[k] is None for k in flat if "_std_" in k)
    assert {k for k, v in flat.items() if not isinstance(v, (int, float)) and not k.startswith("params.")
            and "_std_" not in k} <= {"scenario", "actions"}
    # the time to rest comes after 'goal achieved' (the queued turn still runs); the goal was true then or not
    assert flat["face_time_rest_mean_s_closed"] > flat["face_time_mean_s_closed"] and flat["face_at_rest_closed"] == 1
    assert flat["face_goal_true_at_done_closed"] in (0, 1)
    # the seeds and parameters that made it (run k: the world seeded 1000 + k)
    assert flat["seed"] == 1000 and flat["map_seed"] == 999 and flat["object_turn_step_deg"] == 180.0
    assert flat["params.exec.time_limit"] == 400.0 and "params.plan.max_depth" in flat
    assert not any(isinstance(v, dict) for v in flat.values())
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
    # a control of one component (the runs crashed on it, leaving their logs), a filter nobody perceives
    import json

    from stages.learn_actions import actions_to_json
    from stages.plan import thesis_actions
    import dataclasses
    good = json.loads(actions_to_json([dataclasses.replace(a, precision=0.5, recall=0.5, repeatability=0.5)
                                       for a in thesis_actions()]))
    for change, said in ((lambda a: a.update(control=[0.1]), r"control \[0.1\] has 1 components for the motor's 2"),
                         (lambda a: a.update(filter="nosuch"), "on a filter the robot does not perceive")):
        doc = json.loads(json.dumps(good))
        change(doc["actions"][0])
        f = tmp_path / "changed.json"
        f.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=said):
            et.evaluate_tasks(f, tmp_path / "r", runs=1, workers=1)
    assert not (tmp_path / "r").exists()


def test_a_log_is_refused_the_tasks_section_reads_none(tmp_path):
    from typer.testing import CliRunner

    from opal_cli.main import app

    log = tmp_path / "run.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")
    r = CliRunner().invoke(app, ["evaluate", "tasks", str(log)])
    assert r.exit_code == 2 and "run.mcap: a file, not a report folder or an actions.json" in r.output
    assert "Traceback" not in r.output and sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


def test_a_missing_path_with_out_is_refused_not_ignored(tmp_path):
    """With --out, the argument can only be an actions.json: a mistyped one (actions.json.nope) ran the 60
    runs with the hand-built actions and exit 0. Without --out a missing path is the report folder to make."""
    from typer.testing import CliRunner

    from opal_cli.main import app

    typo = tmp_path / "actions.json.nope"
    r = CliRunner().invoke(app, ["evaluate", "tasks", str(typo), "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and r.output == (f"opal: error: {typo}: no such file or folder (the tasks section takes "
                                             "an actions.json of learned actions, or the report folder when no --out "
                                             "is given)\n")
    assert not (tmp_path / "r").exists()


def test_task_accuracy_is_the_distance_to_each_goal_value():
    # |angle − 90|, |distance − 1|, ‖location − (3, 2)‖ (Table 6.1), whichever side the robot stopped on
    assert et._task_accuracy("face", {"angle": 83.0}) == pytest.approx(7.0)
    assert et._task_accuracy("face", {"angle": 95.5}) == pytest.approx(5.5)
    assert et._task_accuracy("approach", {"distance": 0.97}) == pytest.approx(0.03)
    assert et._task_accuracy("move", {"location_x": 3.3, "location_y": 2.4}) == pytest.approx(0.5)
    assert et._task_accuracy("move", {"x": 2.94, "y": 1.92}) == pytest.approx(0.1)


def test_means_are_over_the_successful_runs_and_the_rate_over_all(tmp_path, monkeypatch):
    """Three runs, the middle one failed (its numbers must not enter the means): success rate 2/3,
    error mean (0.1 + 0.3)/2 = 0.2 with σ 0.1·√2, time mean (10 + 30)/2 = 20; then one run alone."""
    acc = {0: 0.1, 1: 5.0, 2: 0.3}

    def fake(job):
        task, law, k, theta, mcap, actions = job
        return {"task": task, "law": law, "run": k, "theta": theta, "success": k != 1, "reason": "",
                "time_s": 10.0 * (k + 1) if k != 1 else 999.0, "search_s": 0.0, "searches": 0, "localise_s": 0.0,
                "accuracy_robot": acc[k], "accuracy_true": acc[k], "trajectory": None}

    monkeypatch.setattr(et, "_task_run", fake)
    res = et.evaluate_tasks(tmp_path, runs=3, laws=("closed",), tasks=("approach",), workers=1, record=False)
    assert res["approach_success_rate_closed"] == pytest.approx(2 / 3)
    assert res["approach_successes_closed"] == 2 and res["approach_failures_closed"] == 1
    assert res["approach_error_mean_m_closed"] == pytest.approx(0.2)
    assert res["approach_error_std_m_closed"] == pytest.approx(0.1 * 2 ** 0.5)     # sample σ (ddof 1) of 0.1, 0.3
    assert res["approach_time_mean_s_closed"] == pytest.approx(20.0)
    one = et.evaluate_tasks(tmp_path / "one", runs=1, laws=("closed",), tasks=("approach",), workers=1, record=False)
    assert one["approach_success_rate_closed"] == 1.0   # a single successful run: 1/1


def test_a_run_the_robot_calls_done_fails_when_the_truth_misses_the_goal(monkeypatch):
    """The robot believes it faces the object (its own percept says 88°) but the true bearing is
    75°: the row is a failure, with the truth's reason."""
    import numpy as np
    from types import SimpleNamespace

    import stages.execute

    def run_task(goal, **_):
        return SimpleNamespace(truth={"angle": 75.0, "distance": 2.0, "x": 3.0, "y": 0.0}, final={"angle": 88.0},
                               success_robot=True, reason="", time_s=3.0, search_s=0.0, searches=0, replans=0,
                               localise_s=0.0, trajectory=np.zeros((0, 5)), time_rest_s=5.0, at_rest=True,
                               truth_at_done={"angle": 84.0, "distance": 2.0, "x": 3.0, "y": 0.0})

    monkeypatch.setattr(stages.execute, "run_task", run_task)
    monkeypatch.setattr(et, "_shared_map", lambda: None)
    row = et._task_run(("face", "closed", 0, 0.0, None, None))
    assert row["robot_success"] is True and row["success"] is False
    assert row["reason"] == "truth: goal not met"
    assert row["accuracy_robot"] == pytest.approx(2.0) and row["accuracy_true"] == pytest.approx(15.0)
    # true at 'goal achieved' (84°), then turned out of the band by the commands still queued
    assert row["goal_true_at_done"] is True and row["time_rest_s"] == 5.0
