"""The classes section of ``opal evaluate`` (issue 4): figures against the ground truth of a small
simulated log (two recycle-bins circled in turn, a pedestrian walking by), the sweep's reuse and
rounding, and its errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from stages.discovery_params import DiscoveryParams
from stages.errors import OutputError, ParameterError
from stages.evaluate import SECTIONS, run_section
from stages.evaluate_classes import (CLASSIFY_ONLY, TARGETS, TRACK_SWEEP, ClassesEvalParams, sweep_items,
                                     target_status)
from stages.perceive_shapes import ShapeParams

TINY = """
[scenario]
name = "tiny_twins"
description = "test: two recycle-bins circled one after the other, a pedestrian walking by"
duration = 200.0
robot_start = [4.0, 1.0, 1.5708]

[[wall]]
points = [[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]]
closed = true

[[object]]
name = "recycle-bin"
label = "bin-a"
pose = [2.5, 3.2, 0.3]
present = false
[[object]]
name = "recycle-bin"
label = "bin-b"
pose = [5.5, 3.2, 1.2]
present = false

[[pedestrian]]
start = 18.0
waypoints = [[0.5, 5.4, 1.0, 0.0], [7.5, 5.4, 1.0, 0.0]]

[[step]]
type = "spin"
angle = 6.2832
[[step]]
type = "place"
target = "bin-a"
pose = [2.5, 3.2, 0.3]
[[step]]
type = "place"
target = "bin-b"
pose = [5.5, 3.2, 1.2]
[[step]]
type = "goto"
waypoints = [[2.5, 2.05]]
[[step]]
type = "circle"
target = "bin-a"
radius = 1.15
sides = 8
laps = 1.0
[[step]]
type = "goto"
waypoints = [[5.5, 2.05]]
[[step]]
type = "circle"
target = "bin-b"
radius = 1.15
sides = 8
laps = 1.0
"""


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from simulator.scenario import simulate

    d = tmp_path_factory.mktemp("tiny")
    (d / "tiny.toml").write_text(TINY)
    simulate(d / "tiny.toml", 1, d / "tiny.mcap")
    return d / "tiny.mcap"


def test_classes_section_on_two_circled_bins(tiny_log: Path, tmp_path: Path):
    assert "classes" in SECTIONS
    ev = ClassesEvalParams(sweep_params=("delta_C", "delta_T"))
    r = run_section("classes", tiny_log, tmp_path, ev=ev)
    # both bins were circled while still, and both got a complete model; the pedestrian none
    assert r["circled"] == 2 and r["circled_complete"] == 2 and r["circled_complete_share"] == 1.0
    assert r["pedestrian_models_complete"] == 0 and r["pedestrians_classified"] == 0
    assert r["moves"] == 0 and r["moves_spanned"] == 0
    # one kind: every class is pure; bin-b is a second instance, recognised when within δ_C
    # (purity < 1 on two kinds: test_class_purity_and_classes_per_kind_on_two_kinds_in_one_class)
    assert r["class_purity"] == 1.0 and r["object_kinds_classified"] == 1
    assert r["classified"] == 2 and r["trackers_with_model"] == 2 and r["uncertain"] == r["amorphous"] == 0
    assert r["second_instances"] == 1 and r["classes"] == 1 + (1 - r["second_instances_recognised"])
    # ... and its distance to the nearest class is reported, below δ_C exactly when it was recognised
    near = r["second_instances_nearest_distance_max"]
    assert 0 < near < 2 and (near < ShapeParams().delta_C) == bool(r["second_instances_recognised"]), near
    # the recycle-bins fall into one class when bin-b was recognised, two when it founded its own
    assert r["classes_per_kind"] == 2 - r["second_instances_recognised"]
    # the sweep: δ_T re-tracks, δ_C only re-classifies; 0.8× and 1.2× each
    assert r["sweep_runs"] == 4 and r["sweep_errors"] == 0
    sweep_target = next(th for fig, op, th, _ in TARGETS if fig == "sweep_purity_min")    # ≥ 0.8
    for name in ("delta_C", "delta_T"):
        for f in ("0.8", "1.2"):
            assert r[f"sweep.{name}.{f}.class_purity"] >= sweep_target, (name, f)
    assert r["sweep_purity_min"] == min(r[k] for k in r if k.startswith("sweep.") and k.endswith("class_purity"))
    # the flat results and the report
    sec = tmp_path / "classes"
    js = json.loads((sec / "results.json").read_text())
    assert js["scenario"] == "tiny_twins" and js["seed"] == 1 and js["params.delta_T"] == 1.0
    assert js["params.shapes.delta_C"] == 0.33 and js["class_purity"] == 1.0
    md = (sec / "report.md").read_text()
    assert "## Targets" in md and "±20 % sweep" in md and "| recycle-bin |" in md
    assert {what for what, _, _ in target_status(r)} >= {"no pedestrian classified", "no pedestrian model complete"}
    # the stages' artifacts are in the work folder
    work = sec / "work" / "tiny"
    assert all((work / f).exists() for f in ("tracks.parquet", "shapes.parquet", "classes.parquet",
                                               "assignments.parquet"))
    assert (sec / "fig_4_4_tiny.png").stat().st_size > 1000 and (sec / "fig_4_5_tiny.png").stat().st_size > 1000
    from stages.figures_shapes import fig_4_5

    drawn = fig_4_5(work, tmp_path / "scene.png")
    assert 1 <= drawn["classified"] <= r["classified"] and drawn["t_s"] > 0
    from stages import mcap_io
    from stages.figures_shapes import write_scene_overlay

    n = write_scene_overlay(work, tmp_path / "scene.mcap", every_s=5.0)
    rd = mcap_io.McapReader(tmp_path / "scene.mcap")
    assert n > 10 and sum(1 for _ in rd.messages({"/opal/scene"})) == n
    assert rd.info.topics() == {"/opal/scene": "foxglove.SceneUpdate"}
    with pytest.raises(OutputError, match="already exists"):
        run_section("classes", tiny_log, tmp_path, ev=ev)


def test_class_purity_and_classes_per_kind_on_two_kinds_in_one_class():
    """log_figures on hand-built trackers and classes (no simulation): class 0 holds two recycle-bins
    (entities 1, 2) and a dell-box (3); class 1 another dell-box (4), which founded it. Purity =
    Σ_c max_k n_ck / Σ_c n_c = (2 + 1) / 4; the recycle-bins fall into one class, the dell-boxes
    into two: classes_per_kind = (1 + 2) / 2."""
    import numpy as np
    import pyarrow as pa

    from stages.classify import Assignment, ClassifyResult, ShapeClass, ShapeImage
    from stages.evaluate import GroundTruth
    from stages.evaluate_classes import LogData, Truth, log_figures

    kinds = {1: "recycle-bin", 2: "recycle-bin", 3: "dell-box", 4: "dell-box"}
    # tracker 10 + e on snapshot 100 + e of entity e
    tracks = pa.table({"tracker_id": pa.array([10 + e for e in kinds], pa.int64()),
                       "snapshot_id": pa.array([100 + e for e in kinds], pa.int64())})
    truth = Truth(snap_identity={100 + e: e for e in kinds}, visible=np.zeros((1, 5), bool),
                  kind_of={0: "background", -1: "none", **kinds}, moves={})
    image = lambda e: ShapeImage(e, 10 + e, True, 8, e * 10**9, ())  # noqa: E731
    classes = [ShapeClass(0, image(1), n_members=3), ShapeClass(1, image(4))]
    asg = [Assignment(11, 1, 0, "new-class", True, 1 * 10**9, "d_C"),
           Assignment(12, 2, 0, "matched", True, 2 * 10**9, "d_C", (0,), (0.1,)),
           Assignment(13, 3, 0, "matched", True, 3 * 10**9, "d_C", (0,), (0.2,)),
           Assignment(14, 4, 1, "new-class", True, 4 * 10**9, "d_C", (0,), (0.5,))]
    scans = pa.table({"time_ns": pa.array([0], pa.int64()), "true_pose_x": [0.0], "true_pose_y": [0.0],
                      "pose_x": [0.0], "pose_y": [0.0]})
    data = LogData(Path("."), Path("hand.mcap"), scans, pa.table({}), GroundTruth(), tracks=tracks, models=[],
                   classes=ClassifyResult(classes, asg))
    res, tables = log_figures(data, truth, ShapeParams())
    assert res["classified"] == 4 and res["classes"] == 2
    assert res["class_purity"] == pytest.approx(3 / 4)
    assert res["object_kinds_classified"] == 2 and res["classes_per_kind"] == pytest.approx(1.5)
    # bin 2 is a recognised second instance; dell-box 4 one that founded its own class
    assert res["second_instances"] == 2 and res["second_instances_recognised"] == 1
    # the farther of the two from its nearest class: dell-box 4 at 0.5 (bin 2 at 0.1)
    assert res["second_instances_nearest_distance_max"] == 0.5
    assert [row["kind"] for row in tables["assignments"]] == ["recycle-bin", "recycle-bin", "dell-box", "dell-box"]


def test_sweep_runs_in_processes_give_the_same_rows(tiny_log: Path, tmp_path: Path):
    ev = ClassesEvalParams(sweep_params=("delta_C", "delta_T", "delta_I"))
    one, two = (run_section("classes", tiny_log, tmp_path / f"w{w}", ev=ev, workers=w) for w in (1, 2))
    sweep = sorted(k for k in one if k.startswith("sweep"))
    assert len(sweep) > 6 and one["sweep_runs"] == 6
    assert {k: one[k] for k in sweep} == {k: two[k] for k in sweep}
    assert (tmp_path / "w2" / "classes" / "work" / "tiny" / "sweep_delta_I_0.8" / "snapshots.parquet").exists()


def test_sweep_items_round_integers_and_reject_unknown_names():
    dp, sp = DiscoveryParams(), ShapeParams()
    items = sweep_items(dp, sp, ClassesEvalParams())
    names = {n for _, n, _, _ in items}
    # two missing frames: ±20 % rounds back to 2, so it is not run; booleans never are
    assert "missing_frames" not in names and "permanence" not in names and "move_both_ways" not in names
    assert {"delta_I", "delta_T", "delta_R", "min_points"} <= names and set(CLASSIFY_ONLY) <= names
    assert ("shape", "n_buckets", 0.8, 5) in items and ("shape", "n_buckets", 1.2, 7) in items
    assert ("track", "delta_T", 1.2, pytest.approx(1.2)) in [(g, n, f, v) for g, n, f, v in items]
    assert all(g == "track" for g, n, _, _ in items if n in TRACK_SWEEP)
    with pytest.raises(ParameterError, match="sweep parameter.*delta_X.*unknown"):
        sweep_items(dp, sp, ClassesEvalParams(sweep_params=("delta_X",)))
    assert sweep_items(dp, sp, dataclasses.replace(ClassesEvalParams(), sweep_params=("delta_C",),
                                                   sweep_factors=(0.5,))) == [("shape", "delta_C", 0.5, 0.165)]


def test_classes_section_errors(tmp_path: Path, tiny_log: Path):
    with pytest.raises(ParameterError, match="needs an output folder"):
        run_section("classes", tiny_log, None)
    from stages.errors import InputError

    with pytest.raises(InputError, match="no such file or folder"):
        run_section("classes", tmp_path / "nowhere.mcap", tmp_path / "rep")
