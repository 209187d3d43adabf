"""Individuation (thesis §4.2.1): snapshots as connected components of close(x_i, x_j), the
artifacts and their round trip, an end-to-end run on the discovery fixture (false-dynamic rate),
the overlay, Fig. 4.1, the CLI, and every bad input."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.artifacts import read_metadata, write_table
from stages.background import DYNAMIC, NEITHER, NEVER, NO_RETURN, STATIC
from stages.discovery_params import DiscoveryParams
from stages.errors import InputError, OutputError, ParameterError
from stages.individuate import (GRID_SCHEMA, LABELS_SCHEMA, SNAPSHOT_SCHEMA, individuate, read_grid, read_labels,
                                read_snapshots, snapshots_of)
from stages.ingest import SCAN_SCHEMA, read_scans

runner = CliRunner()


# ---------------------------------------------------------------------------------------------
# snapshots


def _groups(gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Three points 0.125 m apart, then two more starting ``gap`` beyond the third (binary
    fractions, so the distances are exact)."""
    x = np.array([0.0, 0.125, 0.25, 0.25 + gap, 0.375 + gap])
    return x, np.zeros(5)


@pytest.mark.parametrize("gap, sizes", [(0.375, [5]), (0.625, [3, 2]), (0.5, [3, 2]), (0.4990234375, [5])])
def test_snapshots_are_components_of_close(gap, sizes):
    x, y = _groups(gap)
    s = snapshots_of(np.zeros(5), np.arange(5), x, y, 0.5)
    assert s.n_points.tolist() == sizes           # ‖x_i − x_j‖ < δ_I is strict: 0.5 m apart is not close
    if sizes == [3, 2]:
        assert np.allclose(s.center, [[0.125, 0.0], [0.3125 + gap, 0.0]])
        assert np.allclose(s.radius, [0.125, 0.0625])
        assert s.beam.tolist() == [0, 1, 2, 3, 4] and s.offsets.tolist() == [0, 3, 5]


def test_snapshots_chain_transitively_and_stay_within_a_scan():
    # a chain of points 0.45 m apart is one snapshot (transitive closure) though its ends are 1.8 m apart
    x = np.arange(5) * 0.45
    s = snapshots_of(np.zeros(5), np.arange(5), x, np.zeros(5), 0.5)
    assert len(s) == 1 and s.radius[0] == pytest.approx(0.9)
    # the same points in two scans never merge; order: by scan, then first beam
    sc = np.array([4, 4, 3, 3, 3])
    s = snapshots_of(sc, np.array([7, 2, 9, 1, 5]), np.zeros(5), np.zeros(5), 0.5)
    assert s.scan.tolist() == [3, 4] and s.n_points.tolist() == [3, 2] and s.beam.tolist() == [1, 5, 9, 2, 7]
    # an occluded object: beams 0-2 and 6-8 of one object either side of a near one at beams 3-5
    ang = np.radians(np.arange(9) - 4.0)
    r = np.array([3.0, 3.0, 3.0, 1.0, 1.0, 1.0, 3.0, 3.0, 3.0])
    s = snapshots_of(np.zeros(9), np.arange(9), r * np.cos(ang), r * np.sin(ang), 0.5)
    assert s.n_points.tolist() == [6, 3] and s.beam[:6].tolist() == [0, 1, 2, 6, 7, 8]
    assert len(snapshots_of([], [], [], [], 0.5)) == 0


def test_snapshots_are_ordered_by_scan_then_beam_whatever_the_input_order():
    # scan 1's beam 0 comes first, then scan 0's beams 2 and 0 (all far apart): scan 0 still comes
    # first, with its beams in order (the sort key must not confuse (0, 2) with (1, 0))
    s = snapshots_of(np.array([1, 0, 0]), np.array([0, 2, 0]), np.array([0.0, 5.0, 10.0]), np.zeros(3), 0.5)
    assert s.scan.tolist() == [0, 0, 1] and s.beam.tolist() == [0, 2, 0]
    assert s.x.tolist() == [10.0, 5.0, 0.0]


def test_close_is_strict_along_a_diagonal_too():
    # 0.375 m along x and 0.5 m along y: exactly 0.625 m apart (binary fractions, exact)
    x, y = np.array([0.0, 0.375]), np.array([0.0, 0.5])
    assert snapshots_of(np.zeros(2), np.arange(2), x, y, 0.625).n_points.tolist() == [1, 1]
    assert snapshots_of(np.zeros(2), np.arange(2), x, y, 0.625 + 2.0**-20).n_points.tolist() == [2]


# ---------------------------------------------------------------------------------------------
# synthetic scan tables


def _scan_table(poses: np.ndarray, ranges: np.ndarray, a0: float = -math.pi / 2, inc: float = math.pi / 180,
                range_max: float = 8.0) -> pa.Table:
    B = len(poses)
    return pa.table({
        "time_ns": np.arange(B, dtype=np.int64) * 83_333_333,
        "pose_x": poses[:, 0], "pose_y": poses[:, 1], "pose_theta": poses[:, 2],
        "angle_min": np.full(B, a0), "angle_increment": np.full(B, inc), "range_max": np.full(B, range_max),
        "ranges": pa.array([r.astype(np.float32) for r in ranges], pa.list_(pa.float32())),
        "true_pose_x": pa.nulls(B, pa.float64()), "true_pose_y": pa.nulls(B, pa.float64()),
        "true_pose_theta": pa.nulls(B, pa.float64()), "beam_labels": pa.nulls(B, pa.list_(pa.int32())),
    })


def _room(n_scans: int = 30, jump_at: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A laser turning in a 6 m × 6 m box, 181 beams; optionally its pose jumps 3 m at one scan."""
    poses = np.zeros((n_scans, 3))
    poses[:, 2] = np.linspace(0, 2 * np.pi, n_scans)
    if jump_at is not None:
        poses[jump_at:, 0] = 1.0
    ang = poses[:, 2:3] + np.radians(np.arange(181) - 90.0)[None, :]
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (3.0 - poses[:, :1]) / c, np.where(c < 0, (-3.0 - poses[:, :1]) / c, np.inf))
        ty = np.where(s > 0, 3.0 / s, np.where(s < 0, -3.0 / s, np.inf))
    return poses, np.minimum(tx, ty)


def _write(path: Path, table: pa.Table) -> Path:
    write_table(table, path, SCAN_SCHEMA, "scans")
    return path


def test_synthetic_room_and_a_pose_jump(tmp_path: Path):
    poses, ranges = _room(40, jump_at=25)
    scans = _write(tmp_path / "s.parquet", _scan_table(poses, ranges))
    rep = individuate(scans, tmp_path / "out", DiscoveryParams(batch_scans=7))
    assert rep.pose_jumps == [25]
    assert any("1 pose jump(s) of more than 0.5 m + 2.0 m/s" in w and "before scans 25" in w for w in rep.warnings)
    lab = read_labels(tmp_path / "out" / "labels.parquet")
    assert lab["reset"].to_pylist() == [i == 25 for i in range(40)]
    md = read_metadata(tmp_path / "out" / "snapshots.parquet")
    assert md["reset_scans"] == [25] and md["n_scans"] == 40
    # the median time between scans, over every scan across the batches of 7 (tracking's sparse-log warning)
    t = read_scans(scans)["time_ns"].to_numpy()
    assert md["scan_period_s"] == pytest.approx(float(np.median(np.diff(t))) * 1e-9)
    assert rep.static > 0.9 * (rep.readings - rep.no_return)       # walls: static
    assert rep.dynamic < 0.02 * rep.readings
    # `opal run`'s step says what `opal individuate` says (it said nothing of the jump)
    import warnings

    from stages import pipeline as pl

    _write(tmp_path / "run" / "scans.parquet", _scan_table(poses, ranges))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pl._run_individuate(tmp_path / "x.mcap", tmp_path / "run",
                            pl.load_run_params(overrides={"discovery": {"batch_scans": 7}}))
    said = [str(w.message) for w in caught if "pose jump" in str(w.message)]
    assert said == [w.replace(str(scans), str(tmp_path / "run" / "scans.parquet")) for w in rep.warnings
                    if "pose jump" in w] and len(said) == 1, said


def test_no_reading_beams_are_told_from_no_return_ones(tmp_path: Path):
    """A NaN range (a bad reading ingested with bad_reading = "no_reading") is labelled as a no return,
    but the summary says the two apart (it called both "no return")."""
    poses, ranges = _room(10)
    ranges[:, :20] = np.nan                       # 20 of 181 beams: no reading
    ranges[:, 20:29] = np.inf                     # 9: no return
    rep = individuate(_write(tmp_path / "s.parquet", _scan_table(poses, ranges)), tmp_path / "out", DiscoveryParams())
    assert rep.no_return == 10 * 29 and rep.no_reading == 10 * 20
    assert f"(of 1,810 beams {100 * 90 / 1810:.1f} % no return, {100 * 200 / 1810:.1f} % no reading)" in rep.summary()
    lab = read_labels(tmp_path / "out" / "labels.parquet")["labels"].to_pylist()
    assert all(set(row[:29]) == {NO_RETURN} for row in lab)


def test_label_counts_match_the_labels_of_each_scan(tmp_path: Path):
    poses, ranges = _room(12)
    ranges[:, ::9] = np.inf
    ranges[6:, 85:96] = 1.0         # an object 1 m ahead of the laser from scan 6 on: dynamic readings
    scans = _write(tmp_path / "s.parquet", _scan_table(poses, ranges))
    individuate(scans, tmp_path / "out")
    lab = read_labels(tmp_path / "out" / "labels.parquet")
    per_scan = np.array(lab["labels"].to_pylist())
    for col, code in (("n_no_return", NO_RETURN), ("n_neither", NEITHER), ("n_static", STATIC), ("n_dynamic", DYNAMIC)):
        assert lab[col].to_numpy().tolist() == (per_scan == code).sum(axis=1).tolist(), col
    assert (lab["n_static"].to_numpy() > 100).all() and lab["n_dynamic"].to_numpy()[6:].sum() > 0


def test_grid_artifact_holds_the_model(tmp_path: Path):
    poses, ranges = _room(10)
    scans = _write(tmp_path / "s.parquet", _scan_table(poses, ranges))
    models = []
    # l_free below logit(p_free): one pass leaves a cell unoccupied, so scan 0 already frees cells
    individuate(scans, tmp_path / "out", DiscoveryParams(l_free=-1.5), on_batch=lambda res, m: models.append(m))
    model = models[-1]
    g = read_grid(tmp_path / "out" / "grid.parquet")
    shape = (g.spec.rows, g.spec.cols)
    fs = model.grid.free_since.reshape(shape)
    assert (fs == 0).any() and (fs == NEVER).any()
    assert np.array_equal(g.free_since, fs) and np.array_equal(g.hit_since, model.grid.hit_since.reshape(shape))
    assert np.array_equal(g.log_odds, model.grid.log_odds_float()) and np.array_equal(g.labels, model.cell_labels())
    raw = pq.read_table(tmp_path / "out" / "grid.parquet")
    assert raw["free_since"][0].values.to_numpy().tolist() == np.where(fs == NEVER, -1, fs).reshape(-1).tolist()


def test_every_beam_without_return_works(tmp_path: Path):
    poses, ranges = _room(10)
    scans = _write(tmp_path / "s.parquet", _scan_table(poses, np.full_like(ranges, np.inf)))
    rep = individuate(scans, tmp_path / "out")
    assert rep.snapshots == 0 and rep.no_return == rep.readings == 1810
    assert any("no dynamic readings, so no snapshots (every beam is a no return)" in w for w in rep.warnings)
    assert read_snapshots(tmp_path / "out" / "snapshots.parquet").num_rows == 0
    assert (read_labels(tmp_path / "out" / "labels.parquet")["n_no_return"].to_numpy() == 181).all()


def test_bad_inputs_leave_no_artifacts(tmp_path: Path):
    out = tmp_path / "out"
    poses, ranges = _room(5)
    empty = _write(tmp_path / "empty.parquet", _scan_table(poses[:0], ranges[:0]))
    with pytest.raises(InputError, match="empty.parquet: no scans"):
        individuate(empty, out)
    poses[2, 1] = np.nan
    nan = _write(tmp_path / "nan.parquet", _scan_table(poses, ranges))
    with pytest.raises(InputError, match=r"1 of 5 scans have no pose \(NaN .*the first at row 2"):
        individuate(nan, out)
    poses, ranges = _room(5)
    poses[3, 0] = 2e7
    remote = _write(tmp_path / "remote.parquet", _scan_table(poses, ranges))
    with pytest.raises(InputError, match=r"remote.parquet: 1 of 5 scans have a pose more than 1e\+07 m from the map's "
                                         r"origin \(\|pose_x\| or \|pose_y\|\), the first at row 3"):
        individuate(remote, out)
    poses, ranges = _room(5)
    for a0, inc in ((math.nan, math.pi / 180), (-math.pi / 2, math.inf), (-math.pi / 2, 0.0)):
        t = _scan_table(poses, ranges)
        col = "angle_min" if math.isnan(a0) else "angle_increment"
        t = t.set_column(t.schema.get_field_index(col), col, pa.array([a0 if col == "angle_min" else inc] * 5))
        bearing = tmp_path / "bearing.parquet"
        pq.write_table(t, bearing)
        with pytest.raises(InputError, match=r"bearing.parquet: 5 of 5 scans have a non-finite angle_min or "
                                             r"angle_increment, or an angle_increment of 0, the first at row 0"):
            individuate(bearing, out)
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"t": [1, 2], "x": [0.0, 1.0]}), other)
    with pytest.raises(InputError, match="not a scan table: missing column.*time_ns.*found t, x"):
        individuate(other, out)
    with pytest.raises(InputError, match="no such file"):
        individuate(tmp_path / "none.parquet", out)
    assert not out.exists() or not any(out.iterdir())
    # a grid that would be too big
    poses, ranges = _room(5)
    poses[4, :2] = 5000.0
    far = _write(tmp_path / "far.parquet", _scan_table(poses, ranges))
    with pytest.raises(InputError, match="far.parquet: the grid would have .* more than max_cells"):
        individuate(far, out)
    assert not out.exists() or not any(out.iterdir())


def test_existing_artifacts_need_force(tmp_path: Path):
    poses, ranges = _room(8)
    scans = _write(tmp_path / "s.parquet", _scan_table(poses, ranges))
    for period in (0, math.inf, 1e300):
        with pytest.raises(ParameterError, match=rf"grid_period = {re.escape(str(period))} s must be positive and at "
                                                 r"most 1e\+06 s"):
            individuate(scans, tmp_path / "out", overlay=tmp_path / "out" / "o.mcap", grid_period=period)
    assert not any((tmp_path / "out").iterdir())
    individuate(scans, tmp_path / "out")
    with pytest.raises(OutputError, match="grid.parquet: already exists"):
        individuate(scans, tmp_path / "out")
    individuate(scans, tmp_path / "out", force=True)


# ---------------------------------------------------------------------------------------------
# end to end on the simulated discovery fixture


@pytest.fixture(scope="module")
def discovered(discovery_scans: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("discovered")
    rep = individuate(discovery_scans, out, overlay=out / "overlay.mcap", grid_period=5.0)
    return out, rep


def _flat(col: pa.ChunkedArray) -> np.ndarray:
    return np.concatenate([np.asarray(c.values) for c in col.chunks])


def test_false_dynamic_rate_and_movable_objects(discovery_scans: Path, discovered):
    out, rep = discovered
    scans = read_scans(discovery_scans, columns=["time_ns", "beam_labels"])
    truth = _flat(scans["beam_labels"])
    lab = _flat(read_labels(out / "labels.parquet")["labels"])
    assert len(lab) == len(truth)
    static_world = truth == 0
    false_dynamic = np.mean(lab[static_world] == DYNAMIC)
    assert false_dynamic <= 0.01
    # beams on movable objects and people, once the object is there and its place was seen empty:
    # dynamic from its first scan (the robot's first turn shows the room empty)
    movable = truth > 0
    assert movable.sum() > 1000
    assert np.mean(lab[movable] == DYNAMIC) > 0.9
    assert (lab[truth < 0] == NO_RETURN).all()


def test_artifacts_round_trip(discovery_scans: Path, discovered):
    out, rep = discovered
    n = read_scans(discovery_scans, columns=["time_ns"]).num_rows
    snaps = read_snapshots(out / "snapshots.parquet")
    labels = read_labels(out / "labels.parquet")
    assert snaps.schema.equals(SNAPSHOT_SCHEMA, check_metadata=False)
    assert labels.schema.equals(LABELS_SCHEMA, check_metadata=False)
    assert labels.num_rows == n and labels["scan_index"].to_pylist() == list(range(n))
    assert snaps.num_rows == rep.snapshots > 0
    assert snaps["snapshot_id"].to_pylist() == list(range(snaps.num_rows))
    si = snaps["scan_index"].to_numpy()
    assert np.all(np.diff(si) >= 0)
    assert np.array_equal(np.bincount(si, minlength=n), labels["n_snapshots"].to_numpy())
    assert labels["n_dynamic"].to_numpy().sum() == rep.dynamic == snaps["n_points"].to_numpy().sum()
    # every snapshot point is a dynamic reading of its scan, at its beam
    lab = labels["labels"].to_pylist()
    for i in range(0, snaps.num_rows, max(1, snaps.num_rows // 25)):
        row = snaps.slice(i, 1).to_pylist()[0]
        assert all(lab[row["scan_index"]][b] == DYNAMIC for b in row["beams"])
        pts = np.c_[row["xs"], row["ys"]]
        mu = pts.mean(axis=0)
        assert np.allclose(mu, [row["center_x"], row["center_y"]])
        assert row["radius"] == pytest.approx(np.linalg.norm(pts - mu, axis=1).max())
        assert row["n_points"] == len(row["beams"])
    g = read_grid(out / "grid.parquet")
    assert pq.read_schema(out / "grid.parquet").equals(GRID_SCHEMA, check_metadata=False)
    assert g.log_odds.shape == (g.spec.rows, g.spec.cols) == g.labels.shape
    for path in ("grid.parquet", "snapshots.parquet", "labels.parquet"):
        md = read_metadata(out / path)
        assert md["params"]["delta_I"] == 0.5 and md["params"]["resolution"] == 0.1
        assert md["n_scans"] == n and md["counts"]["snapshots"] == rep.snapshots
        assert md["source"]["scans"] == str(discovery_scans)


def test_hindsight_and_batch_size(discovery_scans: Path, discovered, tmp_path: Path):
    out, rep = discovered
    r7 = individuate(discovery_scans, tmp_path / "b7", DiscoveryParams(batch_scans=7))
    assert r7.counts() == rep.counts()
    a = _flat(read_labels(out / "labels.parquet")["labels"])
    assert np.array_equal(a, _flat(read_labels(tmp_path / "b7" / "labels.parquet")["labels"]))
    g64, g7 = read_grid(out / "grid.parquet"), read_grid(tmp_path / "b7" / "grid.parquet")
    assert np.array_equal(g64.log_odds, g7.log_odds) and np.array_equal(g64.free_since, g7.free_since)
    assert np.array_equal(g64.hit_since, g7.hit_since) and (g64.hit_since != NEVER).any()
    hs = individuate(discovery_scans, tmp_path / "hs", DiscoveryParams(hindsight=True))
    assert hs.mode == "hindsight" and read_metadata(tmp_path / "hs" / "labels.parquet")["params"]["hindsight"]
    h = _flat(read_labels(tmp_path / "hs" / "labels.parquet")["labels"])
    # the final grid knows more transient cells: every online-dynamic reading stays dynamic
    assert hs.dynamic >= rep.dynamic and np.all(h[a == DYNAMIC] == DYNAMIC)
    assert np.all(a[h == STATIC] == STATIC)


def test_overlay(discovered):
    from mcap.reader import make_reader

    out, rep = discovered
    with (out / "overlay.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas == {"/scan": "foxglove.LaserScan", "/tf": "foxglove.FrameTransforms", "/grid": "foxglove.Grid",
                       "/dynamic": "foxglove.PointCloud", "/snapshots": "foxglove.SceneUpdate"}
    assert counts["/scan"] == counts["/tf"] == counts["/dynamic"] == counts["/snapshots"] == rep.scans
    assert counts["/grid"] == 5 + 1          # every 5 s of a 30 s log, and the final grid


def test_overlay_grids_come_every_period_whatever_the_update_batch(discovery_scans: Path, discovered,
                                                                   tmp_path: Path):
    """The grid is updated batch_scans scans at a time; the overlay's updates also end at each period's
    start, so grids come every grid_period s (to a scan), not at the next batch's end (at 12 Hz, 32
    scans are 2.7 s: a 1 s period gave grids 2.7 s apart), and the labels are the same."""
    from mcap.reader import make_reader

    out, _ = discovered
    for period, batch in ((1.0, 32), (0.5, 100)):
        o = tmp_path / f"p{period}"
        individuate(discovery_scans, o, DiscoveryParams(batch_scans=batch), overlay=o / "ov.mcap", grid_period=period)
        with (o / "ov.mcap").open("rb") as fh:
            t = np.array([m.log_time for _, _, m in make_reader(fh).iter_messages(topics=["/grid"])]) / 1e9
        gaps = np.diff(t[:-1])                                 # the last is the final grid
        assert len(t) >= 29 / period and np.all(np.abs(gaps - period) <= 1 / 12 + 1e-6), gaps
        assert np.array_equal(_flat(read_labels(o / "labels.parquet")["labels"]),
                              _flat(read_labels(out / "labels.parquet")["labels"]))


def test_figure_4_1(discovery_scans: Path, discovered, tmp_path: Path):
    from stages.figures import fig_4_1

    out, rep = discovered
    snaps = read_snapshots(out / "snapshots.parquet")
    scan = int(np.bincount(snaps["scan_index"].to_numpy()).argmax())
    png = fig_4_1(discovery_scans, out / "grid.parquet", out / "snapshots.parquet", scan, tmp_path / "f.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    with pytest.raises(InputError, match="no scan 100000"):
        fig_4_1(discovery_scans, out / "grid.parquet", out / "snapshots.parquet", 100_000, tmp_path / "g.png")


def test_cli(discovery_scans: Path, tmp_path: Path):
    out = tmp_path / "cli"
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(out), "--figure-scan", "300"])
    assert r.exit_code == 0, r.output
    line = r.output.strip().splitlines()[0]
    assert line.startswith(f"{out}: 360 scans") and "% static" in line and "% dynamic" in line and "snapshots" in line
    assert (out / "fig_4_1_scan300.png").exists()
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(out)])
    assert r.exit_code == 2 and "already exists (use --force" in r.output and "Traceback" not in r.output
    # a figure scan the table lacks fails before the work (it had failed after writing every artifact)
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(tmp_path / "z"), "--figure-scan", "360"])
    assert r.exit_code == 2 and "no scan 360 (the table has 360 scans" in r.output and not (tmp_path / "z").exists()
    bad = tmp_path / "p.toml"
    bad.write_text("delta = 1\n")
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(tmp_path / "x"), "--params", str(bad)])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "unknown parameter(s) delta" in r.output
    r = runner.invoke(app, ["individuate", str(tmp_path / "p.toml"), "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "not a Parquet file" in r.output


# ---------------------------------------------------------------------------------------------
# a real log: 768 beams over 270°, a fixed laser, one person walking past (leg_tracker)


def test_real_log_with_a_person_walking_past(tmp_path: Path):
    from stages.ingest import ingest

    real = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"     # as in conftest.py
    bag = real / "leg_tracker" / "positive_1_sequence.bag"
    if not bag.exists():
        pytest.skip(f"{bag} not there")
    scans = tmp_path / "scans.parquet"
    ingest(bag, scans)
    rep = individuate(scans, tmp_path / "out")
    labels = read_labels(tmp_path / "out" / "labels.parquet")
    assert rep.scans == labels.num_rows == 400
    assert all(len(x) == 768 for x in labels["labels"].to_pylist()[:5])
    returns = rep.readings - rep.no_return
    assert rep.static > 0.9 * returns and 0 < rep.dynamic < 0.05 * returns
    # once the person has walked off their first places, most scans hold a snapshot of their legs
    snaps = read_snapshots(tmp_path / "out" / "snapshots.parquet")
    big = np.zeros(400, dtype=bool)
    big[snaps["scan_index"].to_numpy()[snaps["n_points"].to_numpy() >= 3]] = True
    assert big[100:].mean() > 0.8


def test_a_scan_table_damaged_inside_is_named(discovery_scans: Path, tmp_path: Path):
    """A page that does not decompress (its footer intact): one InputError naming the table, not the
    codec's bare 'ZSTD decompression failed'."""
    data = bytearray(discovery_scans.read_bytes())
    data[len(data) // 3: len(data) // 3 + 2000] = bytes(2000)
    bad = tmp_path / "c.parquet"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"c.parquet: cannot read it after row \d+ \("):
        individuate(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_cli_a_figure_there_is_not_overwritten_without_force(discovery_scans: Path, tmp_path: Path):
    """individuate --figure-scan (and learn-shapes/classify --figure) checked only their tables: a figure
    already there was replaced without --force."""
    from typer.testing import CliRunner

    from opal_cli.main import app

    runner = CliRunner()
    out = tmp_path / "d"
    out.mkdir()
    (out / "fig_4_1_scan5.png").write_text("mine")
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(out), "--figure-scan", "5"])
    assert r.exit_code == 2 and "fig_4_1_scan5.png: already exists (use --force to overwrite)" in r.output
    assert (out / "fig_4_1_scan5.png").read_text() == "mine" and not (out / "snapshots.parquet").exists()
    (out / "fig_4_3.png").write_text("mine")
    r = runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert runner.invoke(app, ["track", str(out)]).exit_code == 0
    r = runner.invoke(app, ["learn-shapes", str(out), "--scans", str(discovery_scans), "--figure"])
    assert r.exit_code == 2 and "fig_4_3.png: already exists" in r.output and not (out / "shapes.parquet").exists()
    assert (out / "fig_4_3.png").read_text() == "mine"
