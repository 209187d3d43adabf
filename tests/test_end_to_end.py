"""The pipeline our users run in their CI, end to end through the CLI on a small scenario:
simulate -> ingest -> individuate -> track -> learn-shapes -> classify -> learn-actions ->
evaluate, then the same logs through `opal run` (the stage graph, cached)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from opal_cli.main import app

runner = CliRunner()


def _ok(args: list[str]) -> str:
    r = runner.invoke(app, args)
    assert r.exit_code == 0, f"opal {' '.join(args)} failed:\n{r.output}"
    return r.output


def test_discovery_pipeline_end_to_end(tmp_path: Path):
    log = tmp_path / "discovery.mcap"
    _ok(["simulate", "discovery", "--seed", "3", "--out", str(log), "--duration", "75"])
    work = tmp_path / "work"
    _ok(["ingest", str(log), "--out", str(work / "scans.parquet")])
    _ok(["individuate", str(work / "scans.parquet"), "--out", str(work)])
    _ok(["track", str(work)])
    for name in ("grid.parquet", "snapshots.parquet", "tracks.parquet", "track_relations.parquet"):
        assert (work / name).exists(), name
    out = _ok(["learn-shapes", str(work)])
    assert "shape models" in out and (work / "shapes.parquet").exists()
    out = _ok(["classify", str(work)])
    assert "classes" in out and (work / "assignments.parquet").exists()
    babbling = tmp_path / "babbling.mcap"
    _ok(["simulate", "babbling", "--seed", "1", "--out", str(babbling), "--duration", "90"])
    actions = tmp_path / "actions.json"
    out = _ok(["learn-actions", str(babbling), "--out", str(actions)])
    learned = json.loads(actions.read_text())
    assert learned["actions"], out
    # the same two logs through the stage graph; a second run finds everything cached
    logs = tmp_path / "logs"
    logs.mkdir()
    log.rename(logs / log.name)
    babbling.rename(logs / babbling.name)
    log = logs / log.name
    _ok(["run", str(logs), "--out", str(tmp_path / "run")])
    assert "0 stages run" in _ok(["run", str(logs), "--out", str(tmp_path / "run")])
    report = tmp_path / "report"
    _ok(["evaluate", "discovery", str(log), "--out", str(report), "--work", str(tmp_path / "eval-work")])
    res = json.loads((report / "discovery" / "results.json").read_text())
    assert res["seed"] == 3 or res.get("seed") == "3"
    # seventy-five seconds hold the empty room, five placed objects and two pedestrians
    assert res["false_dynamic_rate"] < 0.02
    assert res["snapshot_purity_mean"] > 0.9
    assert res["mota"] > 0.5
