"""The background model (thesis §4.2.1): the DDA walk, the exact batched log-odds update, cell
labels with and without the rim, online versus hindsight labelling, odd laser geometries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from stages.background import (DYNAMIC, LOG_ODDS_UNIT, NEITHER, NEVER, NO_RETURN, PERMANENT, RIM, STATIC,
                               TRANSIENT, UNKNOWN, BackgroundModel, GridSpec, _Quantised, dda_walk,
                               scan_batch, scan_batch_from_arrays, transient_since)
from stages.discovery_params import DiscoveryParams, load_params, logit
from stages.errors import InputError, ParameterError
from stages.individuate import individuate_batches

SPEC = GridSpec(0.1, -4.0, -4.0, 80, 80)        # [-4, 4]² m, cell (row, col) = floor((y + 4) / 0.1), ...
POSE = (0.05, 0.05, 0.0)                         # the laser in the middle of cell (40, 40)
A0, INC, N = math.radians(-30), math.radians(1), 61


def cell(x: float, y: float) -> int:
    return int(SPEC.cell_of(np.array([x]), np.array([y]))[0])


def wall_ranges(x_wall: float = 2.05, obj: float | None = None, half_width_deg: float = 5.0) -> np.ndarray:
    """Ranges of the 61 beams (−30°..30°) to a wall at x = ``x_wall``, optionally with an object
    face at x = ``obj`` hit by the beams within ±``half_width_deg``."""
    a = A0 + np.arange(N) * INC
    r = (x_wall - POSE[0]) / np.cos(a)
    if obj is not None:
        near = np.abs(np.degrees(a)) <= half_width_deg + 1e-9
        r[near] = (obj - POSE[0]) / np.cos(a[near])
    return r


def batch(ranges: list[np.ndarray], first: int = 0) -> object:
    return scan_batch_from_arrays([POSE] * len(ranges), np.stack(ranges), A0, INC, 3.0, first_index=first)


# ---------------------------------------------------------------------------------------------
# the walk


def _walk_reference(u0: float, v0: float, u1: float, v1: float, cols: int) -> list[int]:
    """One cell per major-axis column: start, centre-line samples, end."""
    du, dv = u1 - u0, v1 - v0
    xmaj = abs(du) >= abs(dv)
    a0, b0, a1, b1 = (u0, v0, u1, v1) if xmaj else (v0, u0, v1, u1)
    ia0, ia1 = int(a0), int(a1)
    s = 1 if ia1 >= ia0 else -1
    n = abs(ia1 - ia0) + 1
    out = []
    for k in range(n):
        ia = ia0 + s * k
        ib = int(b0) if k == 0 else int(b1) if k == n - 1 else int(b0 + (ia + 0.5 - a0) * (b1 - b0) / (a1 - a0))
        out.append(ib * cols + ia if xmaj else ia * cols + ib)
    return out


def test_walk_matches_a_per_segment_reference():
    rng = np.random.default_rng(3)
    M, cols = 300, 400
    u0, v0 = rng.uniform(50, 350, M), rng.uniform(50, 350, M)
    ang, r = rng.uniform(-np.pi, np.pi, M), rng.uniform(0, 45, M)
    u1, v1 = u0 + r * np.cos(ang), v0 + r * np.sin(ang)
    drop = rng.random(M) < 0.5
    for d in (None, drop):
        w = dda_walk(u0, v0, u1, v1, cols, drop_last=d)
        beam = w.beam_of(np.arange(len(w.cells)))
        for b in range(M):
            exp = _walk_reference(u0[b], v0[b], u1[b], v1[b], cols)
            if d is not None and d[b]:
                exp = exp[:-1]
            assert w.cells[beam == b].tolist() == exp
        assert np.array_equal(w.tag_of(np.arange(len(w.cells)), np.arange(M) // 7), beam // 7)


def test_walk_of_an_axis_aligned_beam():
    # from the middle of cell (2, 2) to the middle of cell (2, 7): cells 2..7 of row 2
    w = dda_walk(np.array([2.5]), np.array([2.5]), np.array([7.5]), np.array([2.5]), 10)
    assert w.cells.tolist() == [22, 23, 24, 25, 26, 27]
    w = dda_walk(np.array([2.5]), np.array([7.5]), np.array([2.5]), np.array([2.5]), 10)   # downwards
    assert w.cells.tolist() == [72, 62, 52, 42, 32, 22]


# ---------------------------------------------------------------------------------------------
# the update and the cell labels


def test_a_cell_turns_transient_after_beams_pass_through_it():
    p = DiscoveryParams(rim=False)
    m = BackgroundModel(SPEC, p)
    c, wall = cell(1.05, 0.05), cell(2.05, 0.05)
    m.update(batch([wall_ranges()] * 3))
    assert m.grid.free_since[c] == NEVER and m.grid.log_odds[c] == round(3 * p.l_free / LOG_ODDS_UNIT)
    m.update(batch([wall_ranges()], first=3))
    # 4 × −0.4 = −1.6 < logit(0.2) = −1.386: unoccupied after scan 3
    assert m.grid.free_since[c] == 3
    assert m.grid.log_odds[c] * LOG_ODDS_UNIT == pytest.approx(4 * p.l_free)
    assert m.grid.log_odds[wall] * LOG_ODDS_UNIT == pytest.approx(min(4 * p.l_occ, p.l_max))
    assert m.grid.free_since[wall] == NEVER
    m.update(batch([wall_ranges()] * 20, first=4))
    assert m.grid.log_odds[c] * LOG_ODDS_UNIT == pytest.approx(p.l_min)       # clamped
    assert m.grid.log_odds[wall] * LOG_ODDS_UNIT == pytest.approx(p.l_max)
    lab = m.grid.labels(rim=False)
    assert lab.reshape(-1)[c] == TRANSIENT and lab.reshape(-1)[wall] == PERMANENT
    assert lab.reshape(-1)[cell(-2.5, -2.5)] == UNKNOWN                       # never seen
    # a reading at time 3 (before scan 3's update) falls in a cell not yet unoccupied: static
    assert m.label_cells(np.array([c, c]), np.array([3, 4])).tolist() == [STATIC, DYNAMIC]


def test_a_cell_at_exactly_the_threshold_is_not_yet_unoccupied():
    """Unoccupied means L < logit(p_free) strictly: with l_free = −0.462, three free updates give
    L = −1.386, just above logit(0.2) = −1.38629 (and exactly the quantised threshold, −1386 units);
    only the fourth, −1.848, makes the cell unoccupied."""
    p = DiscoveryParams(rim=False, l_free=-0.462)
    q = _Quantised.of(p)
    assert 3 * q.l_free == q.thr and 3 * p.l_free > logit(p.p_free)
    m = BackgroundModel(SPEC, p)
    c = cell(1.05, 0.05)
    m.update(batch([wall_ranges()] * 3))
    assert m.grid.log_odds[c] == q.thr and m.grid.free_since[c] == NEVER
    m.update(batch([wall_ranges()], first=3))
    assert m.grid.free_since[c] == 3


def test_a_range_equal_to_range_max_is_a_hit():
    """A beam reading exactly range_max is a return (REP 117: a range in [range_min, range_max] is
    valid); one a hair beyond is no return, its far point at range_max."""
    rmax = 3.0
    r = np.array([[1.0, rmax, np.nextafter(rmax, np.inf), np.inf]])
    b = scan_batch_from_arrays([POSE], r, 0.0, math.radians(1), rmax)
    assert b.hit.tolist() == [True, True, False, False]
    ang = np.radians(np.arange(4))
    assert np.allclose(b.x, POSE[0] + np.array([1.0, rmax, rmax, rmax]) * np.cos(ang))


@pytest.mark.parametrize("rim, width, in_front, two_in_front", [
    (False, 1, TRANSIENT, TRANSIENT),
    (True, 1, RIM, TRANSIENT),
    (True, 2, RIM, RIM),
])
def test_cells_next_to_a_wall_and_the_rim(rim, width, in_front, two_in_front):
    p = DiscoveryParams(rim=rim, rim_width=width)
    m = BackgroundModel(SPEC, p)
    m.update(batch([wall_ranges()] * 10))
    lab = m.grid.labels(rim, width=width, transient_since=m.transient_since).reshape(-1)
    a, b = cell(1.95, 0.05), cell(1.85, 0.05)        # one and two cells in front of the wall
    assert lab[cell(2.05, 0.05)] == PERMANENT
    assert (lab[a], lab[b]) == (in_front, two_in_front)
    # readings that fall there (the wall read 10 cm short): neither in a rim cell, else dynamic
    want = {RIM: NEITHER, TRANSIENT: DYNAMIC}
    got = m.label_cells(np.array([a, b]), np.array([10, 10]))
    assert got.tolist() == [want[in_front], want[two_in_front]]
    # the incrementally kept transient_since is the max filter of free_since
    assert np.array_equal(m.transient_since,
                          transient_since(m.grid.free_since.reshape(80, 80), rim, width).reshape(-1))


def test_batched_update_is_exact_and_batch_independent():
    """Any batch size gives the grid and labels of a scan-by-scan reference implementation."""
    rng = np.random.default_rng(7)
    rr = []
    for k in range(40):
        r = wall_ranges(obj=1.05 if 10 <= k < 25 else None)
        r = r + rng.normal(0, 0.03, N)
        r[rng.random(N) < 0.05] = np.inf
        rr.append(r)
    p = DiscoveryParams()
    q = _Quantised.of(p)
    # reference: per scan, sets of cells; end cells win
    L = np.zeros(SPEC.n_cells, np.int64)
    tf = np.full(SPEC.n_cells, NEVER, np.int64)
    for s, r in enumerate(rr):
        b = batch([r], first=s)
        walked = b.hit | np.isfinite(b.x)
        u1, v1 = SPEC.grid_coords(b.x[walked], b.y[walked])
        u0, v0 = SPEC.grid_coords(np.full(walked.sum(), POSE[0]), np.full(walked.sum(), POSE[1]))
        ends = set(SPEC.cell_of(b.x[b.hit], b.y[b.hit]).tolist())
        for c in set(dda_walk(u0, v0, u1, v1, SPEC.cols).cells.tolist()) - ends:
            L[c] = max(L[c] + q.l_free, q.l_min)
            if L[c] < q.thr and tf[c] == NEVER:
                tf[c] = s
        for c in ends:
            L[c] = min(L[c] + q.l_occ, q.l_max)
    labels = {}
    for bs in (1, 7, 40):
        m = BackgroundModel(SPEC, DiscoveryParams(batch_scans=bs))
        out = []
        for a in range(0, 40, bs):
            b = batch(rr[a:a + bs], first=a)
            m.update(b)
            out.append(m.label(b))
        assert np.array_equal(m.grid.log_odds, L) and np.array_equal(m.grid.free_since, tf)
        labels[bs] = np.concatenate(out)
    assert np.array_equal(labels[1], labels[7]) and np.array_equal(labels[1], labels[40])
    assert (labels[1] == NO_RETURN).sum() == sum(int(np.isinf(r).sum()) for r in rr)


def test_online_and_hindsight_labels_of_an_object():
    obj = cell(1.05, 0.05)
    # (a) the place is seen empty, then the object appears: dynamic from its very first scan
    scans = [wall_ranges()] * 10 + [wall_ranges(obj=1.05)] * 5
    for hindsight in (False, True):
        res, _ = individuate_batches([batch(scans)], SPEC, DiscoveryParams(hindsight=hindsight))
        lab = res[0].labels.reshape(15, N)
        on_obj = np.abs(np.degrees(A0 + np.arange(N) * INC)) <= 5 + 1e-9
        assert (lab[10:, on_obj] == DYNAMIC).all()
        assert (lab[:, ~on_obj][:, 10:-10] == STATIC).all()          # the wall stays static
        assert len(res[0].snapshots) == 5 and (res[0].snapshots.scan == np.arange(10, 15)).all()
    # (b) the object stands there first and is then taken away: static online, dynamic in hindsight
    # (from l_max = 3.5 it takes 13 scans seeing through a cell to make it unoccupied)
    scans = [wall_ranges(obj=1.05)] * 10 + [wall_ranges()] * 20
    online, _ = individuate_batches([batch(scans)], SPEC, DiscoveryParams())
    later, model = individuate_batches([batch(scans)], SPEC, DiscoveryParams(hindsight=True))
    assert model.grid.free_since[obj] != NEVER
    on = online[0].labels.reshape(30, N)[:10, on_obj]
    hs = later[0].labels.reshape(30, N)[:10, on_obj]
    assert (on == STATIC).all() and (hs == DYNAMIC).all()
    assert len(online[0].snapshots) == 0 and len(later[0].snapshots) == 10


def test_no_return_beams_clear_up_to_range_max_or_nothing():
    r = np.full(N, np.inf)
    far = cell(3.5, 0.05)
    for free, want in ((True, True), (False, False)):
        m = BackgroundModel(SPEC, DiscoveryParams(free_on_no_return=free))
        b = scan_batch_from_arrays([POSE] * 6, np.stack([r] * 6), A0, INC, 2.9)
        m.update(b)
        assert (m.grid.free_since[cell(2.0, 0.05)] != NEVER) == want
        assert m.grid.free_since[far] == NEVER and not m.grid.seen[far]     # beyond range_max
        assert (m.label(b) == NO_RETURN).all()
    # a NaN range (a bad reading ingested as no reading) changes nothing, whatever free_on_no_return
    m = BackgroundModel(SPEC, DiscoveryParams(free_on_no_return=True))
    b = scan_batch_from_arrays([POSE] * 6, np.stack([np.full(N, np.nan)] * 6), A0, INC, 2.9)
    m.update(b)
    assert not m.grid.seen.any() and (m.label(b) == NO_RETURN).all()
    # no further than no_return_range
    m = BackgroundModel(SPEC, DiscoveryParams(no_return_range=1.0))
    m.update(scan_batch_from_arrays([POSE] * 6, np.stack([r] * 6), A0, INC, 2.9))
    assert m.grid.free_since[cell(0.55, 0.05)] != NEVER and m.grid.free_since[cell(2.0, 0.05)] == NEVER


@pytest.mark.parametrize("n, a0, inc", [(768, -2.356, 4.712 / 767), (768, 2.356, -4.712 / 767),
                                        (512, -math.pi / 2, math.radians(0.352)), (181, -math.pi / 2, math.radians(1))])
def test_other_laser_geometries(n, a0, inc):
    """Any beam count and field of view, a clockwise (negative) increment too."""
    pose = (0.3, -0.2, 0.4)
    r = np.full(n, 2.5)
    r[::5] = np.inf
    b = scan_batch_from_arrays([pose] * 6, np.stack([r] * 6), a0, inc, 3.0)
    i = np.arange(n)
    ang = pose[2] + a0 + i * inc
    hit = np.isfinite(r)
    assert np.allclose(b.x[:n][hit], pose[0] + 2.5 * np.cos(ang[hit]))
    assert np.allclose(b.y[:n][hit], pose[1] + 2.5 * np.sin(ang[hit]))
    assert b.beam[:n].tolist() == list(range(n))
    m = BackgroundModel(SPEC, DiscoveryParams())
    m.update(b)
    lab = m.label(b).reshape(6, n)
    assert (lab[:, ~hit] == NO_RETURN).all() and (lab[:, hit] == STATIC).all()   # a static ring
    ahead = cell(pose[0] + 1.2 * math.cos(pose[2] + a0 + (n // 2) * inc),
                 pose[1] + 1.2 * math.sin(pose[2] + a0 + (n // 2) * inc))
    assert m.grid.free_since[ahead] != NEVER


def test_scan_batch_with_varying_beam_counts_and_nan_range_max():
    r = np.array([1.0, np.inf, 2.0, 9.0, 3.0])
    b = scan_batch(5, np.array([1, 2]), np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.0, 0.1]),
                   np.array([0.1, 0.2]), np.array([8.0, np.nan]), r, np.array([0, 2, 5]), reach=4.0)
    assert b.scan.tolist() == [0, 0, 1, 1, 1] and b.beam.tolist() == [0, 1, 0, 1, 2]
    assert b.hit.tolist() == [True, False, True, False, True]     # 9 m > reach for unknown range_max
    assert np.isfinite(b.x[1]) and np.isnan(b.x[3])                # no-return: far point only if known
    assert b.slice(1, 2).scan.tolist() == [0, 0, 0] and b.slice(1, 2).scan_index.tolist() == [6]


def test_grid_extent_and_its_limit():
    spec = GridSpec.covering(0.0, 10.0, 0.0, 8.0, 8.0, 0.1, 10 ** 7, margin=5)
    assert spec.origin_x <= -8.0 - 0.5 + 1e-9 and spec.origin_x + spec.cols * 0.1 >= 18.0 + 0.5 - 1e-9
    assert spec.origin_y <= -8.5 + 1e-9 and spec.origin_y + spec.rows * 0.1 >= 16.5 - 1e-9
    with pytest.raises(InputError, match="more than max_cells = 1,000"):
        GridSpec.covering(0.0, 10.0, 0.0, 8.0, 8.0, 0.1, 1000)


def test_parameters(tmp_path: Path):
    p = DiscoveryParams()
    assert (p.delta_I, p.delta_T, p.delta_R, p.missing_frames, p.min_points) == (0.5, 1.0, 0.01, 2, 3)
    assert p.resolution == 0.1 and p.p_free == 0.2 and p.rim and not p.hindsight
    assert p.l_min < logit(p.p_free) < 0 < p.l_occ
    with pytest.raises(ParameterError, match="l_min = -1.0 must lie below logit"):
        DiscoveryParams(l_min=-1.0)
    with pytest.raises(ParameterError, match="delta_I = -1.0 is below its minimum"):
        DiscoveryParams(delta_I=-1.0)
    with pytest.raises(ParameterError, match="rim = 'yes' is not a bool"):
        DiscoveryParams(rim="yes")
    with pytest.raises(ParameterError, match="min_points = 2.5 is not an int"):
        DiscoveryParams(min_points=2.5)
    f = tmp_path / "d.toml"
    f.write_text("delta_I = 0.4\nrim = false\n")
    q = load_params(f, {"hindsight": True})
    assert (q.delta_I, q.rim, q.hindsight) == (0.4, False, True)
    f.write_text("delta_i = 0.4\n")
    with pytest.raises(ParameterError, match="unknown parameter.*delta_i.*valid: .*delta_I"):
        load_params(f)
    f.write_text("[discovery]\nresolution = 0.05\n")
    assert load_params(f).resolution == 0.05
    with pytest.raises(InputError, match="no such file"):
        load_params(tmp_path / "none.toml")


# ---------------------------------------------------------------------------------------------
# which neighbours hold the rim (rim_of_hits)


def _doorway(n_scans: int = 12) -> np.ndarray:
    """Ranges of a wall at x = 2.05 with a door-frame block at x = 1.05 hit by the beams between
    +5° and +30°: the cells behind the block, beyond x = 1.1, are never observed."""
    a = A0 + np.arange(N) * INC
    r = wall_ranges()
    blocked = np.degrees(a) >= 5 - 1e-9
    r[blocked] = (1.05 - POSE[0]) / np.cos(a[blocked])
    return np.stack([r] * n_scans)


def test_hit_since_is_the_first_scan_with_a_reading():
    m = BackgroundModel(SPEC, DiscoveryParams())
    m.update(batch([wall_ranges()] * 3))
    m.update(batch([wall_ranges(obj=1.05)] * 2, first=3))
    assert m.grid.hit_since[cell(2.05, 0.05)] == 0
    assert m.grid.hit_since[cell(1.05, 0.05)] == 3
    assert m.grid.hit_since[cell(1.55, 0.05)] == NEVER            # only crossed by beams
    assert m.grid.hit_since[cell(-2.5, -2.5)] == NEVER            # never observed


@pytest.mark.parametrize("of_hits", [False, True])
def test_rim_at_the_edge_of_a_shadow(of_hits: bool):
    """A cell seen free beside never-observed cells (the shadow of a door frame) is a rim cell for
    good with footnote 1 read literally, transient with ``rim_of_hits``; next to a wall that readings
    end in it is a rim cell either way."""
    p = DiscoveryParams(rim_width=1, rim_of_hits=of_hits)
    m = BackgroundModel(SPEC, p)
    rr = _doorway()
    m.update(batch(list(rr)))
    # the shadow edge: the beam at +4° crosses cell (1.55, 0.05..0.15); the cells above x > 1.1
    # at +5°.. are never observed
    a = math.radians(4.0)
    edge = cell(POSE[0] + 1.5 * math.cos(a), POSE[1] + 1.5 * math.sin(a))
    shadow = [c + d for d in (SPEC.cols - 1, SPEC.cols, SPEC.cols + 1) for c in (edge,)]
    assert m.grid.free_since[edge] != NEVER
    assert any(m.grid.hit_since[s] == NEVER and m.grid.free_since[s] == NEVER and not m.grid.seen[s]
               for s in shadow)
    front = cell(1.95, -0.15)                                     # in front of the wall
    lab = m.cell_labels().reshape(-1)
    assert lab[front] == RIM
    assert lab[edge] == (TRANSIENT if of_hits else RIM)
    got = m.label_cells(np.array([edge, front]), np.array([12, 12]))
    assert got.tolist() == [DYNAMIC if of_hits else NEITHER, NEITHER]
    # the online labels agree with the grid's labels as it stood (every scan, both cells)
    for t in range(1, 13):
        lt = m.cell_labels(before=t).reshape(-1)
        for c in (edge, front):
            want = {PERMANENT: STATIC, TRANSIENT: DYNAMIC, RIM: NEITHER, UNKNOWN: STATIC}[int(lt[c])]
            assert m.label_cells(np.array([c]), np.array([t]))[0] == want


def test_rim_of_hits_labels_are_batch_independent():
    rng = np.random.default_rng(11)
    rr = _doorway(30) + rng.normal(0, 0.03, (30, N))
    rr[rng.random((30, N)) < 0.05] = np.inf
    out = {}
    for bs in (1, 7, 30):
        m = BackgroundModel(SPEC, DiscoveryParams(rim_width=1, rim_of_hits=True, batch_scans=bs))
        labs = []
        for a in range(0, 30, bs):
            b = batch(list(rr[a:a + bs]), first=a)
            m.update(b)
            labs.append(m.label(b))
        out[bs] = (np.concatenate(labs), m.grid.hit_since.copy())
    assert all(np.array_equal(out[1][0], out[k][0]) and np.array_equal(out[1][1], out[k][1]) for k in (7, 30))


def test_cell_of_a_grid_that_is_not_square():
    spec = GridSpec(0.5, -1.0, 2.0, 3, 5)       # 3 rows (y in [2, 3.5)), 5 columns (x in [-1, 1.5))
    x = np.array([-1.0, 1.25, 1.25, 1.5, -1.25, 0.0])
    y = np.array([2.0, 3.25, 2.25, 2.25, 2.25, 3.5])
    # the last three lie just beyond the right, left and top edges
    assert spec.cell_of(x, y).tolist() == [0, 2 * 5 + 4, 4, -1, -1, -1]


def test_a_zero_range_is_a_hit_at_the_laser():
    b = scan_batch_from_arrays([POSE], [[0.0, 1.0, -0.5]], 0.0, INC, 3.0)
    assert b.hit.tolist() == [True, True, False]          # finite, non-negative, at most range_max
    assert (b.x[0], b.y[0]) == POSE[:2]


@pytest.mark.parametrize("lens, a0, inc", [([2, 3], [0.2, -0.4], [0.1, 0.1]),      # beam counts differ
                                           ([3, 3], [0.2, 0.2], [0.1, -0.05])])    # only the increments differ
def test_endpoints_of_scans_with_differing_geometries(lens, a0, inc):
    th, px, py = np.array([0.3, -1.1]), np.array([1.0, -2.0]), np.array([0.5, 0.25])
    offs = np.r_[0, np.cumsum(lens)]
    r = np.linspace(1.0, 2.0, offs[-1])
    b = scan_batch(0, np.array([0, 1]), px, py, th, np.array(a0), np.array(inc), np.array([5.0, 5.0]), r, offs)
    for s in range(2):
        ang = th[s] + a0[s] + np.arange(lens[s]) * inc[s]      # beam i at θ + angle_min + i · angle_increment
        rs = r[offs[s]:offs[s + 1]]
        assert np.allclose(b.x[offs[s]:offs[s + 1]], px[s] + rs * np.cos(ang))
        assert np.allclose(b.y[offs[s]:offs[s + 1]], py[s] + rs * np.sin(ang))


def test_transient_since_counts_cells_beyond_the_border_as_never_unoccupied():
    f = np.zeros((3, 4), dtype=np.int32)
    f[1, 1] = 5
    expected = np.full((3, 4), NEVER, dtype=np.int32)   # every border cell has a neighbour beyond the grid
    expected[1, 1:3] = 5                                  # the two inner cells: the latest free_since around
    assert np.array_equal(transient_since(f, rim=True, width=1), expected)
    assert np.array_equal(transient_since(f, rim=False), f)


def test_a_cell_seen_with_even_odds_is_unknown():
    # l_occ = −l_free: a cell hit in scan 0 and passed through in scan 1 has L = 0 and was never
    # unoccupied, so it is not more likely occupied than free: unknown (not permanent)
    m = BackgroundModel(SPEC, DiscoveryParams(l_occ=0.4))
    m.update(batch([wall_ranges(1.05), wall_ranges(2.05)]))
    c = cell(1.05, 0.05)
    assert m.grid.seen[c] and m.grid.log_odds[c] == 0 and m.grid.free_since[c] == NEVER
    lab = m.cell_labels().reshape(-1)
    assert lab[c] == UNKNOWN and lab[cell(2.05, 0.05)] == PERMANENT
