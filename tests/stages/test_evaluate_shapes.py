"""The shapes section's cross-validation helpers (thesis §5.6): stratified folds, accuracies and the
confusions they count."""

from __future__ import annotations

import numpy as np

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
