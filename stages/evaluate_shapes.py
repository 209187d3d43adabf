"""The ``shapes`` section of ``opal evaluate``: the chapter-5 experiment on a circling log
(Tables 5.1-5.3, Figs. 5.3-5.5 and 5.8-5.10).

Registered in :data:`stages.evaluate.SECTIONS` when :mod:`stages.evaluate` is imported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .artifacts import atomic_path, flat_results, make_folder, write_results_json
from .errors import InputError, OpalError
from .params import field, validate
from .figures import new_figure, save_png
from .evaluate import (section, read_ground_truth, prepare_discovery, check_targets, check_simulated,  # noqa: F401
                       section_folders, _fmt, log_of_folder)

# ---------------------------------------------------------------------------------------------
# the shapes section (thesis chapter 5): structural shape models from a circling log


@dataclass(frozen=True)
class ShapesEvalParams:
    """How the chapter-5 evaluation is run (ours: sizes chosen to fit the 10-minute budget)."""

    folds: int = field(5, unit="folds", lo=2, hi=1000,
                       doc="folds of the stratified cross-validation (Figs. 5.8, 5.9)")
    repeats: int = field(10, unit="repeats", lo=1, hi=1000,
                         doc="repetitions of it with other fold assignments (the paired t-tests)")
    fc_scans: int = field(8, unit="scans", lo=1, hi=1000,
                          doc="scans per model in f_C (spread over the laser bearings, _thin; cost ∝ scans²)")
    delta_aligned: float = field(0.01, unit="m²", symbol="δ", lo=0.0, hi=1e6,
                                 doc="δ of the symbolic classes on aligned f_C (eq. 3.4 with eq. 5.5; §5.6)")
    delta_unaligned: float = field(0.1, unit="m²", symbol="δ", lo=0.0, hi=1e6,
                                   doc="δ of the symbolic classes on unaligned f_C (§5.6)")
    delta_dc: float = field(0.33, symbol="δ_C", lo=0.0, hi=1.0,
                            doc="δ on d_C, the chapter-4 class distance (§5.6, eq. 4.2; a fraction)")
    perturbation: tuple[float, float, float] = field((0.1, 0.1, 0.1), unit="m, m, rad", lo=0.0, hi=10.0,
                                                     doc="Table 5.3's start error of the localisation")
    nm_models: int = field(3, unit="models", lo=0, hi=1000, doc="models timed with Nelder–Mead for the speed ratio")
    nm_scans: int = field(8, unit="scans", lo=1, hi=1000, doc="scans of those models")
    jobs: int = field(2, unit="processes", lo=1, hi=256, doc="worker processes for f_C")
    seed: int = field(1, lo=0, hi=2**32 - 1, doc="the fold assignment's generator")

    def __post_init__(self) -> None:
        validate(self)


def _thin(model: Any, used: np.ndarray, k: int) -> Any:
    """The model restricted to at most ``k`` of its used scans, spread over the bearings of the laser
    around the model's hull centre (:func:`stages.structural.spread_views`)."""
    from .align import ShapeModel
    from .recognize import hull
    from .structural import spread_views

    u = np.flatnonzero(used)
    sel = u[spread_views(model.poses[u, :2], hull(model).centroid, k)]
    return ShapeModel(tuple(model.scans[i] for i in sel), model.poses[sel])


def _fc_rows(args: tuple[list[Any], list[tuple[int, int]]]) -> list[float]:
    from .recognize import batch_shape_distances

    models, pairs = args
    return [float(v) for v in batch_shape_distances(models, pairs)]


def _dc_rows(args: tuple[list[Any], float, int, list[tuple[int, int]]]) -> list[float]:
    from .classify import d_C

    images, epsilon, rotations, pairs = args
    return [d_C(images[i], images[j], epsilon, rotations) for i, j in pairs]


def _pair_matrix(rows: Any, fixed: tuple[Any, ...], n: int, jobs: int) -> np.ndarray:
    """The symmetric (n, n) matrix of ``rows((*fixed, pairs))`` over every pair i < j, the pairs dealt
    into ``jobs`` batches run in as many processes (one, for a handful of pairs)."""
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    D = np.zeros((n, n))
    if not pairs:
        return D
    chunks = [pairs[k::max(1, jobs)] for k in range(max(1, jobs))]
    args = [(*fixed, c) for c in chunks]
    if jobs > 1 and len(pairs) > 8:
        from .workers import pool

        with pool(jobs, "fork") as ex:
            vals = list(ex.map(rows, args))
    else:
        vals = [rows(a) for a in args]
    for c, v in zip(chunks, vals):
        for (i, j), d in zip(c, v):
            D[i, j] = D[j, i] = d
    return D


def _fc_matrix(models: list[Any], jobs: int) -> np.ndarray:
    """f_C (eq. 5.5) between every pair, in ``jobs`` processes (batched: recognize.batch_shape_distances)."""
    return _pair_matrix(_fc_rows, (models,), len(models), jobs)


def dc_matrix(models: list[Any], used: list[np.ndarray], jobs: int, params: Any = None) -> np.ndarray:
    """d_C (eq. 4.2, chapter 4's class distance) between every pair of models, each taken as the
    standard shape image (§4.2.3) of its used scans' object endpoints at the model's poses — the
    snapshots of chapter 4 — with the classes stage's ε and image rotations (:class:`ShapeParams`)."""
    from .perceive_shapes import ShapeParams, standard_image

    p = params or ShapeParams()
    images = [standard_image([M.scans[i].endpoints(M.poses[i]) for i in np.flatnonzero(u)], p).snapshots
              for M, u in zip(models, used)]
    return _pair_matrix(_dc_rows, (images, p.epsilon, p.image_rotations), len(images), jobs)


def stratified_folds(labels: list[str], folds: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) fold of each item: each label's items shuffled and dealt round-robin, each label's deal
    starting at the fold after the last one dealt (the first at fold 0), so the folds are balanced in
    size as well as in labels."""
    out = np.empty(len(labels), dtype=np.intp)
    start = 0
    for lab in sorted(set(labels)):
        idx = np.array([i for i, x in enumerate(labels) if x == lab])
        idx = idx[rng.permutation(idx.size)]
        out[idx] = (start + np.arange(idx.size)) % folds
        start = (start + idx.size) % folds
    return out


def cv_accuracies(D: np.ndarray, labels: list[str], delta: float, folds: int, repeats: int, seed: int,
                  errors: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per fold (repeats·folds,) accuracy of nearest neighbour and of symbolic classes (§5.6). With
    ``errors`` (a dict), ``errors["nn"]`` and ``errors["symbolic"]`` get a :class:`collections.Counter`
    of the wrong predictions over every fold, keyed ``(true label, predicted label or None)``."""
    from collections import Counter

    from .recognize import classify_symbolic, form_classes, nearest_neighbour

    cnt_nn: Counter[tuple[str, Any]] = Counter()
    cnt_sy: Counter[tuple[str, Any]] = Counter()

    rng = np.random.default_rng(seed)
    lab = np.array(labels, dtype=object)
    nn, sy = [], []
    for _ in range(repeats):
        f = stratified_folds(labels, folds, rng)
        for k in range(folds):
            te, tr = np.flatnonzero(f == k), np.flatnonzero(f != k)
            if te.size == 0:
                continue
            Dt = D[np.ix_(te, tr)]
            pred = nearest_neighbour(Dt, list(lab[tr]))
            nn.append(float(np.mean([p == t for p, t in zip(pred, lab[te])])))
            cls = form_classes(D[np.ix_(tr, tr)], delta)
            ps = classify_symbolic(Dt, cls, list(lab[tr]), delta)
            sy.append(float(np.mean([p == t for p, t in zip(ps, lab[te])])))
            cnt_nn.update((t, p) for p, t in zip(pred, lab[te]) if p != t)
            cnt_sy.update((t, p) for p, t in zip(ps, lab[te]) if p != t)
    if errors is not None:
        errors["nn"], errors["symbolic"] = cnt_nn, cnt_sy
    return np.array(nn), np.array(sy)


def _ttest(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import ttest_rel

    if a.size < 2 or np.allclose(a, b):
        return 1.0 if np.allclose(a, b) else float("nan")
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if np.allclose(d, d[0], rtol=0.0, atol=1e-12):
        return 0.0   # the same nonzero difference in every fold: t is unbounded (scipy warns, then says 0)
    return float(ttest_rel(a, b).pvalue)


def _ttest_corrected(a: np.ndarray, b: np.ndarray, folds: int) -> float:
    """Two-sided p of the corrected resampled paired t-test (Nadeau & Bengio 2003, "Inference for the
    generalization error") over the accuracies of the same repeats × folds: the folds of repeated
    cross-validation share training data, so their differences are not independent, and the plain
    paired t-test (:func:`_ttest`, as §5.6 used) takes 50 of them for 50 independent samples. The
    variance of the mean difference is scaled by 1/J + n_test/n_train (= 1/(folds − 1)) instead of 1/J."""
    from scipy.stats import t as student

    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    J = d.size
    if J < 2:
        return float("nan")
    mean, var = float(d.mean()), float(d.var(ddof=1))
    if var <= 1e-24:
        return 1.0 if abs(mean) <= 1e-12 else 0.0
    t = mean / math.sqrt((1.0 / J + 1.0 / (folds - 1)) * var)
    return float(2.0 * student.sf(abs(t), J - 1))


def _endpoint_figure(path: Path, items: list[tuple[str, Any, Any]]) -> None:
    """Figs. 5.3–5.4: raw (top) and aligned (bottom) endpoints of one model per object."""
    n = max(1, len(items))
    fig = new_figure(2.2 * n, 4.6)
    for k, (name, raw, ali) in enumerate(items):
        for row, (M, what) in enumerate(((raw, "raw"), (ali, "aligned"))):
            ax = fig.add_subplot(2, n, row * n + k + 1)
            c = ali.endpoints().mean(axis=0)
            for s, p in zip(M.scans, M.poses):
                e = s.endpoints(p) - c
                ax.plot(e[:, 0], e[:, 1], ".", ms=1.5)
            ax.set_aspect("equal")
            ax.set_title(f"{name}\n{what}", fontsize=7)
            ax.tick_params(labelsize=5)
    fig.tight_layout()
    save_png(fig, path)


def _bv_figure(path: Path, bv0: np.ndarray, bv1: np.ndarray, e0: np.ndarray, e1: np.ndarray) -> None:
    """Fig. 5.5: BV and the largest exterior error of every model before and after alignment."""
    fig = new_figure(9, 3.2)
    x = np.arange(len(bv0))
    for k, (a, b, lab) in enumerate(((bv0, bv1, "BV (m²)"), (e0, e1, "largest exterior error (m)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        ax.semilogy(x, np.maximum(a, 1e-12), "o", ms=3, label="before (localisation poses)")
        ax.semilogy(x, np.maximum(b, 1e-12), "s", ms=3, label="after alignment")
        if k == 1:
            ax.axhline(0.01, color="k", lw=0.6, ls="--")
        ax.set_xlabel("model")
        ax.set_ylabel(lab)
        ax.legend(fontsize=6)
    fig.tight_layout()
    save_png(fig, path)


def _accuracy_figure(path: Path, bars: dict[str, tuple[float, float]], title: str) -> None:
    """Figs. 5.8–5.9: mean accuracy (± σ over folds) per distance."""
    fig = new_figure(4.5, 3)
    ax = fig.add_subplot(1, 1, 1)
    names = list(bars)
    ax.bar(names, [bars[k][0] for k in names], yerr=[bars[k][1] for k in names], capsize=4)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("accuracy")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)


def object_models(entity_ids: Sequence[int | None], n_scans: Sequence[int], kinds: Mapping[int, str]
                  ) -> tuple[list[int], int, int]:
    """One model per placed object observation: the rows whose beams are mostly an object's (entity
    ≥ 1 of kind ``object`` in ``kinds``; an unknown id counts as an object), of two of one entity the
    one tracked over more scans (the first on a tie). Returns ``(rows by entity id, number of
    non-object models, number of duplicates left out)``; the three add up to the table's rows."""
    best: dict[int, int] = {}
    n_non_object = 0
    for k, e in enumerate(entity_ids):
        if e is None or e < 1 or kinds.get(int(e), "object") != "object":
            n_non_object += 1
            continue
        if e not in best or n_scans[k] > n_scans[best[int(e)]]:
            best[int(e)] = k
    return [best[e] for e in sorted(best)], n_non_object, len(entity_ids) - n_non_object - len(best)


def check_circling(log_or_dir: str | Path) -> None:
    """Raise :class:`InputError` naming the log unless its scenario has a ``[circling]`` table (the
    robot circles each object: the observations chapter 5 builds models from), read from the log's
    ``opal`` metadata before any work. Another simulated log (discovery's) was scored, every verdict
    "ok" over the few objects it circled by chance."""
    import json

    from .mcap_io import opal_metadata
    from .readers import is_log

    p = Path(log_or_dir)
    log = p if is_log(p) else log_of_folder(p)
    md = opal_metadata(log)
    try:
        made = json.loads(md.get("params", "{}"))
    except ValueError:
        made = {}
    if isinstance(made, dict) and "circling" not in made:
        raise InputError(f"{log}: a {md.get('scenario', 'simulated')} log, not a circling one: the shapes section "
                         "builds each object's model from a robot circling it (`opal simulate circling`, or a "
                         "scenario with a [circling] table)")


@section("shapes")
def evaluate_shapes(log_or_dir: str | Path, out: str | Path | None = None, *, work: str | Path | None = None,
                    params: Any = None, structural: Any = None, ev: ShapesEvalParams | None = None,
                    force: bool = False) -> dict[str, Any]:
    """Chapter 5 on a ``circling`` log: ingest → individuate → track → models (:mod:`stages.structural`),
    then Figs. 5.3–5.5, Tables 5.1–5.3, Figs. 5.8–5.10, pose accuracy against the truth, ICP and the
    solvers' speed. Writes ``OUT/shapes/report.md``, ``results.json`` and the figures (PNG)."""
    import time

    from simulator.catalogue import load_catalogue, load_reference_table_5_1

    from .align import (AlignParams, align, apply_rigid_motion, boundary_violation, compose_pose,
                        fit_rigid_motion, invert_pose, pose_errors, _wrap)
    from .icp import icp_align
    from .params import to_dict
    from .readers import is_log
    from .recognize import (dendrogram_figure, hull, localise, model_alignment, object_pose, shape_hierarchy)
    from .structural import MODELS_FILE, StructuralParams, build_folder_models, build_models, load_models
    from .track import default_params

    t_start = time.perf_counter()
    ev = ev or ShapesEvalParams()
    sp = structural or StructuralParams()
    params = params if params is not None else default_params()
    check_simulated(log_or_dir, "the shapes section")
    check_circling(log_or_dir)
    sec_dir, work = section_folders("shapes", out, work, force, needs_work=is_log(log_or_dir),
                                    what="evaluating a log")
    t0 = time.perf_counter()
    folder, log = prepare_discovery(log_or_dir, work, params, force)
    t_disc = time.perf_counter() - t0
    t0 = time.perf_counter()
    if Path(log_or_dir).is_file() or force or not (folder / MODELS_FILE).exists():
        import warnings as _w
        with _w.catch_warnings():
            _w.simplefilter("ignore")
            build_models(folder, sp, force=True)
    t_build = time.perf_counter() - t0
    table, aligned = load_models(folder, aligned=True)
    _, raw = load_models(folder, aligned=False)
    gt = read_ground_truth(log)
    T = table.to_pydict()
    keep, n_non_object, n_dup = object_models(T["entity_id"], T["n_scans_tracked"], gt.kind)
    if len(keep) < 2:
        raise InputError(f"{folder}: {len(keep)} object models; the shapes evaluation needs at least two")
    label = [gt.name.get(int(T["entity_id"][k]), str(T["entity_id"][k])) for k in keep]
    obj = [s.split("#")[0] for s in label]
    A = [aligned[k] for k in keep]
    R = [raw[k] for k in keep]
    used = [np.asarray(T["used"][k], dtype=bool) for k in keep]
    truth = [None if T["true_x"][k] is None else np.c_[T["true_x"][k], T["true_y"][k], T["true_theta"][k]]
             for k in keep]
    names = sorted(set(obj), key=obj.index)
    res: dict[str, Any] = {"scenario": gt.scenario, "seed": gt.seed, "n_models": len(keep),
                           "n_models_non_object": n_non_object, "n_models_duplicate": n_dup,
                           "n_objects": len(names), "n_entities_placed": sum(1 for v in gt.kind.values()
                                                                            if v == "object")}
    tables: dict[str, Any] = {}
    col = lambda key: np.array([T[key][k] for k in keep], dtype=np.float64)  # noqa: E731
    bv0, bv1, e0, e1 = col("bv_before"), col("bv_after"), col("max_exterior_before"), col("max_exterior_after")
    res.update({"bv_before_median_m2": float(np.median(bv0)), "bv_after_median_m2": float(np.median(bv1)),
                "bv_after_max_m2": float(bv1.max()), "max_exterior_error_before_m": float(e0.max()),
                "max_exterior_error_m": float(e1.max()), "median_exterior_error_after_m": float(np.median(e1)),
                "n_models_exterior_below_1cm": int(np.sum(e1 < 0.01)),
                "n_scans_inconsistent_total": int(col("n_scans_inconsistent").sum()),
                "n_scans_used_median": float(np.median(col("n_scans_used")))})
    # The rejection of inconsistent scans (ours: the thesis describes no such step) stops at the same
    # 1 cm as the target above, which it therefore meets by construction: the same models built with no scan
    # rejected show what the alignment alone reaches (and none refused as flung: with no scan dropped,
    # scans that do not fit are flung, and refusing those models would hide what the figure measures).
    t0 = time.perf_counter()
    plain = {(tuple(m.obs.tracker_ids), int(m.obs.times_ns[0])): m for m in   # one observation each
             build_folder_models(folder, replace(sp, reject_rounds=0, refuse_flung=False), workers=ev.jobs).models}
    e_all = np.array([plain[key].result.max_exterior_after
                      if (key := (tuple(T["tracker_ids"][k]), int(T["start_time_ns"][k]))) in plain
                      else math.nan for k in keep], dtype=np.float64)
    e_plain = e_all[np.isfinite(e_all)]
    t_plain = time.perf_counter() - t0
    res.update({"max_exterior_error_no_rejection_m": float(e_plain.max()) if e_plain.size else math.nan,
                "median_exterior_error_no_rejection_m": float(np.median(e_plain)) if e_plain.size else math.nan,
                "n_models_no_rejection": int(e_plain.size),
                "n_models_exterior_below_1cm_no_rejection": int(np.sum(e_plain < 0.01)),
                "seconds_build_models_no_rejection": t_plain})
    tables["models"] = [{"label": label[i], "trackers": len(T["tracker_ids"][k]), "tracked": T["n_scans_tracked"][k],
                         "used": T["n_scans_used"][k], "no_bound": T["n_scans_no_bound"][k],
                         "occluded": T["n_scans_occluded"][k], "inconsistent": T["n_scans_inconsistent"][k],
                         "bv0": bv0[i], "bv1": bv1[i], "e0": e0[i], "e1": e1[i], "e_plain": e_all[i]}
                        for i, k in enumerate(keep)]
    # the table's rows in results.json too (the "< 1 cm on every model" target rests on them), each model
    # by its entity's name ("red-chair#1" → models.red-chair_1.…), its model id after a name met before
    seen: set[str] = set()
    for r, k in zip(tables["models"], keep):
        name = r["label"].replace("#", "_")
        name = name if name not in seen else f"{name}_model{int(T['model_id'][k])}"
        seen.add(name)
        for key, col_name in (("trackers", "trackers"), ("tracked", "scans_tracked"), ("used", "scans_used"),
                              ("no_bound", "scans_no_bound"), ("occluded", "scans_occluded"),
                              ("inconsistent", "scans_inconsistent"), ("bv0", "bv_before_m2"),
                              ("bv1", "bv_after_m2"), ("e0", "max_exterior_before_m"), ("e1", "max_exterior_after_m"),
                              ("e_plain", "max_exterior_no_rejection_m")):
            res[f"models.{name}.{col_name}"] = float(r[key]) if key.startswith(("bv", "e")) else int(r[key])
    # pose accuracy (the thesis could not measure it) and the ICP peer
    pe_a, pe_r, pe_i, he_a, he_r = [], [], [], [], []
    t_icp = 0.0
    bv_icp_list, bv_lm_list = [], []
    for M, N, u, tr in zip(A, R, used, truth):
        if tr is None:
            continue
        pa_, ha = pose_errors(M.poses[u], tr[u])
        pr, hr = pose_errors(N.poses[u], tr[u])
        ic = icp_align(N)
        t_icp += ic.seconds
        pi_, _ = pose_errors(ic.model.poses[u], tr[u])
        # both by eq. 5.4 with the default parameters (the models' own BV counts interior errors only
        # between lines of sight 20° apart, and lets porous objects' bound rays in by 7 beams)
        bv_icp_list.append(boundary_violation(ic.model))
        bv_lm_list.append(boundary_violation(M))
        pe_a.append(pa_), pe_r.append(pr), pe_i.append(pi_), he_a.append(ha), he_r.append(hr)
    if pe_a:
        per_model_a = np.array([np.median(p) for p in pe_a])
        res.update({"median_pose_error_aligned_m": float(np.median(np.concatenate(pe_a))),
                    "median_pose_error_raw_m": float(np.median(np.concatenate(pe_r))),
                    "median_pose_error_icp_m": float(np.median(np.concatenate(pe_i))),
                    "max_model_median_pose_error_aligned_m": float(per_model_a.max()),
                    "median_heading_error_aligned_rad": float(np.median(np.concatenate(he_a))),
                    "median_heading_error_raw_rad": float(np.median(np.concatenate(he_r))),
                    "icp_seconds_total": t_icp, "lm_seconds_total": float(col("align_seconds").sum()),
                    "bv_after_icp_median_m2": float(np.median(bv_icp_list)),
                    "bv_after_lm_default_median_m2": float(np.median(bv_lm_list))})
    # Table 5.1: hull area and perimeter per object
    cat = load_catalogue()
    ref = load_reference_table_5_1()
    area, perim = col("hull_area"), col("hull_perimeter")
    rows51 = []
    for nm in names:
        idx = [i for i, o in enumerate(obj) if o == nm]
        a, p = area[idx] * 1e4, perim[idx] * 100
        r = ref.get(nm, {})
        rows51.append({"object": nm, "n": len(idx), "area_cm2": float(a.mean()),
                       "area_sigma_cm2": float(a.std(ddof=1)) if len(idx) > 1 else 0.0,
                       "perimeter_cm": float(p.mean()),
                       "perimeter_sigma_cm": float(p.std(ddof=1)) if len(idx) > 1 else 0.0,
                       "true_area_cm2": cat[nm].hull_area * 1e4 if nm in cat else float("nan"),
                       "true_perimeter_cm": cat[nm].hull_perimeter * 100 if nm in cat else float("nan"),
                       "thesis": r})
    tables["table_5_1"] = rows51
    for r in rows51:      # the table's rows as figures too (results.json: figure name → number)
        for k in ("n", "area_cm2", "area_sigma_cm2", "perimeter_cm", "perimeter_sigma_cm"):
            res[f"table_5_1.{r['object']}.{k}"] = r[k]
    res["perimeter_sigma_max_cm"] = float(max(r["perimeter_sigma_cm"] for r in rows51))
    res["area_sigma_max_cm2"] = float(max(r["area_sigma_cm2"] for r in rows51))
    res["perimeter_error_vs_true_max_cm"] = float(max(abs(r["perimeter_cm"] - r["true_perimeter_cm"]) for r in rows51))
    # f_C matrices (Table 5.2, Figs. 5.8–5.10)
    t0 = time.perf_counter()
    FA = [_thin(M, u, ev.fc_scans) for M, u in zip(A, used)]
    FR = [_thin(M, u, ev.fc_scans) for M, u in zip(R, used)]
    DA = _fc_matrix(FA, ev.jobs)
    DU = _fc_matrix(FR, ev.jobs)
    t_fc = time.perf_counter() - t0
    t0 = time.perf_counter()
    DCA = dc_matrix(A, used, ev.jobs)   # d_C of the aligned models' images, and of the raw ones
    DCU = dc_matrix(R, used, ev.jobs)
    t_dc = time.perf_counter() - t0
    oi = np.array([names.index(o) for o in obj])
    rows52 = []
    same_max = max((float(DA[np.ix_(oi == a, oi == a)][np.triu_indices(int((oi == a).sum()), 1)].max())
                    for a in range(len(names)) if (oi == a).sum() > 1), default=0.0)
    overlapping = []
    for a in range(len(names)):
        for b in range(a, len(names)):
            blk = DA[np.ix_(oi == a, oi == b)]
            vals = blk[np.triu_indices(blk.shape[0], 1)] if a == b else blk.ravel()
            if vals.size == 0:
                continue
            rows52.append({"a": names[a], "b": names[b], "min": float(vals.min()), "max": float(vals.max())})
            if a != b and vals.min() <= same_max:
                overlapping.append(f"{names[a]}/{names[b]}")
    tables["table_5_2"] = rows52
    for r in rows52:
        # named in alphabetical order, whatever order the objects came in (the quick and full runs
        # named the dell-box's pairs each way)
        pair = "table_5_2." + ".".join(sorted((r["a"], r["b"])))
        res[f"{pair}.fc_min_m2"], res[f"{pair}.fc_max_m2"] = r["min"], r["max"]
    tables["table_5_2_overlapping"] = overlapping
    bins = {"recycle-bin/black-bin", "black-bin/recycle-bin"}
    res["table_5_2_threshold_m2"] = same_max
    res["table_5_2_overlapping_pairs"] = len(overlapping)
    res["table_5_2_separable_except_bins"] = int(set(overlapping) <= bins)
    # Table 5.3: localisation against another instance
    rows53, loc_pos, loc_head, loc_truth = [], [], [], []
    ent = [int(T["entity_id"][k]) for k in keep]
    when = [(int(T["start_time_ns"][k]) + int(T["end_time_ns"][k])) // 2 for k in keep]
    for i in range(len(A)):
        js = [j for j in range(len(A)) if oi[j] == oi[i] and j != i]
        if not js:
            continue
        j = js[0]
        u = np.flatnonzero(used[i])
        s = int(u[u.size // 2])
        ma = model_alignment(FA[j], FA[i])
        p_true = apply_motion(A[i].poses[s], ma.motion, ma.centre)
        est = p_true + np.asarray(ev.perturbation)
        try:
            loc = localise(A[j], A[i].scans[s], est)
        except OpalError:
            continue
        refp = np.r_[hull(A[j]).centroid, 0.0]
        o_est = object_pose((0.0, 0.0, 0.0), loc.pose, refp)
        o_tru = object_pose((0.0, 0.0, 0.0), p_true, refp)
        dp, dh = float(np.hypot(*(o_est[:2] - o_tru[:2]))), float(abs(_wrap(o_est[2] - o_tru[2])))
        loc_pos.append(dp), loc_head.append(dh)
        # The same fix against the simulator's truth rather than f_C's reference (the thesis's protocol,
        # above): the true laser pose of scan s relative to object i, carried to object j, and model j's
        # frame tied to the world by the rigid fit of its aligned poses to their true ones (so this
        # includes model j's own shape error). The objects stand still while they are observed.
        d_truth = math.nan
        if truth[i] is not None and truth[j] is not None and ent[i] in gt.updates and ent[j] in gt.updates:
            o_i, o_j = gt.pose_at(when[i], ent[i]), gt.pose_at(when[j], ent[j])
            if np.isfinite(o_i).all() and np.isfinite(o_j).all():
                seen_from = compose_pose(o_j, compose_pose(invert_pose(o_i), truth[i][s]))
                G = fit_rigid_motion(A[j].poses[used[j]], truth[j][used[j]])
                ref_w = apply_rigid_motion(refp, G)[0]
                c_true = object_pose((0.0, 0.0, 0.0), seen_from, ref_w)
                c_loc = object_pose((0.0, 0.0, 0.0), apply_rigid_motion(loc.pose, G)[0], ref_w)
                d_truth = float(np.hypot(*(c_loc[:2] - c_true[:2])))
                loc_truth.append(d_truth)
        rows53.append({"object": obj[i], "instance": label[i], "against": label[j], "pos": dp, "head": dh,
                       "pos_truth": d_truth})
    tables["table_5_3"] = rows53
    for r in rows53:
        res[f"table_5_3.{r['instance']}.position_error_m"] = r["pos"]
        res[f"table_5_3.{r['instance']}.heading_error_rad"] = r["head"]
        res[f"table_5_3.{r['instance']}.position_error_truth_m"] = r["pos_truth"]
    if loc_pos:
        res.update({"localisation_error_median_m": float(np.median(loc_pos)),
                    "localisation_error_max_m": float(np.max(loc_pos)),
                    "localisation_heading_error_median_rad": float(np.median(loc_head)),
                    "localisation_heading_error_max_rad": float(np.max(loc_head)), "localisation_trials": len(loc_pos)})
    if loc_truth:
        res.update({"localisation_error_truth_median_m": float(np.median(loc_truth)),
                    "localisation_error_truth_max_m": float(np.max(loc_truth))})
    # Figs. 5.8, 5.9: cross-validated recognition
    errA: dict[str, Any] = {}
    nnA, syA = cv_accuracies(DA, obj, ev.delta_aligned, ev.folds, ev.repeats, ev.seed, errA)
    # which pairs the aligned classifiers confuse (the issue allows the two bins): share of test items
    n_test = ev.repeats * len(obj)
    bins = {("recycle-bin", "black-bin"), ("black-bin", "recycle-bin")}
    for key in ("nn", "symbolic"):
        tables[f"errors_{key}"] = [(t, p, c / n_test) for (t, p), c in errA[key].most_common()]
        res[f"{key}_error_share_bins_fc_aligned"] = sum(c for tp, c in errA[key].items() if tp in bins) / n_test
    nnU, syU = cv_accuracies(DU, obj, ev.delta_unaligned, ev.folds, ev.repeats, ev.seed)
    res.update({"nn_accuracy_fc_aligned": float(nnA.mean()), "nn_accuracy_fc_unaligned": float(nnU.mean()),
                "symbolic_accuracy_fc_aligned": float(syA.mean()), "symbolic_accuracy_fc_unaligned": float(syU.mean()),
                "nn_accuracy_fc_aligned_sd": float(nnA.std(ddof=1)) if nnA.size > 1 else 0.0,
                "nn_accuracy_fc_unaligned_sd": float(nnU.std(ddof=1)) if nnU.size > 1 else 0.0,
                "symbolic_accuracy_fc_aligned_sd": float(syA.std(ddof=1)) if syA.size > 1 else 0.0,
                "symbolic_accuracy_fc_unaligned_sd": float(syU.std(ddof=1)) if syU.size > 1 else 0.0,
                "ttest_p_nn": _ttest(nnA, nnU), "ttest_p_symbolic": _ttest(syA, syU),
                "ttest_p_nn_corrected": _ttest_corrected(nnA, nnU, ev.folds),
                "ttest_p_symbolic_corrected": _ttest_corrected(syA, syU, ev.folds),
                "nn_accuracy_gain_fc_aligned": float(nnA.mean() - nnU.mean()),
                "symbolic_accuracy_gain_fc_aligned": float(syA.mean() - syU.mean()),
                "cv_folds_total": int(nnA.size), "d_C_available": 1})
    nnCA, syCA = cv_accuracies(DCA, obj, ev.delta_dc, ev.folds, ev.repeats, ev.seed)
    nnCU, syCU = cv_accuracies(DCU, obj, ev.delta_dc, ev.folds, ev.repeats, ev.seed)
    for key, v in (("nn_accuracy_dc_aligned", nnCA), ("nn_accuracy_dc_unaligned", nnCU),
                   ("symbolic_accuracy_dc_aligned", syCA), ("symbolic_accuracy_dc_unaligned", syCU)):
        res[key] = float(v.mean())
        res[key + "_sd"] = float(v.std(ddof=1)) if v.size > 1 else 0.0
    res["ttest_p_nn_fc_vs_dc_aligned"] = _ttest(nnA, nnCA)
    res["ttest_p_symbolic_fc_vs_dc_aligned"] = _ttest(syA, syCA)
    # Nelder–Mead against LM on a few models
    t_nm = t_lm = 0.0
    for M, u in list(zip(R, used))[:ev.nm_models]:
        small = _thin(M, u, ev.nm_scans)
        r_lm = align(small, AlignParams(solver="lm"))
        r_nm = align(small, AlignParams(solver="nelder-mead"))
        t_lm += r_lm.seconds
        t_nm += r_nm.seconds
        res.setdefault("nm_bv_after", []).append(r_nm.bv_after)
        res.setdefault("lm_bv_after", []).append(r_lm.bv_after)
    res["nm_seconds"], res["lm_seconds_subset"] = t_nm, t_lm
    res["fast_vs_nm_speedup"] = t_nm / t_lm if t_lm > 0 else float("nan")
    res["nm_bv_after"] = float(np.median(res.get("nm_bv_after", [float("nan")])))
    res["lm_bv_after"] = float(np.median(res.get("lm_bv_after", [float("nan")])))
    res.update({"seconds_discovery": t_disc, "seconds_build_models": t_build, "seconds_fc": t_fc, "seconds_dc": t_dc})
    for k, v in to_dict(sp).items():
        res[f"params.structural.{k}"] = v
    for k, v in ev.__dict__.items():
        res[f"eval.{k}"] = list(v) if isinstance(v, tuple) else v
    if sec_dir is not None:
        make_folder(sec_dir)
        firsts = {}
        for i, o in enumerate(obj):
            firsts.setdefault(o, i)
        _endpoint_figure(sec_dir / "fig_5_3_5_4_endpoints.png", [(o, R[i], A[i]) for o, i in firsts.items()])
        _bv_figure(sec_dir / "fig_5_5_bv.png", bv0, bv1, e0, e1)

        def bar(v: np.ndarray) -> tuple[float, float]:   # mean ± the tables' σ (sample, n − 1)
            return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0

        _accuracy_figure(sec_dir / "fig_5_8_nn.png", {"f_C aligned": bar(nnA), "f_C unaligned": bar(nnU),
                                                       "d_C aligned": bar(nnCA), "d_C unaligned": bar(nnCU)},
                         "nearest neighbour (5-fold CV)")
        _accuracy_figure(sec_dir / "fig_5_9_symbolic.png", {"f_C aligned": bar(syA), "f_C unaligned": bar(syU),
                                                             "d_C aligned": bar(syCA), "d_C unaligned": bar(syCU)},
                         "symbolic classes (5-fold CV)")
        dendrogram_figure(shape_hierarchy(DA), label, "shape hierarchy (f_C, aligned)",
                          sec_dir / "fig_5_10_dendrogram_fc.png")
        dendrogram_figure(shape_hierarchy(DCA), label, "shape hierarchy (d_C, aligned)",
                          sec_dir / "fig_5_10_dendrogram_dc.png", unit="")
        # the f_C matrices (m²) and the d_C matrices (unitless)
        for name, D in (("fc_aligned.csv", DA), ("fc_unaligned.csv", DU), ("dc_aligned.csv", DCA),
                        ("dc_unaligned.csv", DCU)):
            with atomic_path(sec_dir / name) as tmp:
                tmp.write_text("model," + ",".join(label) + "\n" + "".join(
                    lab + "," + ",".join(f"{v:.6g}" for v in row) + "\n" for lab, row in zip(label, D)))
    res["seconds_total"] = time.perf_counter() - t_start
    if sec_dir is not None:
        write_shapes_report(sec_dir, res, tables, log, folder)
    return res


def apply_motion(pose: Any, motion: Any, centre: Any) -> np.ndarray:
    from .align import apply_rigid_motion

    return apply_rigid_motion(pose, motion, centre)[0]


SHAPES_TARGETS = [  # (figure, comparison, threshold, what)
    ("max_exterior_error_m", "<", 0.01, "largest exterior error after alignment < 1 cm on every model "
                                        "(inconsistent scans dropped at 1 cm)"),
    ("max_exterior_error_no_rejection_m", "<", 0.01,
     "the same with no scan dropped (the thesis describes no dropping)"),
    ("median_pose_error_aligned_m", "<=", 0.01, "aligned poses within 1 cm of the truth (median)"),
    ("perimeter_sigma_max_cm", "<=", 2.3, "perimeter σ ≤ 2.3 cm for every object"),
    ("table_5_2_separable_except_bins", ">=", 1, "Table 5.2: one threshold separates all but the two bins"),
    ("localisation_error_median_m", "<", 0.01, "localisation error < 1 cm typical"),
    ("localisation_error_max_m", "<=", 0.03, "localisation error never > 3 cm"),
    ("nn_accuracy_fc_aligned", ">=", 0.95, "NN with aligned f_C ≥ 95 %"),
    ("symbolic_accuracy_fc_aligned", ">=", 0.90, "symbolic classes with aligned f_C ≥ 90 %"),
    ("nn_accuracy_gain_fc_aligned", ">", 0.0, "aligned beats unaligned (NN accuracy higher)"),
    ("ttest_p_nn_corrected", "<", 0.01, "and significantly (corrected resampled paired t-test, two-tailed, "
                                        "p < .01 as §5.6)"),
    ("seconds_total", "<=", 600, "the whole section within 10 minutes"),
]


def shapes_target_status(results: dict[str, Any]) -> list[tuple[str, float, bool | None]]:
    return check_targets(results, SHAPES_TARGETS)


def write_shapes_report(sec_dir: Path, res: dict[str, Any], tables: dict[str, Any], log: Path, folder: Path) -> None:
    """``report.md`` and ``results.json`` of the shapes section (atomic)."""
    f = _fmt
    L = [f"# Structural shape models (chapter 5): {res.get('scenario') or log.name}, seed {res.get('seed')}", "",
         f"Log `{log}`, artifacts in `{folder}`. {res['n_models']} object models ({res['n_entities_placed']} "
         f"placed observations; {res['n_models_non_object']} models of non-objects and {res['n_models_duplicate']} "
         "duplicate models left out). Thesis numbers are from its real robot and only a reference.", "",
         "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for what, v, ok in shapes_target_status(res):
        L.append(f"| {what} | {f(v)} | {'yes' if ok else ('no' if ok is False else '–')} |")
    L += ["", "## Figs. 5.3–5.5: alignment (BV, eq. 5.4)", "",
          "Figures: `fig_5_3_5_4_endpoints.png` (raw above, aligned below), `fig_5_5_bv.png`.", "",
          f"Scans whose exterior or interior error stays above 1 cm after alignment are dropped as inconsistent "
          f"and the rest re-aligned (`reject_tolerance`; ours, the thesis describes no such step): "
          f"{res['n_scans_inconsistent_total']} scans over the {res['n_models']} models. That rule stops at the "
          f"target's own 1 cm, so the last column builds the same models with no scan dropped: largest exterior "
          f"error {f(res['max_exterior_error_no_rejection_m'])} m, under 1 cm on "
          f"{res['n_models_exterior_below_1cm_no_rejection']} of {res['n_models_no_rejection']} models.", "",
          "| model | trackers | scans tracked | used | no bound | occluded | inconsistent | BV before (m²) | "
          "BV after | "
          "max ext. before (m) | after | after, none dropped |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in tables["models"]:
        L.append(f"| {r['label']} | {r['trackers']} | {r['tracked']} | {r['used']} | {r['no_bound']} | "
                 f"{r['occluded']} | "
                 f"{r['inconsistent']} | {r['bv0']:.3g} | {r['bv1']:.3g} | {r['e0']:.4f} | {r['e1']:.4f} | "
                 f"{r['e_plain']:.4f} |")
    L += ["", "## Pose accuracy against the truth (after each model's rigid offset) and the ICP peer", "",
          "| poses | median position error (m) |", "|---|---|"]
    for k, lab in (("median_pose_error_raw_m", "raw (localisation)"),
                   ("median_pose_error_aligned_m", "aligned (BV, LM)"),
                   ("median_pose_error_icp_m", "ICP (point-to-point)")):
        L.append(f"| {lab} | {f(res.get(k, float('nan')))} |")
    L += ["", f"Time: LM {f(res.get('lm_seconds_total', float('nan')))} s, "
          f"ICP {f(res.get('icp_seconds_total', float('nan')))} s "
          f"over all models; median BV (eq. 5.4, default parameters) after ICP "
          f"{res.get('bv_after_icp_median_m2', float('nan')):.3g} m² vs after LM "
          f"{res.get('bv_after_lm_default_median_m2', float('nan')):.3g} m² "
          f"({res['bv_after_median_m2']:.3g} m² by the models' own parameters). Nelder–Mead vs LM (default "
          f"parameters) on {res['eval.nm_models']} models of {res['eval.nm_scans']} scans: "
          f"{f(res['nm_seconds'])} s vs {f(res['lm_seconds_subset'])} s "
          f"(speed-up {f(res['fast_vs_nm_speedup'])}), "
          f"median BV after {res['nm_bv_after']:.3g} vs {res['lm_bv_after']:.3g} m².", "",
          "## Table 5.1: hull area and perimeter (mean ± σ over the observations)", "",
          "| object | n | area (cm²) | σ | true | thesis | perimeter (cm) | σ | true | thesis |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in tables["table_5_1"]:
        t = r["thesis"]
        ta = f"{t['area_cm2']:.0f} ± {t['area_sigma_cm2']:.0f}" if t else "–"
        tp = f"{t['perimeter_cm']:.1f} ± {t['perimeter_sigma_cm']:.1f}" if t else "–"
        L.append(f"| {r['object']} | {r['n']} | {r['area_cm2']:.0f} | {r['area_sigma_cm2']:.0f} | "
                 f"{r['true_area_cm2']:.0f} | {ta} | "
                 f"{r['perimeter_cm']:.1f} | {r['perimeter_sigma_cm']:.2f} | {r['true_perimeter_cm']:.1f} | {tp} |")
    L += ["", "## Table 5.2: f_C (m², eq. 5.5) min–max per pair of objects (same object: different observations)", "",
          f"Models thinned to {res['eval.fc_scans']} scans for f_C. "
          f"Largest same-object f_C {res['table_5_2_threshold_m2']:.4g} m²; "
          f"object pairs whose least f_C is not above it: {', '.join(tables['table_5_2_overlapping']) or 'none'}.", "",
          "| a | b | min | max |", "|---|---|---|---|"]
    for r in tables["table_5_2"]:
        L.append(f"| {r['a']} | {r['b']} | {r['min']:.4g} | {r['max']:.4g} |")
    L += ["", "## Table 5.3: localisation of one scan against another instance, from a (0.1 m, 0.1 m, 0.1 rad) error",
          "",
          "Error of the object's pose in the laser frame (the hull centroid of the instance localised against); the "
          "reference pose is the scan's aligned pose carried into the other instance's frame by f_C's motion, as "
          "the thesis's protocol has it. The last column measures the same fix against the simulator's truth "
          "(the true laser pose relative to the first instance, carried to the other's true pose, in the other "
          "model's frame fitted to its true poses: its own shape error included): median "
          f"{f(res.get('localisation_error_truth_median_m', float('nan')))} m, largest "
          f"{f(res.get('localisation_error_truth_max_m', float('nan')))} m.", "",
          "| object | instance | against | position error (m) | heading error (rad) | position error, vs truth (m) |",
          "|---|---|---|---|---|---|"]
    for r in tables["table_5_3"]:
        L.append(f"| {r['object']} | {r['instance']} | {r['against']} | {r['pos']:.4f} | {r['head']:.4f} | "
                 f"{r['pos_truth']:.4f} |")
    L += ["", "## Figs. 5.8, 5.9: cross-validated recognition (stratified 5-fold × repeats; mean ± sd over folds)", "",
          "d_C (eq. 4.2, the chapter-4 class distance, δ " + f"{res['eval.delta_dc']:g}" + ") compares each model "
          "as the "
          "standard shape image of its used scans' endpoints (the snapshots of chapter 4) at the aligned or at the raw "
          "poses. The t-tests pair aligned with unaligned f_C, and aligned f_C with aligned d_C, "
          "over the same folds, two-tailed: p as §5.6's paired t-test, and p corrected (Nadeau and Bengio's "
          "corrected resampled t-test: the repeats reuse the same models, so the folds' differences are "
          "not independent; the target is p corrected < .01, §5.6's level).", "",
          "Figures: `fig_5_8_nn.png` (nearest neighbour), `fig_5_9_symbolic.png` (symbolic classes).", "",
          "| classifier | f_C aligned | f_C unaligned | p (f_C aligned vs unaligned) | p corrected | d_C aligned | "
          "d_C unaligned | p (f_C vs d_C, aligned) |", "|---|---|---|---|---|---|---|---|"]
    for key, name in (("nn", "nearest neighbour"), ("symbolic", "symbolic classes (δ 0.01 / 0.1 m², 0.33)")):
        L.append(f"| {name} | {f(res[f'{key}_accuracy_fc_aligned'])} ± {f(res[f'{key}_accuracy_fc_aligned_sd'])} | "
                 f"{f(res[f'{key}_accuracy_fc_unaligned'])} ± {f(res[f'{key}_accuracy_fc_unaligned_sd'])} | "
                 f"{res[f'ttest_p_{key}']:.3g} | {res[f'ttest_p_{key}_corrected']:.3g} | "
                 f"{f(res[f'{key}_accuracy_dc_aligned'])} ± {f(res[f'{key}_accuracy_dc_aligned_sd'])} | "
                 f"{f(res[f'{key}_accuracy_dc_unaligned'])} ± {f(res[f'{key}_accuracy_dc_unaligned_sd'])} | "
                 f"{res[f'ttest_p_{key}_fc_vs_dc_aligned']:.3g} |")
    L.append("")
    for key, what in (("nn", "nearest neighbour"), ("symbolic", "symbolic classes")):
        errs = tables.get(f"errors_{key}", [])
        L.append(f"Wrong predictions of {what} (f_C aligned), share of all test items, true → predicted: "
                 + (", ".join(f"{t} → {p if p is not None else 'a new class'} {100 * v:.1f} %" for t, p, v in errs)
                    or "none") + ".")
    L += ["", "Fig. 5.10: `fig_5_10_dendrogram_fc.png` (f_C), `fig_5_10_dendrogram_dc.png` (d_C).", "",
          "## All figures", "", "| figure | value |", "|---|---|"]
    # (Tables 5.1–5.3's rows, also in results.json, are in their tables above)
    L += [f"| `{k}` | {f(v)} |" for k, v in sorted(flat_results(res).items())
          if not k.startswith(("table_5_1.", "table_5_2.", "table_5_3."))]
    with atomic_path(sec_dir / "report.md") as tmp:
        tmp.write_text("\n".join(L) + "\n")
    write_results_json(sec_dir / "results.json", res)

