"""Online shape classes (stages.classify, thesis §4.2.4, eq. 4.2)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from stages.artifacts import read_table, write_table
from stages.classify import (ASSIGNMENTS_FILE, CLASSES_FILE, CLASSES_SCHEMA, NO_CLASS, UNCERTAIN, ShapeClass,
                             ShapeImage, align_partial, classify, classify_images, classes_table, d_C,
                             d_D_matrices, d_prime, read_assignments, read_classes, rotate_image, write_classes)
from stages.errors import InputError, OutputError
from stages.perceive_shapes import (ShapeParams, apply_transform, build_shape_models, d_D,
                                    standard_image)

EPS = 0.05


# --- d', d_C ---------------------------------------------------------------------------------------

def test_d_prime_and_d_C_hand_computed():
    V = [np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])]
    W = [np.array([[0.0, 0.0]]), np.array([[0.0, 0.02]])]
    # v1 = (0,0): d_D 0 against w1; v2 = (1,0): 1 against both          → d'(V,W) = (0 + 1)/2
    assert d_prime(V, W, EPS) == pytest.approx(0.5)
    # w1: 0 against v1; w2 = (0,0.02): 0.02/0.05 = 0.4 against v1, 1 against v2 → d'(W,V) = (0 + 0.4)/2
    assert d_prime(W, V, EPS) == pytest.approx(0.2)
    assert d_C(V, W, EPS) == pytest.approx(0.5) == d_C(W, V, EPS)
    assert d_prime([], W, EPS) == 0.0 and d_prime(V, [], EPS) == 1.0


def test_d_prime_subset_property():
    rng = np.random.default_rng(0)
    W = [rng.uniform(-0.3, 0.3, size=(12, 2)) for _ in range(6)]
    V = W[1:4]
    assert d_prime(V, W, EPS) == 0.0        # V ⊂ W
    assert d_prime(W, V, EPS) > 0.1         # but not the other way
    assert d_C(V, W, EPS) == pytest.approx(d_prime(W, V, EPS))


def test_d_D_matrices_against_d_D():
    rng = np.random.default_rng(1)
    for _ in range(50):
        V = [rng.random((int(rng.integers(0, 5)), 2)) for _ in range(int(rng.integers(0, 5)))]
        W = [rng.random((int(rng.integers(0, 5)), 2)) for _ in range(int(rng.integers(0, 5)))]
        A, B = d_D_matrices(V, W, 0.3)
        assert A.shape == (len(V), len(W)) and B.shape == (len(W), len(V))
        for a, v in enumerate(V):
            for b, w in enumerate(W):
                assert A[a, b] == pytest.approx(d_D(v, w, 0.3))
                assert B[b, a] == pytest.approx(d_D(w, v, 0.3))


def test_d_C_residual_rotations():
    V = [np.array([[0.0, 0.2], [0.05, 0.2], [0.1, 0.25]]), np.array([[0.0, -0.3], [0.02, -0.28]])]
    W = rotate_image(V, math.pi)
    assert d_C(V, W, EPS, rotations=1) > 0.9
    assert d_C(V, W, EPS, rotations=2) == pytest.approx(0.0, abs=1e-12)
    assert d_C(V, rotate_image(V, math.pi / 2), EPS, rotations=4) == pytest.approx(0.0, abs=1e-12)


def test_align_partial_recovers_a_subset():
    square = _outline(0.4, 0.4)
    W = _split_views(square, 6)
    V = [apply_transform(w, 0.2, 0.05, -0.04) for w in W[:3]]   # half the views, moved
    assert d_prime(V, W, EPS) > 0.5
    d, angle, t = align_partial(V, W, ShapeParams(epsilon=EPS))
    assert d < 0.05


# --- online classes --------------------------------------------------------------------------------

def _outline(w: float, h: float, step: float = 0.01) -> np.ndarray:
    xs = np.arange(-w / 2, w / 2 + 1e-9, step)
    ys = np.arange(-h / 2, h / 2 + 1e-9, step)
    return np.concatenate([np.c_[xs, np.full_like(xs, -h / 2)], np.c_[np.full_like(ys, w / 2), ys],
                           np.c_[xs[::-1], np.full_like(xs, h / 2)], np.c_[np.full_like(ys, -w / 2), ys[::-1]]])


def _circle(r: float, n: int = 120) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return r * np.c_[np.cos(a), np.sin(a)]


def _split_views(outline: np.ndarray, k: int) -> list[np.ndarray]:
    """k overlapping 'snapshots' of an outline, each a contiguous third of it."""
    n = len(outline)
    return [outline[np.arange(i * n // k, i * n // k + n // 3) % n] for i in range(k)]


def image(model_id: int, tracker_id: int, outline: np.ndarray, t_s: float, complete: bool = True,
          n_buckets: int = 6, k: int = 6) -> ShapeImage:
    snaps = _split_views(outline, k)
    return ShapeImage(model_id, tracker_id, complete, n_buckets if complete else n_buckets, int(t_s * 1e9),
                      tuple(snaps))


P = ShapeParams()


def test_classes_created_and_assigned():
    box, box2, disc = _outline(0.6, 0.4), _outline(0.61, 0.41), _circle(0.3)
    ims = [image(0, 10, box, 1.0), image(1, 11, disc, 2.0), image(2, 12, box2, 3.0)]
    res = classify_images(ims, P)
    a = {x.tracker_id: x for x in res.assignments}
    assert [c.class_id for c in res.classes] == [0, 1]
    assert a[10].decision == "new-class" and a[10].class_id == 0 and a[10].candidates == ()
    assert a[11].decision == "new-class" and a[11].class_id == 1
    assert a[11].candidates == (0,) and a[11].distances[0] > P.delta_C and a[11].metric == "d_C"
    assert a[12].decision == "matched" and a[12].class_id == 0 and a[12].candidates == (0, 1)
    assert a[12].distances[0] < P.delta_C < a[12].distances[1]
    assert [c.n_members for c in res.classes] == [2, 1]
    assert res.classes[0].prototype.model_id == 0       # the founder stays the prototype
    assert res.counts()["new_class"] == 2 and res.counts()["matched"] == 1


def test_uncertain_when_several_prototypes_are_close():
    a, b = ShapeClass(0, image(100, 1, _circle(0.30), 0.0)), ShapeClass(1, image(101, 2, _circle(0.32), 0.0))
    res = classify_images([image(0, 7, _circle(0.31), 1.0)], P, classes=[a, b])
    x = res.assignments[0]
    assert x.decision == "uncertain" and x.class_id == UNCERTAIN
    assert all(d < P.delta_C for d in x.distances) and len(res.classes) == 2
    assert [c.n_members for c in res.classes] == [1, 1]


def test_tracker_keeps_its_class():
    box, disc = _outline(0.6, 0.4), _circle(0.3)
    # tracker 5: first a box model, later (after a "move") a disc-like model; it stays a box
    ims = [image(0, 5, box, 1.0), image(1, 5, disc, 5.0), image(2, 6, disc, 6.0)]
    res = classify_images(ims, P)
    a = {x.tracker_id: x for x in res.assignments}
    assert a[5].class_id == 0 and a[5].model_id == 0
    assert a[6].decision == "new-class" and a[6].class_id == 1   # tracker 5's disc model founded nothing


def test_uncertain_then_decided_by_a_later_model():
    a, b = ShapeClass(0, image(100, 1, _circle(0.30), 0.0)), ShapeClass(1, image(101, 2, _circle(0.32), 0.0))
    ims = [image(0, 7, _circle(0.31), 1.0), image(1, 7, _outline(0.6, 0.4), 2.0)]
    x = classify_images(ims, P, classes=[a, b]).assignments[0]
    assert x.decision == "new-class" and x.class_id == 2 and x.model_id == 1


def test_incomplete_models():
    box = _outline(0.6, 0.4)
    proto = ShapeClass(0, image(100, 1, box, 0.0))
    views = _split_views(box, 6)
    half = ShapeImage(0, 8, False, 3, 10**9, tuple(apply_transform(v, 0.1, 0.03, 0.02) for v in views[:3]))
    few = ShapeImage(1, 9, False, 2, 10**9, tuple(views[:2]))
    odd = ShapeImage(2, 10, False, 4, 10**9, tuple(_split_views(_circle(0.5), 6)[:4]))
    res = classify_images([half, few, odd], P, classes=[proto])
    a = {x.tracker_id: x for x in res.assignments}
    assert a[8].decision == "matched-incomplete" and a[8].class_id == 0 and a[8].metric == "d'"
    assert a[8].distances[0] < P.delta_C
    assert a[9].decision == "amorphous" and a[9].class_id == NO_CLASS and a[9].metric == ""  # too few buckets
    assert a[10].decision == "amorphous" and a[10].class_id == NO_CLASS and a[10].distances[0] > P.delta_C
    assert len(res.classes) == 1 and res.classes[0].n_members == 2   # incomplete models found no class
    alone = classify_images([half], P)
    assert alone.assignments[0].decision == "amorphous" and alone.classes == []



def test_distances_spread_over_processes_give_the_same_classes():
    """The pipeline's last class-set links compute an image's distances to the prototypes in its
    idle pool (``map_fn``); the assignments and classes are the very same as computed here."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    box, disc = _outline(0.6, 0.4), _circle(0.3)
    seeds = [ShapeClass(0, image(100, 1, box, 0.0)), ShapeClass(1, image(101, 2, disc, 0.0)),
             ShapeClass(2, image(102, 3, _outline(0.3, 0.3), 0.0))]
    views = _split_views(box, 6)
    half = ShapeImage(0, 8, False, 3, 10**9, tuple(apply_transform(v, 0.1, 0.03, 0.02) for v in views[:3]))
    ims = [half, image(1, 9, _outline(0.61, 0.41), 2.0), image(2, 10, _circle(0.5), 3.0)]
    jobs: list[int] = []
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as pool:
        def spread(f, xs):
            xs = list(xs)
            jobs.append(len(xs))
            return pool.map(f, xs)

        got = classify_images(ims, P, classes=seeds, map_fn=spread)
    ref = classify_images(ims, P, classes=seeds)
    assert jobs == [3, 3, 3]                      # every image against the three prototypes, in processes
    assert got.assignments == ref.assignments     # distances equal to the last bit, decisions alike
    assert [x.decision for x in got.assignments] == ["matched-incomplete", "matched", "new-class"]
    assert [(c.class_id, c.n_members) for c in got.classes] == [(c.class_id, c.n_members) for c in ref.classes]

# --- persistence -----------------------------------------------------------------------------------

def test_classes_round_trip_and_seed_a_new_run(tmp_path: Path):
    box, disc = _outline(0.6, 0.4), _circle(0.3)
    run1 = classify_images([image(0, 10, box, 1.0), image(1, 11, disc, 2.0)], P, origin="run1")
    f = tmp_path / "classes.parquet"
    write_classes(run1.classes, f, P)
    got, warnings = read_classes(f, P)
    assert warnings == []
    assert [c.class_id for c in got] == [0, 1] and [c.origin for c in got] == ["run1", "run1"]
    for a, b in zip(run1.classes, got):
        assert a.n_members == b.n_members and a.prototype.model_id == b.prototype.model_id
        assert len(a.prototype.snapshots) == len(b.prototype.snapshots)
        for s, t in zip(a.prototype.snapshots, b.prototype.snapshots):
            assert np.array_equal(s, t)
    run2 = classify_images([image(0, 1, _outline(0.6, 0.41), 1.0), image(1, 2, _circle(0.15), 2.0)], P,
                           classes=got, origin="run2")
    a = {x.tracker_id: x for x in run2.assignments}
    assert a[1].decision == "matched" and a[1].class_id == 0
    assert a[2].decision == "new-class" and a[2].class_id == 2
    assert [c.n_members for c in run2.classes] == [2, 1, 1] and run2.classes[2].origin == "run2"
    _, warnings = read_classes(f, ShapeParams(epsilon=0.08))
    assert warnings and "epsilon" in warnings[0]


def test_incompatible_classes_file(tmp_path: Path):
    f = tmp_path / "old.parquet"
    write_table(classes_table([]), f, CLASSES_SCHEMA, "classes", extra={"classes_format": 99})
    with pytest.raises(InputError, match=r"old.parquet: classes format 99 .* reads format 1"):
        read_classes(f)
    g = tmp_path / "other.parquet"
    write_table(pa.table({"x": [1]}), g, pa.schema([("x", pa.int64())]), "tracks")
    with pytest.raises(InputError, match="not a classes file"):
        read_classes(g)
    with pytest.raises(InputError, match="no such file"):
        read_classes(tmp_path / "missing.parquet")
    h = tmp_path / "text.parquet"
    h.write_text("not parquet")
    with pytest.raises(InputError, match="not a Parquet file"):
        read_classes(h)


# --- realistic: catalogue objects circled in the simulator ----------------------------------------

# the simulated circling of a catalogue object is shared with the shape-model tests
from test_perceive_shapes import circle_views  # noqa: E402


@pytest.fixture(scope="module")
def learned() -> dict[str, ShapeImage]:
    """Complete models of two recycle-bins (different poses, noise) and a dell-box."""
    out = {}
    for key, (name, pose, seed, tid) in {"bin_a": ("recycle-bin", (2.0, 1.0, 0.3), 1, 1),
                                         "bin_b": ("recycle-bin", (-1.0, 3.0, 2.2), 4, 2),
                                         "box": ("dell-box", (0.5, -2.0, 1.0), 7, 3)}.items():
        obs = circle_views(name, pose, seed=seed, sid0=1000 * tid, t0_ns=tid * 100 * 10**9)
        models, _ = build_shape_models([(tid, obs)], P)
        m = max(models, key=lambda m: len(m.snapshots))
        assert m.complete, key
        im = standard_image([s.points for s in m.snapshots], P)
        out[key] = ShapeImage(m.model_id, tid, True, int(m.buckets.sum()), m.complete_ns, tuple(im.snapshots))
    return out


def test_recycle_bins_share_a_class_and_the_box_does_not(learned):
    same = d_C(learned["bin_a"].snapshots, learned["bin_b"].snapshots, P.epsilon, P.image_rotations)
    other = d_C(learned["bin_a"].snapshots, learned["box"].snapshots, P.epsilon, P.image_rotations)
    other_b = d_C(learned["bin_b"].snapshots, learned["box"].snapshots, P.epsilon, P.image_rotations)
    assert same < P.delta_C < min(other, other_b), (same, other, other_b)
    res = classify_images(list(learned.values()), P)
    a = {x.tracker_id: x for x in res.assignments}
    assert a[1].decision == "new-class" and a[2].decision == "matched" and a[2].class_id == a[1].class_id
    assert a[3].decision == "new-class" and a[3].class_id != a[1].class_id
    assert len(res.classes) == 2


# --- the shell and the CLI ------------------------------------------------------------------------

def _shapes_folder(folder: Path, n: int = 3) -> None:
    """A folder with shapes.parquet holding two box trackers and a disc (written by the shell's
    own table builder from synthetic models); ``n``: only the first ``n`` of them."""
    from stages.perceive_shapes import (SHAPES_FILE, SHAPES_SCHEMA, ModelSnapshot, ShapeModel, ShapesResult,
                                        shapes_table)

    models, images = [], []
    for mid, (tid, outline) in enumerate([(1, _outline(0.6, 0.4)), (2, _outline(0.61, 0.4)), (3, _circle(0.3))][:n]):
        snaps = _split_views(apply_transform(outline, 0.4 * mid, mid, 0.0), 6)
        m = ShapeModel(mid, tid, 6, mid * 10**9, mid * 10**9 + 5, complete_ns=mid * 10**9 + 5,
                       end_reason="track-ended")
        m.snapshots = [ModelSnapshot(10 * mid + k, mid * 10**9 + k, s, 2 * math.pi * k / 6 + 0.1, k)
                       for k, s in enumerate(snaps)]
        models.append(m)
        images.append(standard_image(snaps, P))
    folder.mkdir(parents=True, exist_ok=True)
    write_table(shapes_table(ShapesResult(models, images, [])), folder / SHAPES_FILE, SHAPES_SCHEMA, "shapes")


def test_classify_shell(tmp_path: Path):
    _shapes_folder(tmp_path)
    res = classify(tmp_path)
    t = read_assignments(tmp_path / ASSIGNMENTS_FILE).to_pylist()
    assert [r["tracker_id"] for r in t] == [1, 2, 3]
    assert [r["decision"] for r in t] == ["new-class", "matched", "new-class"]
    assert t[1]["class_id"] == t[0]["class_id"] == 0 and t[2]["class_id"] == 1
    assert len(t[2]["candidate_distances"]) == 1 and t[2]["candidate_class_ids"] == [0]
    got, _ = read_classes(tmp_path / CLASSES_FILE)
    assert [c.n_members for c in got] == [2, 1] and got[0].origin == str(tmp_path)
    assert len(res.classes) == 2
    with pytest.raises(OutputError, match="already exists"):
        classify(tmp_path)
    before = (tmp_path / CLASSES_FILE).read_bytes()
    with pytest.raises(OutputError, match=f"{tmp_path / CLASSES_FILE}: is an input of this command"):
        classify(tmp_path, classes_file=tmp_path / CLASSES_FILE, force=True)   # --force replaces results only
    assert (tmp_path / CLASSES_FILE).read_bytes() == before
    # the classes of this run seed the next: the same shapes now all match
    other = tmp_path / "next"
    _shapes_folder(other)
    res2 = classify(other, classes_file=tmp_path / CLASSES_FILE)
    assert [a.decision for a in res2.assignments] == ["matched", "matched", "matched"]
    assert [c.n_members for c in res2.classes] == [4, 2]


def test_classify_shell_errors(tmp_path: Path):
    with pytest.raises(InputError, match="shapes.parquet: no such file.*learn-shapes"):
        classify(tmp_path)
    _shapes_folder(tmp_path)
    bad = tmp_path / "bad.parquet"
    write_table(classes_table([]), bad, CLASSES_SCHEMA, "classes", extra={"classes_format": 0})
    with pytest.raises(InputError, match="classes format 0"):
        classify(tmp_path, classes_file=bad)
    assert not (tmp_path / CLASSES_FILE).exists() and not (tmp_path / ASSIGNMENTS_FILE).exists()


def _with_a_nan_point(path: Path, row: int) -> None:
    """Rewrite an artifact (metadata kept) with the first x of row ``row`` NaN."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    xs = t["xs"].to_pylist()
    xs[row][0] = float("nan")
    pq.write_table(t.set_column(t.schema.get_field_index("xs"), "xs", pa.array(xs, t.schema.field("xs").type)),
                   path)


def test_classify_refuses_points_that_are_not_finite(tmp_path: Path):
    from stages.perceive_shapes import SHAPES_FILE, SHAPES_SCHEMA

    _shapes_folder(tmp_path / "seed")
    classify(tmp_path / "seed")
    seed = tmp_path / "seed" / CLASSES_FILE
    _with_a_nan_point(seed, 1)
    _shapes_folder(tmp_path / "run")
    with pytest.raises(InputError, match=f"{seed}: class 1: a point is not finite \\(NaN or inf in xs or ys\\)"):
        classify(tmp_path / "run", classes_file=seed)
    _with_a_nan_point(tmp_path / "run" / SHAPES_FILE, 2)
    model = read_table(tmp_path / "run" / SHAPES_FILE, SHAPES_SCHEMA, "shapes")["model_id"][2].as_py()
    with pytest.raises(InputError, match=f"{tmp_path / 'run' / SHAPES_FILE}: model {model}: a point is not finite"):
        classify(tmp_path / "run")
    assert not (tmp_path / "run" / CLASSES_FILE).exists()


def test_classify_starts_no_more_processes_than_prototypes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A huge --workers starts one process per image and seed class at most (the same classes)."""
    import contextlib

    import stages.workers

    asked = []

    @contextlib.contextmanager
    def inline(workers: int):
        asked.append(workers)

        class Inline:
            def submit(self, fn, *args):
                return fn(*args)

            def map(self, fn, *its):
                return map(fn, *its)
        yield Inline()
    monkeypatch.setattr(stages.workers, "spawn_pool", inline)
    _shapes_folder(tmp_path)
    res = classify(tmp_path, workers=100_000)
    assert asked == [3] and [a.decision for a in res.assignments] == ["new-class", "matched", "new-class"]


def test_classify_pool_only_with_prototypes_to_compare(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """workers > 1 starts no processes for one image and no seed classes (nothing to compare it with);
    with seed classes, the same image's distances go through the pool."""
    import stages.workers

    _shapes_folder(tmp_path / "seed")
    classify(tmp_path / "seed")
    _shapes_folder(tmp_path / "one", n=1)

    def refuse(workers: int):
        raise AssertionError("a pool was started")
    monkeypatch.setattr(stages.workers, "spawn_pool", refuse)
    res = classify(tmp_path / "one", workers=2)
    assert [a.decision for a in res.assignments] == ["new-class"]
    with pytest.raises(AssertionError, match="a pool was started"):
        classify(tmp_path / "one", workers=2, force=True, classes_file=tmp_path / "seed" / CLASSES_FILE)


def test_cli_classify(tmp_path: Path):
    from typer.testing import CliRunner

    from opal_cli.main import app

    runner = CliRunner()
    _shapes_folder(tmp_path)
    r = runner.invoke(app, ["classify", str(tmp_path), "--figure"])
    assert r.exit_code == 0, r.output
    assert "3 trackers → 2 classes; 2 new, 1 matched" in r.output
    assert (tmp_path / "fig_4_4.png").stat().st_size > 1000
    serial = read_assignments(tmp_path / ASSIGNMENTS_FILE)
    r = runner.invoke(app, ["classify", str(tmp_path), "--workers", "2", "--force"])
    assert r.exit_code == 0, r.output
    assert read_assignments(tmp_path / ASSIGNMENTS_FILE).equals(serial)   # distances and all
    r = runner.invoke(app, ["classify", str(tmp_path), "--workers", "0", "--force"])
    assert r.exit_code == 2 and "workers must be at least 1, not 0" in r.output
    bad = tmp_path / "bad.parquet"
    write_table(classes_table([]), bad, CLASSES_SCHEMA, "classes", extra={"classes_format": 99})
    r = runner.invoke(app, ["classify", str(tmp_path / "x"), "--classes", str(bad)])
    assert r.exit_code == 2 and "opal: error:" in r.output and r.output.strip().count("\n") == 0
    r = runner.invoke(app, ["classify", str(tmp_path), "--force", "--classes", str(bad)])
    assert r.exit_code == 2 and "classes format 99" in r.output
    # a missing --classes file is the error, not the existing result it would have replaced
    r = runner.invoke(app, ["classify", str(tmp_path), "--classes", str(tmp_path / "none.parquet")])
    assert r.exit_code == 2 and "none.parquet: no such file" in r.output
    r = runner.invoke(app, ["learn-shapes", str(tmp_path), "--force"])
    assert r.exit_code == 2 and "snapshots.parquet: no such file" in r.output


def test_sparse_d_prime_equals_the_dense_one():
    """align_partial's d' from the point pairs within ε equals eq. 4.2's d' (empty snapshots too)."""
    from scipy.spatial import cKDTree

    from stages.classify import _flat, d_prime, d_prime_points

    rng = np.random.default_rng(3)
    for _ in range(100):
        V = [rng.normal(size=(int(rng.integers(0, 25)), 2)) * 0.2 for _ in range(int(rng.integers(1, 7)))]
        W = [rng.normal(size=(int(rng.integers(0, 25)), 2)) * 0.2 for _ in range(int(rng.integers(1, 7)))]
        eps = float(rng.uniform(0.02, 0.2))
        pv, _, sv = _flat(V)
        pw, snw, nw = _flat(W)
        assert d_prime_points(pv, sv, cKDTree(pw), snw, len(nw), eps) == pytest.approx(d_prime(V, W, eps), abs=1e-12)


def test_d_prime_points_reusing_its_arrays_gives_each_pose_its_own_value():
    """align_partial's evaluations share one DPrimeWork: nothing of one pose's pairs may stay for the next,
    whether the next has more pairs (the arrays grow), fewer, or none."""
    from scipy.spatial import cKDTree

    from stages.classify import DPrimeWork, _flat, d_prime_points

    rng = np.random.default_rng(5)
    V = [rng.normal(size=(n, 2)) * 0.2 for n in (12, 0, 30, 7)]
    W = [rng.normal(size=(n, 2)) * 0.2 for n in (20, 9, 0, 15)]
    pv, _, sv = _flat(V)
    pw, snw, nw = _flat(W)
    tree, eps = cKDTree(pw), 0.05
    work = DPrimeWork(len(pv), sv, snw, len(nw))
    for shift in (0.0, 0.3, 5.0, 0.02, 0.0, 1.0):   # the far shift (5 m) has no pair within ε
        moved = pv + shift
        fresh = d_prime_points(moved, sv, tree, snw, len(nw), eps)
        assert d_prime_points(moved, sv, tree, snw, len(nw), eps, work) == fresh
        assert 0.0 < fresh <= 1.0
    # no pair: V's three snapshots with points are wholly unexplained (1), its empty one costs 0
    assert d_prime_points(pv + 5.0, sv, tree, snw, len(nw), eps, work) == 0.75


# --- hand-made cases: rotations, alignment of partial images, the online rule ------------------------

PTS = np.array([[0.0, 0.0], [0.6, 0.0], [0.1, 0.5], [0.7, 0.8]])   # isolated points, no symmetry


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def test_rotate_image_turns_counter_clockwise():
    got = rotate_image([np.array([[1.0, 0.0], [0.0, 2.0]])], math.pi / 2)
    assert np.allclose(got[0], [[0.0, 1.0], [-2.0, 0.0]])


def test_kabsch_never_returns_a_reflection():
    from stages.classify import _kabsch

    R, _ = _kabsch(PTS, PTS * [-1.0, 1.0])                   # the best fit would be a mirror
    assert np.linalg.det(R) == pytest.approx(1.0)
    R, t = _kabsch(PTS, PTS @ _rot(0.4).T + [0.1, -0.2])
    assert np.allclose(R, _rot(0.4)) and np.allclose(t, [0.1, -0.2])


def test_d_prime_points_against_no_points_is_one():
    from scipy.spatial import cKDTree

    from stages.classify import d_prime_points

    empty = cKDTree(np.zeros((0, 2)))
    assert d_prime_points(PTS, np.array([4]), empty, np.zeros(0, dtype=np.int64), 1, EPS) == 1.0
    assert d_prime_points(PTS, np.array([4]), empty, np.zeros(0, dtype=np.int64), 1, EPS) == d_prime([PTS], [], EPS)


def test_align_partial_of_empty_images():
    assert align_partial([], [PTS], P)[0] == 0.0
    assert align_partial([np.zeros((0, 2))], [PTS], P)[0] == 0.0
    assert align_partial([PTS], [], P)[0] == 1.0


def test_align_partial_icp_starts_without_polish():
    p = ShapeParams(epsilon=EPS, polish_iterations=0)
    # shifted 12 cm: beyond ε, within the ICP's trim max(3ε, 0.1 m) = 0.15 m
    d, angle, t = align_partial([PTS + [0.12, 0.0]], [PTS], p)
    assert d == pytest.approx(0.0, abs=1e-9) and angle == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(t, [-0.12, 0.0])
    # turned by 0.1 rad about its centre: the transform p ↦ R(angle) p + t is the ICP's
    c = PTS.mean(axis=0)
    V = (PTS - c) @ _rot(-0.1).T + c
    d, angle, t = align_partial([V], [PTS], p)
    assert d == pytest.approx(0.0, abs=1e-9) and angle == pytest.approx(0.1)
    assert np.allclose(t, c - _rot(0.1) @ c)
    # turned by a half turn: found from the image_rotations start at π
    d, angle, t = align_partial([-PTS], [PTS], p)
    assert d == pytest.approx(0.0, abs=1e-9) and abs(angle) == pytest.approx(math.pi)


def test_align_partial_polishes_a_start_below_twice_delta_C():
    # no ICP: the start is 3 cm off, d' = 0.03/ε = 0.6, above δ_C (0.33) but below 2δ_C: polished
    p = ShapeParams(epsilon=EPS, icp_iterations=0)
    V = [PTS + [0.03, 0.0]]
    assert d_prime(V, [PTS], EPS) == pytest.approx(0.6)
    d, _, t = align_partial(V, [PTS], p)
    assert d < 0.1 and np.allclose(t, [-0.03, 0.0], atol=0.005)


def test_a_distance_of_exactly_delta_C_is_not_within_it():
    # the hand-computed pair: d_C = 0.5 exactly; "within δ_C" is d < δ_C
    V = (np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]]))
    W = (np.array([[0.0, 0.0]]), np.array([[0.0, 0.02]]))
    p = ShapeParams(epsilon=EPS, image_rotations=1, delta_C=0.5)
    ims = [ShapeImage(0, 1, True, 6, 10**9, V), ShapeImage(1, 2, True, 6, 2 * 10**9, W)]
    res = classify_images(ims, p)
    assert res.assignments[1].distances == (0.5,)
    assert [a.decision for a in res.assignments] == ["new-class", "new-class"]


def test_a_complete_model_without_snapshots_founds_no_class():
    box = _outline(0.6, 0.4)
    empty = ShapeImage(0, 3, True, 6, 10**9, ())
    res = classify_images([empty, image(1, 4, box, 2.0)], P)
    a = {x.tracker_id: x for x in res.assignments}
    assert a[3].decision == "amorphous" and a[3].class_id == NO_CLASS and a[3].metric == ""
    assert a[4].decision == "new-class" and a[4].class_id == 0 and len(res.classes) == 1


def test_classes_form_in_time_order_not_tracker_order():
    box, box2 = _outline(0.6, 0.4), _outline(0.61, 0.41)
    res = classify_images([image(0, 20, box, 1.0), image(1, 10, box2, 2.0)], P)
    a = {x.tracker_id: x for x in res.assignments}
    assert a[20].decision == "new-class" and a[20].class_id == 0
    assert a[10].decision == "matched" and a[10].class_id == 0
    assert res.classes[0].prototype.model_id == 0


def test_new_classes_count_on_from_the_largest_seeded_id():
    seed = ShapeClass(5, image(100, 1, _circle(0.3), 0.0))
    res = classify_images([image(0, 7, _outline(0.6, 0.4), 1.0)], P, classes=[seed])
    assert res.assignments[0].decision == "new-class" and res.assignments[0].class_id == 6
    assert [c.class_id for c in res.classes] == [5, 6]


def test_complete_models_are_compared_over_the_residual_rotations():
    # the same box turned by a quarter turn: its standard image's primary axis may be either one
    box = _outline(0.6, 0.4)
    turned = ShapeImage(1, 11, True, 6, 2 * 10**9, tuple(rotate_image(_split_views(box, 6), math.pi / 2)))
    res = classify_images([image(0, 10, box, 1.0), turned], P)
    assert res.assignments[1].decision == "matched" and res.assignments[1].distances[0] < 1e-9


def test_the_best_incomplete_model_of_a_tracker_is_the_one_classified():
    box = _outline(0.6, 0.4)
    proto = ShapeClass(0, image(100, 1, box, 0.0))
    views = _split_views(box, 6)
    three = ShapeImage(0, 8, False, 3, 10**9, tuple(views[:3]))
    four = ShapeImage(1, 8, False, 4, 2 * 10**9, tuple(views[:4]))
    res = classify_images([three, four], P, classes=[proto])
    assert res.assignments[0].model_id == 1 and res.assignments[0].decision == "matched-incomplete"
    # a tracker with no comparable model is amorphous with its largest model
    small = [ShapeImage(2, 9, False, 1, 10**9, tuple(views[:1])), ShapeImage(3, 9, False, 2, 10**9, tuple(views[:2]))]
    x = classify_images(small, P, classes=[proto]).assignments[0]
    assert x.decision == "amorphous" and x.model_id == 3 and x.metric == ""


def test_align_partial_icp_composes_its_steps():
    # W = R(−0.05) V + (0.05, 0): V's first point is nearer W's second point (8 cm from the first), so
    # the first ICP step pairs it wrongly; the second pairs all rightly and, composed with the first,
    # lands exactly (two ICP steps, no polish)
    W = np.array([[0.0, 0.0], [0.08, 0.0], [0.6, 0.1], [0.2, 0.7], [0.7, 0.6]])
    V = (W - [0.05, 0.0]) @ _rot(-0.05)
    assert np.allclose(V @ _rot(-0.05).T + [0.05, 0.0], W)
    p = ShapeParams(epsilon=EPS, polish_iterations=0, icp_iterations=2, image_rotations=1)
    d, angle, t = align_partial([V], [W], p)
    assert d == pytest.approx(0.0, abs=1e-9) and angle == pytest.approx(-0.05) and np.allclose(t, [0.05, 0.0])


def test_fig_4_4_title_fits_with_no_class(tmp_path: Path):
    """A log with no complete model has no class; Fig. 4.4 was 3 in wide and cut its title."""
    import matplotlib.image as mpimg
    import pyarrow as pa

    from stages.artifacts import write_table
    from stages.classify import CLASSES_SCHEMA
    from stages.figures_shapes import fig_4_4

    empty = pa.table({f.name: pa.array([], f.type) for f in CLASSES_SCHEMA})
    write_table(empty, tmp_path / "classes.parquet", CLASSES_SCHEMA, "classes")
    assert fig_4_4(tmp_path / "classes.parquet", tmp_path / "f.png") == 0
    assert mpimg.imread(tmp_path / "f.png").shape[1] >= 6.5 * 110 * 0.9     # save_png's 110 dpi
