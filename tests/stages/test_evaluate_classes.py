"""The classes section of ``opal evaluate`` (issue 4): figures against the ground truth of a small
simulated log (two recycle-bins circled in turn, a pedestrian walking by), the sweep's reuse and
rounding, and its errors."""

from __future__ import annotations

import dataclasses
import math
import json
from pathlib import Path

import numpy as np
import pytest

from stages.discovery_params import DiscoveryParams
from stages.errors import InputError, OutputError, ParameterError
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
    assert res["class_purity"] == pytest.approx(3 / 4) and res["trackers_joining_a_class"] == 2   # 12 and 13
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


def test_purity_kinds_and_second_instances_count_only_classified_trackers_of_objects():
    """log_figures on hand-built classes: class 0 founded by bin 1, class 1 by dell-box 3. In time
    order: dell-box 4 matched into the bins' class (a second instance, not recognised: class 0's
    founder is no dell-box), bin 2 matched into class 0 (recognised), tracker 15 on one snapshot of
    bin 2 and one of dell-box 4 (a tie: the smaller entity, bin 2, already seen), tracker 16
    uncertain (no class), tracker 17 on no known snapshot (kind "none") put in class 1.
    Purity over the six classified: class 0 holds bin, dell-box, bin, bin (3), class 1 dell-box,
    none (1): 4 / 6. Object kinds: bins in {0}, dell-boxes in {1, 0}: (1 + 2) / 2. The nearest
    class of each second instance: dell-box 4 at 0.2, bin 2 at 0.1; the largest 0.2."""
    import numpy as np
    import pyarrow as pa

    from stages.classify import UNCERTAIN, Assignment, ClassifyResult, ShapeClass, ShapeImage
    from stages.evaluate import GroundTruth
    from stages.evaluate_classes import LogData, Truth, log_figures

    kinds = {1: "recycle-bin", 2: "recycle-bin", 3: "dell-box", 4: "dell-box"}
    snaps = [(10 + e, 100 + e) for e in kinds] + [(15, 102), (15, 104), (16, 101), (17, 999)]
    tracks = pa.table({"tracker_id": pa.array([t for t, _ in snaps], pa.int64()),
                       "snapshot_id": pa.array([s for _, s in snaps], pa.int64())})
    truth = Truth(snap_identity={100 + e: e for e in kinds}, visible=np.zeros((1, 5), bool),
                  kind_of={0: "background", -1: "none", **kinds}, moves={})
    image = lambda e: ShapeImage(e, 10 + e, True, 8, e * 10**9, ())  # noqa: E731
    classes = [ShapeClass(0, image(1), n_members=4), ShapeClass(1, image(3), n_members=2)]
    s = 10**9
    asg = [Assignment(11, 1, 0, "new-class", True, 1 * s, "d_C"),
           Assignment(13, 3, 1, "new-class", True, 2 * s, "d_C", (0,), (0.9,)),
           Assignment(14, 4, 0, "matched", True, 3 * s, "d_C", (0, 1), (0.2, 0.4)),
           Assignment(12, 2, 0, "matched", True, 4 * s, "d_C", (0, 1), (0.1, 0.7)),
           Assignment(15, 5, 0, "matched", True, 5 * s, "d_C", (0, 1), (0.15, 0.8)),
           Assignment(16, 6, UNCERTAIN, "uncertain", False, 6 * s, "d'", (0, 1), (0.5, 0.6)),
           Assignment(17, 7, 1, "matched", True, 7 * s, "d_C", (0, 1), (0.6, 0.3))]
    scans = pa.table({"time_ns": pa.array([0], pa.int64()), "true_pose_x": [0.0], "true_pose_y": [0.0],
                      "pose_x": [0.0], "pose_y": [0.0]})
    data = LogData(Path("."), Path("hand.mcap"), scans, pa.table({}), GroundTruth(), tracks=tracks, models=[],
                   classes=ClassifyResult(classes, asg))
    res, tables = log_figures(data, truth, ShapeParams())
    assert res["classified"] == 6 and res["uncertain"] == 1 and res["trackers_with_model"] == 7
    assert res["class_purity"] == pytest.approx(4 / 6)
    assert res["object_kinds_classified"] == 2 and res["classes_per_kind"] == pytest.approx(1.5)
    assert res["second_instances"] == 2 and res["second_instances_recognised"] == 1
    assert [(r["entity"], r["recognised"]) for r in tables["second"]] == [(4, False), (2, True)]
    assert res["second_instances_nearest_distance_max"] == pytest.approx(0.2)
    assert {r["tracker"]: r["entity"] for r in tables["assignments"]}[15] == 2


def test_circled_periods_moves_and_complete_models_on_a_hand_built_log(monkeypatch: pytest.MonkeyPatch):
    """Thirteen scans 1 s apart; bin 1 (beams 0-2) at the origin, nudged 3 cm at 6 s (not a move:
    ≤ move_m 5 cm), moved to (5, 0) at 8 s; pedestrian 2 on beams 4-6. The robot is 1 m from the bin,
    in viewing-direction bucket s mod 6 at scans 0-7 (all six: the first still period is circled)
    and in buckets 0-4 at scans 8-12 (five of six: not circled). Model A (complete) holds the bin's
    snapshots at 0-8 s: it spans the move, so the circled period gets no complete model of its own;
    model C (incomplete) starts at 9 s: the move is rebuilt. The pedestrian's model is incomplete."""
    import numpy as np
    import pyarrow as pa

    from stages import evaluate_classes as ec
    from stages.classify import ClassifyResult
    from stages.evaluate import GroundTruth
    from stages.perceive_shapes import ModelSnapshot, ShapeModel

    s, n = 10**9, 13
    gt = GroundTruth()
    gt.kind, gt.name = {1: "object", 2: "pedestrian"}, {1: "bin-a", 2: "walker"}
    gt.updates = {1: (np.array([0, 6 * s, 8 * s]), np.array([[0.0, 0.0], [0.03, 0.0], [5.0, 0.0]]), None, 0.0),
                  2: (np.array([0]), np.array([[2.0, 2.0]]), None, 0.0)}
    centre = [(0.0, 0.0)] * 6 + [(0.03, 0.0)] * 2 + [(5.0, 0.0)] * 5
    bucket = [i % 6 for i in range(8)] + [0, 1, 2, 3, 4]
    th = [(b + 0.5) * math.pi / 3 for b in bucket]
    scans = pa.table({"time_ns": pa.array(np.arange(n) * s, pa.int64()),
                      "true_pose_x": [c[0] + math.cos(a) for c, a in zip(centre, th)],
                      "true_pose_y": [c[1] + math.sin(a) for c, a in zip(centre, th)],
                      "pose_x": np.zeros(n), "pose_y": np.zeros(n),
                      "ranges": pa.array([[1.0] * 8] * n, pa.list_(pa.float32())),
                      "beam_labels": pa.array([[1, 1, 1, 0, 2, 2, 2, 0]] * n, pa.list_(pa.int32()))})
    snaps = pa.table({"snapshot_id": pa.array(np.arange(2 * n), pa.int64()),
                      "scan_index": pa.array(np.repeat(np.arange(n), 2), pa.int64()),
                      "beams": pa.array([[0, 1, 2], [4, 5, 6]] * n, pa.list_(pa.int32()))})

    def model(mid: int, scans_: range, buckets: list[int], ped: bool = False) -> ShapeModel:
        ms = [ModelSnapshot(2 * i + ped, i * s, np.zeros((1, 2)), 0.0, b) for i, b in zip(scans_, buckets)]
        return ShapeModel(mid, mid, 2, ms[0].time_ns, ms[-1].time_ns, ms)

    models = [model(0, range(0, 9), [0, 1] * 4 + [0]), model(1, range(9, 13), [0] * 4),
              model(2, range(0, 4), [0, 0, 0, 0], ped=True)]
    monkeypatch.setattr(ec, "catalogue_names", lambda log: {1: "recycle-bin"})
    data = ec.LogData(Path("."), Path("hand.mcap"), scans, snaps, gt, tracks=pa.table({"tracker_id": [],
                      "snapshot_id": []}), models=models, classes=ClassifyResult([], []))
    truth = ec.derive_truth(data, ec.ClassesEvalParams())
    assert truth.moves == {1: [8 * s]}
    assert ec.circled_periods(data, truth, ShapeParams()) == [(1, -1, 8 * s)]
    res, tables = ec.log_figures(data, truth, ShapeParams())
    assert res["circled"] == 1 and res["circled_complete"] == 0
    assert res["moves"] == 1 and res["moves_spanned"] == 1 and res["moves_rebuilt"] == 1
    assert tables["moves"] == [{"entity": 1, "kind": "recycle-bin", "time_s": 8.0, "in_view": True,
                                "models_spanning": 1, "models_after": 1, "complete_after": 0}]
    assert res["moves_in_view"] == 1
    # hidden in the last scan before the move (7 s): the move is not in view, the rest unchanged
    labels = [[1, 1, 1, 0, 2, 2, 2, 0]] * 7 + [[0, 0, 0, 0, 2, 2, 2, 0]] + [[1, 1, 1, 0, 2, 2, 2, 0]] * 5
    data.scans = scans.set_column(scans.schema.get_field_index("beam_labels"), "beam_labels",
                                  pa.array(labels, pa.list_(pa.int32())))
    res_hidden, tables_hidden = ec.log_figures(data, ec.derive_truth(data, ec.ClassesEvalParams()), ShapeParams())
    assert res_hidden["moves_in_view"] == 0 and tables_hidden["moves"][0]["in_view"] is False
    assert res_hidden["moves_spanned"] == 1 and res_hidden["moves_rebuilt"] == 1
    # a model that lost completeness is judged by its last complete state too: at its end it holds
    # only snapshots after the move (9-12 s), but its last complete state (6-10 s) spans the move
    lost = model(3, range(9, 13), [0] * 4)
    lost.lost_complete = model(9, range(6, 11), [0, 1, 0, 1, 0]).snapshots
    lost.complete_ns, lost.lost_complete_ns = 7 * s, 10 * s
    assert not lost.complete and lost.complete_snapshots is lost.lost_complete
    data.models = [lost]
    res_lost, tables_lost = ec.log_figures(data, ec.derive_truth(data, ec.ClassesEvalParams()), ShapeParams())
    assert res_lost["moves_spanned"] == 1 and res_lost["moves_rebuilt"] == 0 and res_lost["models_complete"] == 1
    assert tables_lost["moves"][0]["models_after"] == 0
    assert res["pedestrian_models"] == 1 and res["pedestrian_models_complete"] == 0
    assert res["models_complete"] == 1


def _lost_complete_model():
    """A round object circled in 10° steps (a complete model), then a scan from the opposite side
    whose beams pass through it: removals leave the model incomplete at its end, with its last
    complete state kept (ShapeModel.lost_complete). Returns (builder, params)."""
    from stages.perceive_shapes import Observation, ScanView, ShapeModelBuilder, ShapeParams

    p = ShapeParams()
    b = ShapeModelBuilder(7, p)
    c = np.array([1.0, 2.0])
    no_scan = ScanView((0.0, 0.0, 0.0), -math.pi / 2, math.pi / 180, 8.0, np.zeros(0))
    for k, deg in enumerate(range(5, 360, 10)):
        a = math.radians(deg) + np.linspace(-math.radians(80), math.radians(80), 33)
        pts = c + 0.2 * np.c_[np.cos(a), np.sin(a)]
        laser = c + 1.5 * np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        b.observe(Observation(k, k * 10**9, pts, dataclasses.replace(no_scan, pose=(*laser, 0.0))))
    laser = c + 1.5 * np.array([math.cos(math.radians(175)), math.sin(math.radians(175))])
    b.observe(Observation(99, k * 10**9 + 10**8, pts.copy(),    # 0.1 s after the last view, its points
                          ScanView((*laser, math.radians(175) + math.pi), -math.pi / 2, math.pi / 180, 8.0,
                                   np.full(181, 8.0))))
    b.finish()
    assert not b.models[0].complete and b.models[0].lost_complete
    return b, p


def test_a_lost_complete_model_is_classified_alike_in_memory_and_from_the_table():
    """The sweep's in-memory classification (_images, _classify) and opal classify's, from
    shapes.parquet's rows, decide a model that lost completeness alike: as complete, by its last
    complete state, at its complete_ns."""
    from stages import evaluate_classes as ec
    from stages.classify import classify_images, images_from_shapes
    from stages.perceive_shapes import learn_shapes_core, shapes_table

    b, p = _lost_complete_model()
    data = ec.LogData(Path("."), Path("x.mcap"), None, None, None, models=b.models)
    ec._images(data, p)
    ec._classify(data, p)
    mem = data.classes.assignments
    table = classify_images(images_from_shapes(shapes_table(learn_shapes_core(b.models, b.events, p))), p).assignments
    assert mem == table
    assert mem[0].decision == "new-class" and mem[0].complete and mem[0].time_ns == b.models[0].complete_ns
    assert len(data.classes.classes[0].prototype.snapshots) == len(b.models[0].lost_complete)


def test_an_exact_pairs_log_must_have_been_simulated_without_localisation_error(tmp_path: Path):
    """The section's exact pairs logs are reused only if their metadata records EXACT's overrides."""
    from stages import evaluate_classes as ec
    from simulator.scenario import simulate

    simulate("discovery_pairs", 1, tmp_path / f"{ec.EXACT_PREFIX}1.mcap", duration=25.0)
    ev = ClassesEvalParams(seeds=(), twins_seed=None, pairs_seeds=(1,))
    with pytest.raises(InputError, match="not simulated without localisation error"):
        ec._logs(tmp_path, ev)
    simulate("discovery_pairs", 1, tmp_path / f"{ec.EXACT_PREFIX}1.mcap", duration=25.0, force=True,
             overrides=ec.EXACT)
    assert [(n, j) for n, _, j in ec._logs(tmp_path, ev)] == [("discovery_pairs_seed1", True),
                                                             (f"{ec.EXACT_PREFIX}1", False)]


def test_aggregates_over_every_log_and_the_sweep_on_the_pairs_log(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """The section's figures over logs, each log's figures stubbed: class purity 0.95 and 0.8 on
    discovery seeds 1 and 2, 0.5 on the twins log and 0.9 on the pairs log: the min is over every
    log (0.5; the discovery seeds' classes hold their founders alone, so a min over them only could
    not fail); circled 2 of 2, 1 of 2, 0 of 0, 0 of 0: share 3/4; the sweep runs on the pairs log,
    its purities 0.9 and 0.7: min 0.7. With nothing circled anywhere the share is not measured
    (NaN), not 0."""
    from types import SimpleNamespace

    from stages import evaluate_classes as ec

    def fig(purity: float, circled: int, complete: int) -> dict:
        return {"class_purity": purity, "classes_per_kind": 1.0, "pedestrians_classified": 0,
                "pedestrian_models_complete": 0, "circled": circled, "circled_complete": complete, "moves": 0,
                "moves_spanned": 0, "moves_rebuilt": 0, "second_instances": 0, "second_instances_recognised": 0,
                "second_instances_nearest_distance_max": float("nan"), "trackers_joining_a_class": 1}

    figs = {"discovery_seed1": fig(0.95, 2, 2), "discovery_seed2": fig(0.8, 2, 1),
            "discovery_twins_seed1": fig(0.5, 0, 0), "discovery_pairs_seed1": fig(0.9, 0, 0),
            # the diagnosis (not judged): its purity 0.2 and its three second instances stay out of the targets
            "discovery_pairs_exact_seed1": {**fig(0.2, 0, 0), "second_instances": 3, "second_instances_recognised": 3,
                                            "second_instances_nearest_distance_max": 0.2}}
    monkeypatch.setattr(ec, "_simulate_missing", lambda logs, ev, workers=1: None)
    def log_data(folder: Path) -> SimpleNamespace:
        return SimpleNamespace(truth=SimpleNamespace(seed=int(folder.name[-1]), scenario=folder.name[:-6]))

    tabs = {"discovery_twins_seed1": {"second": [{"kind": "recycle-bin", "recognised": True}]},
            "discovery_pairs_seed1": {"second": [{"kind": "big-chair", "recognised": False},
                                                 {"kind": "recycle-bin", "recognised": False}]},
            "discovery_pairs_exact_seed1": {"second": [{"kind": "big-chair", "recognised": True}]}}
    monkeypatch.setattr(ec, "evaluate_log", lambda log, folder, dp, sp, ev: (log_data(folder), figs[folder.name],
                                                                             tabs.get(folder.name, {})))
    swept: list[Path] = []

    def sweep(base, dp, sp, ev, work, workers=1):
        swept.append(work)
        return [{"param": "delta_C", "factor": f, "class_purity": p, "error": ""} for f, p in ((0.8, 0.9), (1.2, 0.7))]

    monkeypatch.setattr(ec, "run_sweep", sweep)
    ev = ClassesEvalParams(seeds=(1, 2), twins_seed=1, pairs_seeds=(1,))
    r = ec.evaluate_classes(tmp_path, None, work=tmp_path / "w", ev=ev)
    assert r["discovery_twins_seed1.class_purity"] == 0.5
    assert r["class_purity_min"] == pytest.approx(0.5) and r["class_purity_mean"] == pytest.approx(0.7875)
    assert r["circled_total"] == 4 and r["circled_complete_share"] == pytest.approx(3 / 4)
    assert r["sweep_runs"] == 2 and r["sweep_purity_min"] == pytest.approx(0.7)
    assert swept == [tmp_path / "w" / "discovery_pairs_seed1"] and r["sweep_log"] == "discovery_pairs_seed1"
    assert r["trackers_joining_a_class_total"] == 4 and r["class_purity_unmeasured_logs"] == 0
    assert r["second_instances_total"] == 0 and math.isnan(r["second_instances_recognised_share"])
    assert r["exact_second_instances_recognised_share"] == 1.0 and r["exact_second_instances_total"] == 3
    assert r["exact_class_purity_min"] == pytest.approx(0.2) and r["discovery_pairs_exact_seed1.class_purity"] == 0.2
    # second instances by kind, over the judged logs (the exact log's big-chair left out)
    kind = {k[len("second_instances_by_kind."):]: v for k, v in r.items() if k.startswith("second_instances_by_kind.")}
    assert kind == {"big-chair.total": 1, "big-chair.recognised": 0, "big-chair.recognised_share": 0.0,
                    "recycle-bin.total": 2, "recycle-bin.recognised": 1, "recycle-bin.recognised_share": 0.5}
    # one seed per log, not a null "seed" alone
    assert r["seeds"] == "1,2,1,1,1" and r["discovery_seed2.seed"] == 2 and r["seed"] is None
    # a discovery seed, or a sweep run, that classified nothing has no purity: the minimum over all of
    # them is then not measured (it was the minimum of the others, so the target could be met)
    figs["discovery_seed2"] = fig(float("nan"), 2, 1)
    monkeypatch.setattr(ec, "run_sweep", lambda *a, **k: [{"param": "delta_C", "factor": f, "class_purity": p,
                                                            "error": ""} for f, p in ((0.8, 0.9), (1.2, float("nan")))])
    r = ec.evaluate_classes(tmp_path, None, work=tmp_path / "w", ev=ev)
    assert math.isnan(r["class_purity_min"]) and r["class_purity_mean"] == pytest.approx((0.95 + 0.5 + 0.9) / 3)
    assert r["class_purity_unmeasured_logs"] == 1
    assert math.isnan(r["sweep_purity_min"]) and r["sweep_runs_without_purity"] == 1
    status = dict((w, ok) for w, _, ok in target_status(r))
    assert status["class purity ≥ 0.9 on every log"] is None
    assert status["±20 % sweep: class purity ≥ 0.8 everywhere"] is None
    figs.update({k: fig(0.9, 0, 0) for k in figs})
    r = ec.evaluate_classes(tmp_path, None, work=tmp_path / "w", ev=ev)
    assert math.isnan(r["circled_complete_share"])
    assert dict((w, ok) for w, _, ok in target_status(r))["every still object circled gets a complete model"] is None
