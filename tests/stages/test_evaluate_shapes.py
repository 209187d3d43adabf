"""The shapes section's cross-validation helpers (thesis §5.6): stratified folds, accuracies and the
confusions they count, the t-test and the targets; and the section's figures on the quick circling log."""

from __future__ import annotations

import numpy as np
import pytest

from stages.evaluate_shapes import cv_accuracies, stratified_folds


def _blocks(labels: list[str], twins: tuple[str, str]) -> np.ndarray:
    """f_C-like distances: 0.001 within a label, 1.0 between labels, 0.0005 between the two twins
    (closer than within: nearest neighbour cannot tell them apart)."""
    n = len(labels)
    D = np.ones((n, n))
    for i in range(n):
        for j in range(n):
            if labels[i] == labels[j]:
                D[i, j] = 0.001
            elif {labels[i], labels[j]} == set(twins):
                D[i, j] = 0.0005
    np.fill_diagonal(D, 0.0)
    return D


def test_stratified_folds_balance_labels_and_sizes() -> None:
    labels = [c for c in "abcd" for _ in range(5)]
    f = stratified_folds(labels, 5, np.random.default_rng(0))
    for k in range(5):
        got = sorted(lab for lab, g in zip(labels, f) if g == k)
        assert got == list("abcd")


def test_cv_accuracies_count_the_confused_pair_only() -> None:
    labels = [c for c in ("bin-a", "bin-b", "can", "chair") for _ in range(5)]
    D = _blocks(labels, ("bin-a", "bin-b"))
    errs: dict = {}
    nn, sy = cv_accuracies(D, labels, 0.01, 5, 4, 1, errs)
    assert nn.shape == sy.shape == (20,)
    wrong_nn = set(errs["nn"])
    wrong_sy = set(errs["symbolic"])
    assert wrong_nn <= {("bin-a", "bin-b"), ("bin-b", "bin-a")} and wrong_nn
    assert wrong_sy <= {("bin-a", "bin-b"), ("bin-b", "bin-a")}
    # one class holds both twins: each fold gets one of its two twin test items wrong
    assert np.allclose(sy, 0.75)
    assert sum(errs["symbolic"].values()) == 20
    # the errors' count matches the accuracies
    assert sum(errs["nn"].values()) == round(float(np.sum(1.0 - nn)) * 4)
    # well separated labels: no errors at all
    D2 = _blocks(labels, ("none", "none"))
    errs2: dict = {}
    nn2, sy2 = cv_accuracies(D2, labels, 0.01, 5, 2, 3, errs2)
    assert np.all(nn2 == 1.0) and np.all(sy2 == 1.0) and not errs2["nn"] and not errs2["symbolic"]


def _ring(name: str, seed: int, heading: float):
    from simulator.laser import LaserParams
    from simulator.views import ring_views
    from stages.align import Scan, ShapeModel

    T, ranges, labels = ring_views(name, 8, 1.2, heading, np.random.default_rng(seed))
    scans = tuple(Scan.from_labels(r, lab, 1, LaserParams().angles) for r, lab in zip(ranges, labels))
    return ShapeModel(scans, T)


def test_dc_matrix_is_symmetric_and_tells_objects_apart() -> None:
    from stages.evaluate_shapes import dc_matrix

    models = [_ring("dell-box", 1, 0.3), _ring("dell-box", 2, 1.1), _ring("garbage-can", 3, 0.0)]
    used = [np.ones(len(m), dtype=bool) for m in models]
    D = dc_matrix(models, used, jobs=1)
    assert np.allclose(D, D.T) and np.all(np.diag(D) == 0.0)
    # two observations of the box, turned differently, are nearer than the box and the round can
    assert D[0, 1] < 0.33 < D[0, 2] and D[0, 1] < D[1, 2]
    # the thinned-out model (every other scan) still finds the same object
    half = [u.copy() for u in used]
    half[1][1::2] = False
    assert dc_matrix(models, half, jobs=1)[0, 1] < 0.33


def test_stratified_folds_are_balanced_in_size_when_labels_are_fewer_than_folds() -> None:
    # three labels of two items, three folds: each label's deal starts where the last one stopped
    # (a: 0, 1; b: 2, 0; c: 1, 2), so every fold gets two items, never one fold four and another none
    labels = [c for c in "abc" for _ in range(2)]
    f = stratified_folds(labels, 3, np.random.default_rng(0))
    assert np.bincount(f, minlength=3).tolist() == [2, 2, 2]


def test_symbolic_accuracy_depends_on_delta() -> None:
    # two labels 0.05 apart (0.001 within): δ 0.01 keeps them in their own classes (every prediction
    # right); δ 0.1 joins all into one class whose majority label is one of the two, so each fold's
    # two test items (one of each label) are half wrong. Nearest neighbour does not use δ.
    labels = [c for c in "ab" for _ in range(5)]
    D = np.where(np.equal.outer(labels, labels), 0.001, 0.05)
    np.fill_diagonal(D, 0.0)
    nn, sy = cv_accuracies(D, labels, 0.01, 5, 2, 1)
    assert np.all(nn == 1.0) and np.all(sy == 1.0)
    nn, sy = cv_accuracies(D, labels, 0.1, 5, 2, 1)
    assert np.all(nn == 1.0) and np.allclose(sy, 0.5)


def test_paired_t_test_p_values() -> None:
    from stages.evaluate_shapes import _ttest

    a = np.array([0.9, 0.8, 1.0])
    assert _ttest(a, a.copy()) == 1.0  # identical accuracies: no difference at all
    assert _ttest(a, a - 0.1) == 0.0  # the same nonzero difference in every fold
    assert np.isnan(_ttest(np.array([0.9]), np.array([0.8])))  # one fold: no test
    # differences 0.2, 0, 0.4: mean 0.2, sd 0.2, t = 0.2 / (0.2 / √3) = √3 on 2 degrees of freedom;
    # the two-sided p of Student's t with 2 dof is 1 − |t| / √(t² + 2) = 1 − √3 / √5
    assert _ttest(a, np.array([0.7, 0.8, 0.6])) == pytest.approx(1 - np.sqrt(3 / 5))


def test_the_corrected_resampled_t_test() -> None:
    """Nadeau and Bengio's correction: the variance of the mean difference is (1/J + 1/(k − 1))·s², not
    s²/J. Differences 0.2, 0, 0.4 over J = 3 folds of k = 3: t = 0.2 / √((1/3 + 1/2)·0.04) = √1.2 on
    2 dof, p = 1 − |t| / √(t² + 2) = 1 − √(1.2 / 3.2); plain, t = √3 (above). Direction does not
    matter to p (two-tailed); the gain figure says which way."""
    from stages.evaluate_shapes import _ttest, _ttest_corrected

    a, b = np.array([0.9, 0.8, 1.0]), np.array([0.7, 0.8, 0.6])
    assert _ttest_corrected(a, b, 3) == pytest.approx(1 - np.sqrt(1.2 / 3.2))
    assert _ttest_corrected(b, a, 3) == _ttest_corrected(a, b, 3)
    assert _ttest_corrected(a, b, 3) > _ttest(a, b)          # wider: fewer effective samples
    assert _ttest_corrected(a, a.copy(), 3) == 1.0 and _ttest_corrected(a, a - 0.1, 3) == 0.0
    assert np.isnan(_ttest_corrected(np.array([0.9]), np.array([0.8]), 5))


def test_shapes_targets_directions_and_thresholds() -> None:
    from stages.evaluate_shapes import SHAPES_TARGETS, shapes_target_status

    keys = [k for k, _, _, _ in SHAPES_TARGETS]
    assert keys == [
        "max_exterior_error_m",
        "max_exterior_error_no_rejection_m",
        "median_pose_error_aligned_m",
        "perimeter_sigma_max_cm",
        "table_5_2_separable_except_bins",
        "localisation_error_median_m",
        "localisation_error_max_m",
        "nn_accuracy_fc_aligned",
        "symbolic_accuracy_fc_aligned",
        "nn_accuracy_gain_fc_aligned",
        "ttest_p_nn_corrected",
        "seconds_total",
    ]
    good = [0.002, 0.004, 0.005, 1.3, 1, 0.005, 0.01, 0.99, 0.95, 0.2, 0.001, 30.0]
    bad = [0.02, 0.3, 0.02, 3.0, 0, 0.02, 0.05, 0.8, 0.7, -0.2, 0.03, 900.0]
    # at the threshold: "< 1 cm", "< 1 cm typical", "higher" and "p < .01" are strict, the others are not
    edge = [0.01, 0.01, 0.01, 2.3, 1, 0.01, 0.03, 0.95, 0.90, 0.0, 0.01, 600.0]
    for values, want in (
        (good, [True] * 12),
        (bad, [False] * 12),
        (edge, [False, False, True, True, True, False, True, True, True, False, False, True]),
    ):
        assert [ok for _, _, ok in shapes_target_status(dict(zip(keys, values)))] == want
    assert all(ok is None for _, _, ok in shapes_target_status({}))


@pytest.fixture(scope="module")
def quick_shapes(tmp_path_factory: pytest.TempPathFactory):
    """The shapes section on the quick circling log (four objects × five observations), seed 1; a
    short cross-validation (2 repeats) and one Nelder–Mead model: about 20 s."""
    from simulator.scenario import simulate
    from stages.evaluate import run_section
    from stages.evaluate_shapes import ShapesEvalParams

    d = tmp_path_factory.mktemp("shapes")
    simulate("circling_quick", 1, d / "cq.mcap")
    res = run_section("shapes", d / "cq.mcap", None, work=d / "w", ev=ShapesEvalParams(repeats=2, jobs=1, nm_models=1))
    return res, d


def test_shapes_section_figures_are_those_of_the_models_table(quick_shapes) -> None:
    """The published figures recomputed from the section's own models.parquet: the largest and the
    median exterior error after alignment over the models, the largest perimeter σ (sample σ,
    n − 1) over objects, and the median aligned pose error over every used scan of every model."""
    import pyarrow.parquet as pq

    from stages.align import pose_errors
    from stages.evaluate import read_ground_truth
    from stages.structural import load_models

    res, d = quick_shapes
    T = pq.read_table(d / "w" / "models.parquet").to_pydict()
    assert res["n_models"] == len(T["model_id"]) == 20 and res["n_objects"] == 4 and res["n_models_duplicate"] == 0
    e1 = np.array(T["max_exterior_after"])
    assert res["max_exterior_error_m"] == pytest.approx(e1.max())
    assert res["median_exterior_error_after_m"] == pytest.approx(np.median(e1))
    assert res["n_models_exterior_below_1cm"] == int(np.sum(e1 < 0.01))
    gt = read_ground_truth(d / "cq.mcap")
    obj = np.array([gt.name[e].split("#")[0] for e in T["entity_id"]])
    per = np.array(T["hull_perimeter"]) * 100
    sig = {o: per[obj == o].std(ddof=1) for o in set(obj)}
    assert len(sig) == 4 and all((obj == o).sum() == 5 for o in sig)
    assert res["perimeter_sigma_max_cm"] == pytest.approx(max(sig.values()))
    # Table 5.1's rows are figures of their own, the same numbers
    for o in sig:
        assert res[f"table_5_1.{o}.n"] == 5
        assert res[f"table_5_1.{o}.perimeter_cm"] == pytest.approx(per[obj == o].mean())
        assert res[f"table_5_1.{o}.perimeter_sigma_cm"] == pytest.approx(sig[o])
    assert sum(k.startswith("table_5_2.") and k.endswith(".fc_min_m2") for k in res) == 4 * 5 // 2
    # Table 5.2's pairs named in alphabetical order, whatever order the objects came in
    assert all(k.split(".")[1] <= k.split(".")[2] for k in res if k.startswith("table_5_2.") and k.count(".") == 3)
    # Figs. 5.3-5.5's rows, one per model, are figures of their own: the models table's numbers
    for k, e in enumerate(T["entity_id"]):
        name = gt.name[e].replace("#", "_")
        assert res[f"models.{name}.max_exterior_after_m"] == pytest.approx(T["max_exterior_after"][k])
        assert res[f"models.{name}.bv_after_m2"] == pytest.approx(T["bv_after"][k])
        assert res[f"models.{name}.scans_used"] == T["n_scans_used"][k]
    # the same models with no scan dropped as inconsistent, built again here: none dropped, and none better
    from dataclasses import replace

    from stages.structural import StructuralParams, build_folder_models

    plain = build_folder_models(d / "w", replace(StructuralParams(), reject_rounds=0)).models
    assert len(plain) == 20 and all(m.n_inconsistent == 0 for m in plain)
    e_plain = {(tuple(m.obs.tracker_ids), int(m.obs.times_ns[0])): m.result.max_exterior_after for m in plain}
    assert len(e_plain) == 20                       # one observation each (tracker ids alone repeat)
    assert res["max_exterior_error_no_rejection_m"] == pytest.approx(max(e_plain.values()))
    assert res["n_models_exterior_below_1cm_no_rejection"] == sum(v < 0.01 for v in e_plain.values())
    for k, e in enumerate(T["entity_id"]):
        e0 = e_plain[(tuple(T["tracker_ids"][k]), T["start_time_ns"][k])]
        assert res[f"models.{gt.name[e].replace('#', '_')}.max_exterior_no_rejection_m"] == pytest.approx(e0)
        if T["n_scans_inconsistent"][k] == 0:    # nothing was dropped: the same model
            assert e0 == pytest.approx(T["max_exterior_after"][k])
    # Table 5.3 against the truth: one figure per trial, their median and largest published, and within a
    # few cm of the truth (a frame mixed up, e.g. the object's pose left out, is off by metres)
    vt = np.array([v for k, v in res.items() if k.startswith("table_5_3.") and k.endswith(".position_error_truth_m")])
    assert vt.size == res["localisation_trials"] and np.isfinite(vt).all()
    assert res["localisation_error_truth_median_m"] == pytest.approx(np.median(vt)) and vt.max() < 0.05
    _, models = load_models(d / "w", aligned=True)
    errs = []
    for k, M in enumerate(models):
        u = np.asarray(T["used"][k], dtype=bool)
        truth = np.c_[T["true_x"][k], T["true_y"][k], T["true_theta"][k]]
        errs.append(pose_errors(M.poses[u], truth[u])[0])
    assert res["median_pose_error_aligned_m"] == pytest.approx(np.median(np.concatenate(errs)))
    assert res["max_model_median_pose_error_aligned_m"] == pytest.approx(max(np.median(e) for e in errs))


def test_one_model_per_object_and_the_rest_counted_once() -> None:
    from stages.evaluate_shapes import object_models

    # rows: bin (entity 3) twice, tracked 40 and 55 scans; a pedestrian (7); no entity; background (0);
    # the chair (5); an id the ground truth does not know (9, taken as an object). The bin's longer
    # model is kept; the pedestrian, None and 0 are non-object models, not duplicates: 7 rows = 4 + 3 + 0 + 1
    ids = [3, 7, None, 3, 0, 5, 9]
    scans = [40, 80, 10, 55, 20, 30, 12]
    keep, n_non, n_dup = object_models(ids, scans, {3: "object", 5: "object", 7: "pedestrian"})
    assert keep == [3, 5, 6] and n_non == 3 and n_dup == 1
    # a tie keeps the first
    assert object_models([3, 3], [40, 40], {3: "object"}) == ([0], 0, 1)


def test_the_shapes_section_refuses_a_log_that_is_not_a_circling_one(discovery_log, tmp_path) -> None:
    """A discovery log was scored, every verdict "ok" (R19): refused before any work, naming the log."""
    from stages.errors import InputError
    from stages.evaluate import run_section

    with pytest.raises(InputError, match=f"{discovery_log}: a discovery log, not a circling one: the shapes section"):
        run_section("shapes", discovery_log, tmp_path / "out", work=tmp_path / "w")
    assert not (tmp_path / "out").exists() and not (tmp_path / "w").exists()
