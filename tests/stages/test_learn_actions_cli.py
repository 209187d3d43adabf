"""`opal learn-actions` end to end on short babbling logs: writes actions.json, refuses to overwrite,
and says which actions cannot be learned and why."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.filters import explain_unlearned
from stages.learn_actions import ActionLearningParams, PerceptSequence, read_actions

runner = CliRunner()
SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "babbling.toml"


def _scenario(tmp: Path, name: str, **babbling: object) -> Path:
    """babbling.toml with a shorter programme and the given [babbling] overrides."""
    text = SCENARIO.read_text()
    raw = tomllib.loads(text)
    if {"bearing", "gap", "distance"} & set(babbling) and "[[babbling.placement]]" in text:
        text = text[:text.index("[[babbling.placement]]")]   # the override places the object
    lines = [ln for ln in text.splitlines() if not any(ln.startswith(f"{k} ") or ln.startswith(f"{k}=")
                                                        for k in babbling)]
    out = "\n".join(lines).replace("[babbling]", "[babbling]\n" + "\n".join(
        f"{k} = {json.dumps(v)}" for k, v in babbling.items()))
    assert "babbling" in raw
    p = tmp / f"{name}.toml"
    p.write_text(out)
    return p


def _log(tmp: Path, scenario: str | Path, seed: int, duration: float) -> Path:
    from simulator.scenario import simulate

    log = tmp / f"{Path(str(scenario)).stem}_{seed}.mcap"
    simulate(str(scenario), seed, log, duration=duration)
    return log


@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("babble")
    sc = _scenario(tmp, "short", trials=2, trial_duration=24.0)
    return _log(tmp, sc, 1, 64.0)


@pytest.fixture(scope="module")
def other_log(short_log: Path) -> Path:
    """``short_log``'s scenario with seed 2: a second log (a copy of the first is refused, counting twice)."""
    return _log(short_log.parent, short_log.parent / "short.toml", 2, 64.0)


def test_cli_writes_actions_and_refuses_to_overwrite(short_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "actions.json"
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(out)])
    assert r.exit_code == 0, r.output
    acts = read_actions(out)
    assert acts and all(a.filter in ("angle", "distance", "location") for a in acts)
    assert "Action I" in r.output and "Control Law" in r.output
    assert "heading" in r.output           # heading is ⊥: said why it is not learned
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(out)])
    assert r.exit_code != 0 and "already exists" in r.output
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(out), "--force", "--utility", "accuracy"])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["params"]["utility"] == "accuracy"


def _json_keys(obj: object, prefix: str = "") -> set[str]:
    """Every key of a JSON document, nested ones dotted, those of a list of objects as ``name[].key``."""
    out: set[str] = set()
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.add(prefix + k)
            out |= _json_keys(v, f"{prefix}{k}.")
    elif isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        base = prefix[:-1] + "[]."
        for x in obj:
            out |= _json_keys(x, base)
    return out


def test_the_readme_documents_every_key_of_actions_json(short_log: Path, tmp_path: Path) -> None:
    from tests.test_readme import _artifact_tables

    out = tmp_path / "actions.json"
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["actions"] and any(a["trace"] for a in doc["actions"])
    documented = {name for name, _ in _artifact_tables()["actions.json"]}
    assert documented == _json_keys(doc)


def test_evaluate_actions_section_on_one_log(short_log: Path, tmp_path: Path) -> None:
    """`opal evaluate actions LOG`: the whole section's report and results.json on one short log."""
    out = tmp_path / "report"
    r = runner.invoke(app, ["evaluate", "actions", str(short_log), "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "actions" / "results.json").read_text())
    report = (out / "actions" / "report.md").read_text()
    assert "Table 6.3" in report and "Is the greedy search (§6.4) the limit?" in report
    for png in ("fig_6_2_thresholds.png", "table_6_3_seeds.png"):
        assert f"]({png})" in report and (out / "actions" / png).read_bytes()[:4] == b"\x89PNG"
    # what this seeded (deterministic) log gives: with U, I-III learned and adequate; IV learned but
    # not adequate; V not learned
    learned = {n: res[f"action_{n}_learned_rate"] for n in ("I", "II", "III", "IV", "V")}
    adequate = {n: res[f"u_action_{n}_adequate_rate"] for n in ("I", "II", "III", "IV", "V")}
    assert learned == {"I": 1.0, "II": 1.0, "III": 1.0, "IV": 1.0, "V": 0.0}, learned
    assert adequate == {"I": 1.0, "II": 1.0, "III": 1.0, "IV": 0.0, "V": 0.0}, adequate
    assert all(res[f"action_{n}_adequate_rate"] == adequate[n] for n in adequate)
    lines = r.output.splitlines()
    for n in ("I", "II", "III"):
        assert f"  ok   action {n} learned and adequate with U on ≥ 4 of 5 seeds: 1.0000" in lines, r.output
    assert "  FAIL action IV learned and adequate with U on ≥ 4 of 5 seeds: 0.0000" in lines, r.output
    assert "first local minimum above zero as such" in report
    assert res["u_adequate_count"] == 3 and res["actions_adequate_u_seed1"] == 3
    # each action of each utility as figures: learned, adequate and its measures (V not learned: NaN → null)
    assert [res[f"u_action_{n}_adequate_seed1"] for n in ("I", "II", "III", "IV", "V")] == [1, 1, 1, 0, 0]
    assert res["u_action_V_learned_seed1"] == 0 and res["u_action_V_utility_seed1"] is None
    iv = [res[f"u_action_IV_{m}_seed1"] for m in ("utility", "precision", "recall", "repeatability")]
    assert iv[0] == pytest.approx((iv[1] * iv[2] * iv[3]) ** (1 / 3)) and res["u_action_IV_learned_seed1"] == 1
    assert res["params.actions.parzen_bandwidth_rule"] == "silverman" and "params.actions.utility" not in res
    # accuracy as the utility finds fewer adequate actions (I is lost), U at least as many as any other
    assert res["accuracy_adequate_count"] == 2 and res["accuracy_action_I_adequate_rate"] == 0.0
    assert res["u_at_least_as_adequate"] is True
    assert res["literal_minimum_adequate_u_seed1"] == 3 and res["literal_minimum_u_adequate_count"] == 3
    assert res["iv_family_optimum_adequate_seeds"] == 0 and res["v_family_optimum_adequate_seeds"] == 0
    # IV is learned on this log; U's optimum over its family is at least the learned rule's, but for the
    # grid (the learned bounds lie at observed values, the family's on a 1 cm × 2.5° grid)
    assert res["iv_family_optimum_u_seed1"] >= res["iv_family_learned_u_seed1"] - 0.02
    assert res["iv_family_best_adequate_u_seed1"] <= res["iv_family_optimum_u_seed1"]
    r = runner.invoke(app, ["evaluate", "actions", str(short_log), "--out", str(out)])
    assert r.exit_code != 0 and "already exists" in r.output and "Traceback" not in r.output


def test_evaluate_actions_aggregates_over_seeds(short_log: Path, other_log: Path, tmp_path: Path) -> None:
    """Two seeds: the adequate count is the mean over the seeds, each adequate rate a share of them (the
    one-log test cannot tell a mean from a sum, or a share from a count)."""
    import shutil

    from stages.evaluate_actions import evaluate_actions

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(short_log, logs / "babbling_seed1.mcap")
    shutil.copy(other_log, logs / "babbling_seed2.mcap")
    res = evaluate_actions(logs, work=tmp_path / "work", seeds=(1, 2), workers=1)
    names = ("I", "II", "III", "IV", "V")
    for u in ("u", "accuracy"):
        per_seed = [res[f"actions_adequate_{u}_seed{s}"] for s in (1, 2)]
        assert sum(per_seed) > 0
        assert res[f"{u}_adequate_count"] == pytest.approx(sum(per_seed) / 2)
        rates = [res[f"{u}_action_{n}_adequate_rate"] for n in names]
        assert set(rates) <= {0.0, 0.5, 1.0} and sum(rates) * 2 == sum(per_seed)
    assert [res[f"action_{n}_adequate_rate"] for n in names] == [res[f"u_action_{n}_adequate_rate"] for n in names]
    assert all(res[f"action_{n}_adequate_rate"] <= res[f"action_{n}_learned_rate"] <= 1.0 for n in names)


def test_cli_workers_give_the_same_actions(short_log: Path, other_log: Path, tmp_path: Path) -> None:
    import shutil

    other = tmp_path / "other.mcap"
    shutil.copy(other_log, other)
    outs = []
    for n in (1, 2):
        out = tmp_path / f"w{n}" / "actions.json"
        r = runner.invoke(app, ["learn-actions", str(short_log), str(other), "--out", str(out), "--workers", str(n)])
        assert r.exit_code == 0, r.output
        assert (out.parent / "actions-work" / "other" / "percepts.parquet").is_file()
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(tmp_path / "w0.json"), "--workers", "0"])
    assert r.exit_code == 2 and "--workers must be at least 1" in r.output and not (tmp_path / "w0.json").exists()


def test_cli_folder_of_logs_is_its_logs(short_log: Path, other_log: Path, tmp_path: Path) -> None:
    """A folder without a scan table is a folder of logs (as opal run takes it): every log's percepts
    are learned from, as when the logs are named (it had used one log's percepts, named by the folder)."""
    import shutil

    logs = tmp_path / "logs"
    logs.mkdir()
    for name, log in (("a.mcap", short_log), ("b.mcap", other_log)):
        shutil.copy(log, logs / name)
    r = runner.invoke(app, ["learn-actions", str(logs), "--out", str(tmp_path / "f.json")])
    assert r.exit_code == 0, r.output
    named = runner.invoke(app, ["learn-actions", str(logs / "a.mcap"), str(logs / "b.mcap"), "--out",
                                str(tmp_path / "n.json")])
    assert named.exit_code == 0, named.output
    steps = sum(int(re.search(rf"{n}\.mcap: (\d+) steps", r.output).group(1)) for n in "ab")
    assert "f.json: " in r.output and f"({steps} steps)" in r.output
    assert r.output.count(" steps, object perceived at ") == 2
    assert json.loads((tmp_path / "f.json").read_text())["actions"] == \
        json.loads((tmp_path / "n.json").read_text())["actions"]
    # a folder's logs that are not babbling logs are left out with a note; a folder of none is refused
    (logs / "notes.mcap").write_bytes(b"not an MCAP")
    r = runner.invoke(app, ["learn-actions", str(logs), "--out", str(tmp_path / "g.json")])
    assert r.exit_code == 0, r.output
    assert "notes.mcap" in r.output and "left out" in r.output and f"({steps} steps)" in r.output
    none = tmp_path / "none"
    none.mkdir()
    (none / "x.mcap").write_bytes(b"not an MCAP")
    r = runner.invoke(app, ["learn-actions", str(none), "--out", str(tmp_path / "h.json")])
    assert r.exit_code == 2 and "no babbling log in this folder" in r.output and not (tmp_path / "h.json").exists()


def test_cli_unknown_utility(short_log: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(tmp_path / "a.json"), "--utility", "nope"])
    assert r.exit_code != 0 and "valid:" in r.output
    assert not (tmp_path / "a.json").exists()


def test_cli_object_never_perceived(tmp_path: Path) -> None:
    # the bin placed behind the robot, which never turns: never in view
    sc = _scenario(tmp_path, "behind", trials=1, trial_duration=6.0, bearing=[3.0, 3.1], v=[0.0], w=[0.0])
    log = _log(tmp_path, sc, 1, 22.0)
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(out)])
    assert r.exit_code != 0
    # individuate's warning of why (nothing moved in view), then the one-line error
    said, error = r.output.splitlines()
    assert said.startswith("opal: warning: individuate: ") and said.endswith("no dynamic readings, so no snapshots")
    assert "never perceived" in error and error.startswith("opal: error: no action can be learned: ")
    assert "left out" not in r.output
    assert not out.exists()


def test_cli_one_command_only(tmp_path: Path) -> None:
    sc = _scenario(tmp_path, "one", trials=1, trial_duration=6.0, v=[0.0], w=[0.4])
    log = _log(tmp_path, sc, 2, 22.0)
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(out)])
    assert r.exit_code != 0 and r.output.startswith(f"opal: error: {log}: no action can be learned: the babbling "
                                                    "holds one motor command only (0, 0.4)"), r.output
    assert not out.exists()


def test_cli_log_that_ends_before_its_first_trial(tmp_path: Path) -> None:
    """The babbling scenario spins in the empty room first: a 5 s log has no trial and no object."""
    log = _log(tmp_path, SCENARIO, 1, 5.0)
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(out)])
    assert r.exit_code == 2 and "no trial starts in this babbling log" in r.output and "longer" in r.output
    assert not out.exists()


def test_explain_filter_that_never_changes() -> None:
    T = 40
    rng = np.random.default_rng(0)
    motor = np.column_stack([rng.choice([-0.2, 0.0, 0.2], T), rng.choice([-0.4, 0.0, 0.4], T)])
    seq = PerceptSequence(scalars={"angle": np.full(T, 90.0), "distance": np.full(T, 1.0)},
                          vectors={"location": np.ones((T, 2))}, motor=motor, segment=np.zeros(T, dtype=np.int64))
    why = explain_unlearned(seq, [], ActionLearningParams())
    assert any(w.startswith("angle inc") and "never changes" in w for w in why)
    assert any(w.startswith("location dir") and "never changes" in w for w in why)
    assert any(w.startswith("heading dir") and "no such filter" in w for w in why)


def _listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.mark.parametrize("name, why", [
    ("leg_tracker/positive_1_sequence.bag", "no velocity-command topic (geometry_msgs/msg/Twist or TwistStamped): "
                                            "not a babbling log"),
    ("ros2/demo_stationary_simple_environment", "no velocity-command topic (geometry_msgs/msg/Twist or "
                                                "TwistStamped): not a babbling log"),
    ("carmen/intel-corrected.log.gz", "a CARMEN log, not a babbling log: learning actions needs motor commands")])
def test_cli_refuses_a_real_log_before_any_work(name: str, why: str, tmp_path: Path) -> None:
    """The real logs hold no motor commands (ROS logs with velocity commands are read: test_learn_actions_ros)."""
    from tests.conftest import REAL

    log = REAL / name
    if not log.exists():
        pytest.skip(f"{log} not here")
    folder = log if log.is_dir() else log.parent
    before = _listing(folder)
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(out)])
    assert r.exit_code == 2
    assert f"{log}: {why}" in " ".join(r.output.split())
    assert "Traceback" not in r.output
    assert not out.exists() and not (tmp_path / "a-work").exists()   # nothing ran
    assert _listing(folder) == before          # a rosbag2 folder is a log, never written into


def test_cli_refuses_a_simulated_log_without_trials(discovery_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(discovery_log), "--out", str(out)])
    assert r.exit_code == 2
    assert f"{discovery_log}: its scenario (discovery) has no babbling trials: not a babbling log" in r.output
    assert not out.exists() and not (tmp_path / "a-work").exists()


def test_cli_refuses_a_cut_off_log_saying_so(short_log: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = short_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(cut), "--out", str(out)])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "Traceback" not in r.output
    assert f"{cut}: unreadable MCAP summary" in r.output and "cut off" in r.output
    assert not out.exists() and not (tmp_path / "a-work").exists()


def test_cli_refuses_the_same_log_twice(short_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.json"
    again = short_log.parent / ".." / short_log.parent.name / short_log.name
    r = runner.invoke(app, ["learn-actions", str(short_log), str(again), "--out", str(out)])
    assert r.exit_code == 2 and r.output.count("\n") == 1
    assert f"{again}: the same log as {short_log}, given twice" in r.output
    assert not out.exists() and not (tmp_path / "a-work").exists()
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(short_log.read_bytes())
    r = runner.invoke(app, ["learn-actions", str(short_log), str(copy), "--out", str(out)])
    assert r.exit_code == 2 and f"{copy}: the same content as {short_log}, given twice" in r.output
    assert not out.exists() and not (tmp_path / "a-work").exists()


def test_cli_refuses_to_write_over_its_log_before_any_work(short_log: Path, tmp_path: Path) -> None:
    log = tmp_path / "in.mcap"
    log.write_bytes(short_log.read_bytes())
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(log), "--force"])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "Traceback" not in r.output
    assert f"{log}: is an input of this command; write the output elsewhere" in r.output
    assert log.read_bytes() == short_log.read_bytes() and sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]
    out = tmp_path / "wk" / "in" / "scans.parquet"       # where the stages will write
    r = runner.invoke(app, ["learn-actions", str(log), "--out", str(out), "--work", str(tmp_path / "wk")])
    assert r.exit_code == 2 and f"{out}: lies in the work folder {tmp_path / 'wk'}" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]


def test_cli_says_a_command_topic_does_not_apply_to_a_simulated_log(short_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.json"
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(out), "--command-topic", "/cmd_vel"])
    assert r.exit_code == 0, r.output
    assert (f"{short_log}: a simulated log, its commands read from /cmd and its trials from /events "
            "(--command-topic /cmd_vel is for ROS logs)") in r.output
    plain = tmp_path / "b.json"
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(plain)])
    assert r.exit_code == 0 and "is for ROS logs" not in r.output and "are for ROS logs" not in r.output
    assert [a.to_dict() for a in read_actions(out)] == [a.to_dict() for a in read_actions(plain)]
    # --trial-gap too (it was passed over without a word)
    r = runner.invoke(app, ["learn-actions", str(short_log), "--out", str(tmp_path / "c.json"), "--trial-gap", "2",
                            "--command-topic", "/cmd_vel"])
    assert r.exit_code == 0 and "(--command-topic /cmd_vel and --trial-gap 2 are for ROS logs)" in r.output
