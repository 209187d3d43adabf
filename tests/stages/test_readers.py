"""The log readers on the real logs of /work/shared/data/real (ROS 1 bags, rosbag2 MCAP, CARMEN) and on
small logs written here: scan counts, beams, angles, poses (tf, pose topics, CARMEN lines), the ROS 1
and ROS 2 copies of the demo giving the same table, every bad-input path, and the CLI options."""

from __future__ import annotations

import bz2
import gzip
import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.artifacts import read_metadata
from stages.errors import InputError, OpalError, ParameterError
from stages.ingest import IngestParams, ingest, read_scans
from stages.readers import detect_format
from stages.readers.carmen import stamp_ns
from stages.readers.info import log_info
from stages.readers.ros1 import _decompress, laserscan_ros1
from stages.readers.ros2 import laserscan_cdr, pose_msg_cdr, tfmessage_cdr, tfmessages_batch
from stages.readers.tf import TfTree, compose_poses, invert_poses, parse_pose_spec
from tests.stages.ros_babbling import to_ros1 as _to_ros1
from tests.stages.ros_babbling import write_ros1, write_ros2

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
DEMO_BAG = REAL / "leg_tracker" / "demo_stationary_simple_environment.bag"
SEQ_BAG = REAL / "leg_tracker" / "positive_1_sequence.bag"
ANNOTATED_BAG = REAL / "leg_tracker" / "positive_1_annotated.bag"
DEMO_ROS2 = REAL / "ros2" / "demo_stationary_simple_environment"
FREIBURG_ROS2 = REAL / "ros2" / "freiburg-079"
FREIBURG_MCAP = FREIBURG_ROS2 / "freiburg-079.mcap"
FREIBURG_CARMEN = REAL / "carmen" / "freiburg-079-corrected.log.gz"
INTEL_CARMEN = REAL / "carmen" / "intel-corrected.log.gz"

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason="the real logs are not there")

runner = CliRunner()


@pytest.fixture(scope="module")
def tables(tmp_path_factory: pytest.TempPathFactory):
    """Ingest a real log once per module: ``tables(path, **params) -> (table, report)``."""
    cache: dict = {}
    d = tmp_path_factory.mktemp("real")

    def get(path: Path, **kw):
        key = (str(path), tuple(sorted(kw.items())))
        if key not in cache:
            out = d / f"t{len(cache)}.parquet"
            rep = ingest(path, out, IngestParams(**kw))
            cache[key] = (read_scans(out), rep, out)
        return cache[key][:2]

    return get


def _ranges(table) -> np.ndarray:
    """The ranges as a (scans, beams) array (every scan has the same number of beams)."""
    flat = pc.list_flatten(table["ranges"]).to_numpy()
    return flat.reshape(table.num_rows, -1)


def _poses(table) -> np.ndarray:
    return np.column_stack([table[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta")])


# ---------------------------------------------------------------------------------------------
# the real logs


@pytest.mark.parametrize("path, fmt, topic, scans, beams, first_deg, last_deg", [
    (DEMO_BAG, "ros1", "/scan", 1265, 512, -90.0, 89.65),
    (SEQ_BAG, "ros1", "right_scan", 400, 768, -135.0, 134.65),
    (ANNOTATED_BAG, "ros1", "/training_scan", 197, 768, -135.0, 134.65),
    (DEMO_ROS2, "ros2", "/scan", 1265, 512, -90.0, 89.65),
    (FREIBURG_ROS2, "ros2", "/scan", 4791, 360, -90.0, 89.5),
    (FREIBURG_CARMEN, "carmen", "FLASER", 4791, 360, -90.0, 89.5),
    (INTEL_CARMEN, "carmen", "FLASER", 906, 180, -90.0, 89.0),
], ids=["demo_bag", "sequence_bag", "annotated_bag", "demo_ros2", "freiburg_ros2", "freiburg_carmen",
        "intel_carmen"])
def test_real_logs(tables, path, fmt, topic, scans, beams, first_deg, last_deg):
    t, rep = tables(path)
    assert detect_format(path) == fmt and rep.format == fmt and rep.scan_topic == topic
    assert rep.scans == t.num_rows == scans
    assert not rep.truncated and rep.dropped_no_pose == 0
    lengths = set(pc.list_value_length(t["ranges"]).to_pylist())
    assert lengths == {beams}
    a0, inc = t["angle_min"].to_numpy(), t["angle_increment"].to_numpy()
    assert np.all(a0 == a0[0]) and np.all(inc == inc[0])
    assert math.degrees(a0[0]) == pytest.approx(first_deg, abs=1e-4)
    assert math.degrees(a0[0] + (beams - 1) * inc[0]) == pytest.approx(last_deg, abs=0.01)
    assert np.all(np.diff(t["time_ns"].to_numpy()) >= 0)
    r = _ranges(t)
    assert np.isfinite(r).any() and not np.isnan(r).any() and (r[np.isfinite(r)] >= 0).all()


def test_field_of_view_of_the_leg_tracker_bags(tables):
    t, _ = tables(SEQ_BAG)
    inc = t["angle_increment"][0].as_py()
    assert math.degrees(768 * inc) == pytest.approx(270.0, abs=0.01)
    assert t["range_max"][0].as_py() == pytest.approx(11.0)
    r = _ranges(t)
    assert r[np.isfinite(r)].max() <= 11.0 and r[np.isfinite(r)].min() >= 0.03 - 1e-6
    t, _ = tables(DEMO_BAG)
    assert math.degrees(t["angle_increment"][0].as_py()) == pytest.approx(0.3516, abs=1e-4)
    assert t["range_max"][0].as_py() == pytest.approx(5.6)


def test_stationary_bags_get_the_identity_pose_with_a_warning(tables):
    t, rep = tables(DEMO_BAG)
    assert rep.pose_source == "static:0,0,0"
    assert np.all(_poses(t) == 0.0)
    assert any("no /tf in the log" in w and "static:0,0,0" in w for w in rep.warnings("x"))


def test_intel_keeps_every_line_but_four_scans_going_back_in_time(tables):
    t, rep = tables(INTEL_CARMEN)
    assert rep.scans + rep.dropped_time_backwards == 910 and rep.dropped_time_backwards == 4
    assert rep.skipped_lines == 0
    assert t["range_max"][0].as_py() == 80.0  # no PARAM robot_front_laser_max in this log
    first = _first_flaser(INTEL_CARMEN)
    assert _poses(t)[0] == pytest.approx(first["pose"], abs=1e-12)  # robot_frontlaser_offset 0.0


def test_ros1_and_ros2_demo_tables_are_identical(tables):
    a, ra = tables(DEMO_BAG)
    b, rb = tables(DEMO_ROS2)
    assert a.num_rows == b.num_rows == 1265
    assert ra.messages_read == rb.messages_read == 1265  # one topic: every message is a scan
    for col in ("time_ns", "pose_x", "pose_y", "pose_theta", "angle_min", "angle_increment", "range_max"):
        assert a[col].equals(b[col]), col
    assert np.array_equal(_ranges(a), _ranges(b))  # +inf where no return, on both
    assert a.equals(b)


def _first_flaser(path: Path) -> dict:
    offset = 0.0
    with gzip.open(path, "rt") as fh:
        for line in fh:
            f = line.split()
            if f[:2] == ["PARAM", "robot_frontlaser_offset"]:
                offset = float(f[2])
            if f and f[0] == "FLASER":
                n = int(f[1])
                x, y, th = (float(v) for v in f[2 + n:5 + n])
                return {"offset": offset, "robot": (x, y, th), "t": f[8 + n],
                        "pose": (x + offset * math.cos(th), y + offset * math.sin(th), th)}
    raise AssertionError("no FLASER line")


def test_freiburg_first_pose_from_the_carmen_line_equals_the_ros2_tf_pose(tables):
    first = _first_flaser(FREIBURG_CARMEN)
    assert first["offset"] == -0.04 and first["t"] == "0.227623"
    c, _ = tables(FREIBURG_CARMEN)
    r, rep = tables(FREIBURG_ROS2)
    assert rep.pose_source == "tf:map"
    assert c["time_ns"][0].as_py() == r["time_ns"][0].as_py() == 227_623_000
    assert _poses(c)[0] == pytest.approx(first["pose"], abs=1e-12)
    assert _poses(r)[0] == pytest.approx(first["pose"], abs=1e-9)  # map→base_link ∘ base_link→laser
    # and every scan after it: the ROS 2 twin's tf tree gives the CARMEN lines' poses
    assert np.array_equal(c["time_ns"].to_numpy(), r["time_ns"].to_numpy())
    d = _poses(c) - _poses(r)
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < 1e-6
    # the same ranges below both logs' range limits (CARMEN's PARAM says 80.99 m, the LaserScan 81.9 m)
    assert c["range_max"][0].as_py() == 80.99 and r["range_max"][0].as_py() == pytest.approx(81.9)
    rc, rr = _ranges(c), _ranges(r)
    both = (rc < 80) | (rr < 80)
    assert np.array_equal(rc[both], rr[both])


def test_freiburg_tf_static_mount_and_odometry(tables):
    t, rep = tables(FREIBURG_ROS2, pose="tf:base_link")  # only /tf_static: base_link → laser
    assert rep.pose_source == "tf:base_link"
    assert np.allclose(_poses(t), [-0.04, 0.0, 0.0], atol=1e-12)
    odo, rep = tables(FREIBURG_ROS2, pose="/odom")  # odom → base_link from the topic, then /tf_static
    assert rep.pose_source == "/odom" and odo.num_rows == 4791
    carmen_odo, rep = tables(FREIBURG_CARMEN, pose="odom")
    assert rep.pose_source == "odom"
    d = _poses(odo) - _poses(carmen_odo)
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < 1e-6
    # in this corrected log the odometry fields were rewritten with the corrected pose too
    corrected, _ = tables(FREIBURG_ROS2)
    assert np.allclose(_poses(odo), _poses(corrected), atol=1e-9)


def test_no_tf_path_names_both_frames_and_the_frames_there(tmp_path: Path):
    with pytest.raises(InputError, match=r"freiburg-079: no tf path from frame 'odom' to the laser frame 'laser'; "
                                         r"frames there: base_link, laser, map"):
        ingest(FREIBURG_ROS2, tmp_path / "o.parquet", IngestParams(pose="tf:odom"))
    assert not (tmp_path / "o.parquet").exists()


def test_annotated_bag_scans_are_copies_of_sequence_scans(tables):
    a, _ = tables(ANNOTATED_BAG)
    s, _ = tables(SEQ_BAG)
    ra, rs = _ranges(a), _ranges(s)
    index = {row.tobytes(): i for i, row in enumerate(rs)}
    assert all(row.tobytes() in index for row in ra)


# ---------------------------------------------------------------------------------------------
# small ROS 2 logs written here (CDR from rosbags' serialiser: an encoder independent of ours)


@pytest.fixture(scope="module")
def ts2():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _stamp(ts2, t_ns: int):
    return ts2.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def _header(ts2, t_ns: int, frame: str):
    return ts2.types["std_msgs/msg/Header"](stamp=_stamp(ts2, t_ns), frame_id=frame)


def scan_msg(ts2, t_ns: int, ranges, a0=-math.pi / 2, inc=math.pi / 180, rmin=0.1, rmax=10.0, frame="laser"):
    r = np.asarray(ranges, dtype=np.float32)
    return ts2.types["sensor_msgs/msg/LaserScan"](
        header=_header(ts2, t_ns, frame), angle_min=a0, angle_max=a0 + (len(r) - 1) * inc, angle_increment=inc,
        time_increment=0.0, scan_time=0.1, range_min=rmin, range_max=rmax, ranges=r,
        intensities=np.zeros(len(r), dtype=np.float32))


def _quat(ts2, yaw: float):
    return ts2.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def tf_msg(ts2, items):
    T = ts2.types
    return T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=_header(ts2, t, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.5),
                                                   rotation=_quat(ts2, yaw)))
        for t, parent, child, x, y, yaw in items])


def pose_cov_msg(ts2, t_ns: int, frame: str, x: float, y: float, yaw: float):
    T = ts2.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=_quat(ts2, yaw))
    return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=_header(ts2, t_ns, frame),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)))


def odom_msg(ts2, t_ns: int, frame: str, child: str, x: float, y: float, yaw: float):
    T = ts2.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=_quat(ts2, yaw))
    v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return T["nav_msgs/msg/Odometry"](
        header=_header(ts2, t_ns, frame), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=v, angular=v),
                                                         covariance=np.zeros(36)))


T0 = 1_700_000_000_000_000_000
S = 100_000_000  # 0.1 s


def test_cdr_decoders_against_rosbags_serialiser(ts2):
    r = np.array([1.0, np.nan, np.inf, 0.05, 12.0, 3.5], dtype=np.float32)
    for le in (True, False):
        for frame in ("l", "laser", "base_laser_link"):  # every padding after the frame id
            b = ts2.serialize_cdr(scan_msg(ts2, T0 + 123, r, a0=2.0, inc=-0.01, frame=frame),
                                  "sensor_msgs/msg/LaserScan",
                                  little_endian=le)
            t, fr, a0, inc, rmin, rmax, ranges = laserscan_cdr(bytes(b))
            assert (t, fr, rmin, rmax) == (T0 + 123, frame.encode(), pytest.approx(0.1), 10.0)
            assert a0 == pytest.approx(2.0) and inc == pytest.approx(-0.01)
            assert np.array_equal(ranges, r, equal_nan=True)
        b = ts2.serialize_cdr(tf_msg(ts2, [(T0, "map", "odom", 1.0, 2.0, 0.3),
                                           (T0 + 5, "/odom", "base_link", -1, 0.5, -3.0)]),
                              "tf2_msgs/msg/TFMessage", little_endian=le)
        got = tfmessage_cdr(bytes(b))
        assert [g[:3] for g in got] == [(T0, "map", "odom"), (T0 + 5, "/odom", "base_link")]
        assert np.allclose([g[3:] for g in got], [(1.0, 2.0, 0.3), (-1, 0.5, -3.0)])


def test_tf_chain_with_interpolation_and_tolerance(tmp_path: Path, ts2):
    """map → odom (sparse) → base_link (every 0.1 s) → laser (static): composed at each scan's stamp."""
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_link", "laser", 0.2, 0.1, math.pi / 2)]))]
    msgs += [("/tf", T0 + k * 10 * S, tf_msg(ts2, [(T0 + k * 10 * S, "map", "odom", 10.0 * k, 0.0, 0.0)]))
             for k in range(3)]
    msgs += [("/tf", T0 + k * S, tf_msg(ts2, [(T0 + k * S, "odom", "base_link", 0.1 * k, 0.0, 0.01 * k)]))
             for k in range(21)]
    stamps = [T0 - 5 * S, T0 + S // 2, T0 + 15 * S, T0 + 20 * S, T0 + 30 * S]  # before, between, ..., after
    msgs += [("/scan", t, scan_msg(ts2, t, [1.0, 2.0, 3.0])) for t in stamps]
    log = write_ros2(tmp_path / "chain.mcap", ts2, sorted(msgs, key=lambda m: m[1]))
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(pose_tolerance=0.6))
    t = read_scans(tmp_path / "o.parquet")
    assert rep.pose_source == "tf:map"
    # the first scan is 0.5 s before any transform: within the 0.6 s tolerance, it takes the first
    # samples; the last is 1 s after the last odom → base_link sample: dropped and counted. The 1 s
    # gaps of map → odom are within twice the tolerance, so the scans between interpolate.
    assert rep.dropped_no_pose == 1 and t["time_ns"].to_pylist() == stamps[:4]

    def expect(tt: float) -> np.ndarray:
        c = min(max(tt, 0.0), 2.0)
        ox, bx, bth = 10.0 * c, c, 0.1 * c  # map → odom, odom → base_link (linear in time)
        x = ox + bx + math.cos(bth) * 0.2 - math.sin(bth) * 0.1
        y = math.sin(bth) * 0.2 + math.cos(bth) * 0.1
        return np.array([x, y, bth + math.pi / 2])

    got = _poses(t)
    for i, tt in enumerate([-0.5, 0.05, 1.5, 2.0]):
        assert got[i] == pytest.approx(expect(tt), abs=1e-9), i


def test_pose_topics_odometry_and_amcl(tmp_path: Path, ts2):
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_link", "laser", 0.3, 0.0, 0.0)]))]
    for k in range(11):
        t = T0 + k * S
        msgs.append(("/odom", t, odom_msg(ts2, t, "odom", "base_link", 0.1 * k, 0.0, 0.0)))
        msgs.append(("/amcl_pose", t, pose_cov_msg(ts2, t, "map", 5.0, 0.2 * k, math.pi / 2)))
        msgs.append(("/tf", t, tf_msg(ts2, [(t, "odom", "base_link", 99.0, 99.0, 0.0)])))  # overridden
        if k < 10:
            msgs.append(("/scan", t + S // 2, scan_msg(ts2, t + S // 2, [1.0, 2.0])))
    log = write_ros2(tmp_path / "poses.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "a.parquet", IngestParams(pose="/odom"))
    p = _poses(read_scans(tmp_path / "a.parquet"))
    assert rep.scans == 10 and rep.pose_source == "/odom"
    assert p[:, 0] == pytest.approx(0.1 * np.arange(10) + 0.05 + 0.3) and np.allclose(p[:, 1:], 0)
    rep = ingest(log, tmp_path / "b.parquet", IngestParams(pose="/amcl_pose"))  # pose of base_link in map
    p = _poses(read_scans(tmp_path / "b.parquet"))
    assert rep.scans == 10 and np.allclose(p[:, 0], 5.0) and p[:, 1] == pytest.approx(0.2 * np.arange(10) + 0.1 + 0.3)
    assert np.allclose(p[:, 2], math.pi / 2)
    with pytest.raises(InputError,
                       match=r"pose topic /scan is sensor_msgs/msg/LaserScan, expected nav_msgs/msg/Odometry"):
        ingest(log, tmp_path / "c.parquet", IngestParams(pose="/scan"))
    with pytest.raises(InputError, match=r"no pose topic /gps; topics there: /amcl_pose \("):
        ingest(log, tmp_path / "c.parquet", IngestParams(pose="/gps"))
    assert not (tmp_path / "c.parquet").exists()


def test_ros_range_conventions_and_angles(tmp_path: Path, ts2):
    """NaN, ±inf and ranges outside [range_min, range_max] are no return; a negative increment and a
    360° field of view are kept; a zero header stamp falls back to the log time; big-endian CDR."""
    inc = -2 * math.pi / 360
    r = np.full(360, 2.0, dtype=np.float32)
    r[:6] = [np.nan, np.inf, -np.inf, 0.05, 10.5, 10.0]
    msgs = [("/scan", T0 + k * S, scan_msg(ts2, 0 if k == 2 else T0 + k * S, r, a0=math.pi, inc=inc, rmin=0.1))
            for k in range(4)]
    for le in (True, False):
        log = write_ros2(tmp_path / f"conv{le}.mcap", ts2, msgs, little_endian=le)
        rep = ingest(log, tmp_path / f"o{le}.parquet", IngestParams(pose="static:1,2,0.5"))
        t = read_scans(tmp_path / f"o{le}.parquet")
        assert rep.scans == 4 and t["time_ns"].to_pylist() == [T0 + k * S for k in range(4)]
        row = _ranges(t)[0]
        assert np.isinf(row[:5]).all() and row[5] == 10.0 and (row[6:] == 2.0).all()
        assert t["angle_min"][0].as_py() == pytest.approx(math.pi)
        assert t["angle_increment"][0].as_py() == pytest.approx(inc)
        assert np.allclose(_poses(t), [1, 2, 0.5])


def test_beam_count_changing_mid_log_is_an_error_naming_the_scan(tmp_path: Path, ts2):
    msgs = [("/scan", T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0] * (4 if k == 2 else 5))) for k in range(4)]
    log = write_ros2(tmp_path / "beams.mcap", ts2, msgs)
    with pytest.raises(InputError,
                       match=r"beams.mcap: /scan changes its beam count at scan 3: 4 beams, 5 in the scans before"):
        ingest(log, tmp_path / "o.parquet")
    msgs[3] = ("/scan", T0 + 3 * S, scan_msg(ts2, T0 + 3 * S, [1.0] * 5, a0=-1.0))
    msgs[2] = ("/scan", T0 + 2 * S, scan_msg(ts2, T0 + 2 * S, [1.0] * 5))
    log = write_ros2(tmp_path / "angles.mcap", ts2, msgs)
    with pytest.raises(InputError, match=r"changes its beam angles at scan 4"):
        ingest(log, tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


def test_scan_topic_choice(tmp_path: Path, ts2):
    msgs = [("/tf", T0, tf_msg(ts2, [(T0, "map", "base_link", 0, 0, 0)]))]
    log = write_ros2(tmp_path / "tf_only.mcap", ts2, msgs)
    with pytest.raises(InputError, match=r"tf_only.mcap: no LaserScan topic \(sensor_msgs/msg/LaserScan\); "
                                         r"topics there: /tf \(tf2_msgs/msg/TFMessage\)"):
        ingest(log, tmp_path / "o.parquet")
    msgs = [(topic, T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0, 2.0]))
            for k in range(3) for topic in ("/front", "/rear")]
    log = write_ros2(tmp_path / "two.mcap", ts2, msgs)
    with pytest.raises(InputError, match=r"several LaserScan topics \(/front, /rear\): choose one with --scan-topic"):
        ingest(log, tmp_path / "o.parquet")
    with pytest.raises(InputError, match=r"no LaserScan topic /side; LaserScan topics there: /front, /rear"):
        ingest(log, tmp_path / "o.parquet", IngestParams(scan_topic="/side"))
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(scan_topic="rear"))  # the leading slash is optional
    assert rep.scans == 3 and rep.scan_topic == "/rear"
    assert read_metadata(tmp_path / "o.parquet")["params"]["scan_topic"] == "/rear"


def test_truncated_mcap_reads_what_is_intact(tmp_path: Path, tables):
    full, _ = tables(FREIBURG_ROS2)
    data = FREIBURG_MCAP.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rep = ingest(cut, tmp_path / "o.parquet")
    assert rep.truncated and 1000 < rep.scans < 4791 and rep.pose_source == "tf:map"
    assert any("cut off" in w and "recovered" in w for w in rep.warnings(str(cut)))
    t = read_scans(tmp_path / "o.parquet")
    assert t.equals(full.slice(0, t.num_rows))
    # no summary: the topics are known only at the end, where a pose topic that is not there is named
    with pytest.raises(InputError, match=r"cut.mcap: no pose topic /gps; topics there: /odom \(nav_msgs"):
        ingest(cut, tmp_path / "g.parquet", IngestParams(pose="/gps"))


def _chunked_scans(tmp_path: Path, ts2) -> tuple[Path, list[int], list[int]]:
    """40 scans in uncompressed chunks of a few scans each; each chunk's start offset and the scans
    before it."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType

    msgs = [("/scan", T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0 + 0.01 * k, 2.0])) for k in range(40)]
    log = write_ros2(tmp_path / "chunked.mcap", ts2, msgs, chunk_size=600, compression=CompressionType.NONE)
    with log.open("rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    before = [sum(1 for t in range(40) if T0 + t * S < c.message_start_time) for c in chunks]
    assert len(chunks) >= 5 and before[0] == 0 and all(c.chunk_length > 300 for c in chunks)
    return log, [c.chunk_start_offset for c in chunks], before


def test_a_damaged_chunk_stops_the_read_before_it(tmp_path: Path, ts2):
    """A flipped byte inside an uncompressed chunk still "decompresses": its CRC-32 catches it, and
    the scans of the chunks before it are kept, those of the damaged one are not."""
    log, starts, before = _chunked_scans(tmp_path, ts2)
    whole = ingest(log, tmp_path / "whole.parquet", IngestParams(pose="static:0,0,0"))
    assert whole.scans == 40 and not whole.truncated
    data = bytearray(log.read_bytes())
    data[starts[3] + 200] ^= 0x10  # inside the chunk's records, past its header
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = ingest(bad, tmp_path / "bad.parquet", IngestParams(pose="static:0,0,0"))
    assert rep.truncated and rep.problem == f"chunk at byte {starts[3] + 9} fails its CRC-32 check"
    assert rep.scans == before[3]
    assert read_scans(tmp_path / "bad.parquet").equals(read_scans(tmp_path / "whole.parquet").slice(0, before[3]))


def test_a_log_cut_between_two_chunks_is_said_to_be_cut_off(tmp_path: Path, ts2):
    """A recorder killed just after writing a chunk leaves a file ending between records, without its
    data-end record and summary: that is cut off too, not a whole log."""
    log, starts, before = _chunked_scans(tmp_path, ts2)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:starts[2]])
    rep = ingest(cut, tmp_path / "cut.parquet", IngestParams(pose="static:0,0,0"))
    assert rep.truncated and rep.scans == before[2]
    assert rep.problem == f"file ends at byte {starts[2]}, between records, without its data-end record"
    assert any("cut off" in w for w in rep.warnings(str(cut)))


def test_a_log_cut_off_before_its_first_scan_says_so(tmp_path: Path, discovery_log: Path):
    """A log cut off inside its first chunk holds no topic: the error says it is cut off, not only that
    the scan topic is missing; a ROS 2 MCAP is still read as one (its header's profile says ros2)."""
    from stages.mcap_io import mcap_profile

    for src, name, missing in ((discovery_log, "sim.mcap", "no /scan topic"),
                               (FREIBURG_MCAP, "ros2.mcap", "no LaserScan topic (sensor_msgs/msg/LaserScan)"),
                               (DEMO_BAG, "ros1.bag", "no LaserScan topic (sensor_msgs/msg/LaserScan)")):
        cut = tmp_path / name
        cut.write_bytes(src.read_bytes()[:100 if name.endswith(".bag") else 5000])
        with pytest.raises(InputError) as err:
            ingest(cut, tmp_path / f"{name}.parquet")
        msg = str(err.value)
        assert msg.startswith(f"{cut}: {missing}; topics there: none (the log is cut off or damaged: "), msg
        assert "\n" not in msg and not (tmp_path / f"{name}.parquet").exists()
    assert mcap_profile(FREIBURG_MCAP) == "ros2" and mcap_profile(tmp_path / "ros2.mcap") == "ros2"
    assert mcap_profile(discovery_log) == "" and mcap_profile(DEMO_BAG) == ""


def test_a_folder_of_unrelated_mcaps_is_not_read_as_one_bag(tmp_path: Path, discovery_log: Path):
    """Without metadata.yaml, several files are one bag only as its splits (NAME_0.mcap, NAME_1.mcap);
    others would be merged into one time line with scans dropped as going back in time."""
    from stages.readers import rosbag2_files

    two = tmp_path / "two"
    two.mkdir()
    for name in ("a.mcap", "b.mcap"):
        (two / name).write_bytes(b"x")
    with pytest.raises(InputError) as err:
        ingest(two, tmp_path / "o.parquet")
    assert str(err.value) == (f"{two}: no metadata.yaml, and its 2 .mcap files are not the splits of one bag "
                              "(NAME_0.mcap, NAME_1.mcap, ...): a.mcap, b.mcap; give one file, or the bag's "
                              "metadata.yaml")
    for name in ("a.mcap", "b.mcap"):
        (two / name).rename(two / f"run_{'10' if name == 'a.mcap' else '2'}.mcap")
    assert [p.name for p in rosbag2_files(two)] == ["run_2.mcap", "run_10.mcap"]     # by split index
    (two / "run_2.mcap").rename(two / "other_2.mcap")
    with pytest.raises(InputError, match="are not the splits of one bag"):
        rosbag2_files(two)
    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / "sim.mcap").write_bytes(discovery_log.read_bytes())
    with pytest.raises(InputError, match=r"/scan \(foxglove.LaserScan\).*; it holds a simulated log, which is read "
                                         r"as a file: give its .mcap file, not the folder$"):
        ingest(ours, tmp_path / "o.parquet")


def test_truncated_bag_reads_what_is_intact(tmp_path: Path, tables):
    full, _ = tables(DEMO_BAG)
    data = DEMO_BAG.read_bytes()
    for frac in (0.3, 0.9):
        cut = tmp_path / f"cut{frac}.bag"
        cut.write_bytes(data[: int(len(data) * frac)])
        rep = ingest(cut, tmp_path / f"o{frac}.parquet")
        assert rep.truncated and 100 < rep.scans < 1265
        assert any("cut off" in w and "no readable index" in w for w in rep.warnings(str(cut)))
        t = read_scans(tmp_path / f"o{frac}.parquet")
        assert t.equals(full.slice(0, t.num_rows))


def test_zero_byte_files(tmp_path: Path):
    for name in ("e.bag", "e.mcap", "e.db3", "e.log.gz", "e.log", "e"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(InputError, match=rf"{name}: empty file \(0 bytes\)"):
            ingest(tmp_path / name, tmp_path / "o.parquet")
    (tmp_path / "d").mkdir()
    with pytest.raises(InputError, match=r"d: a folder but not a rosbag2 bag"):
        ingest(tmp_path / "d", tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


# ---------------------------------------------------------------------------------------------
# ROS 1 with tf: a bag written here from the ROS 2 freiburg twin


@pytest.fixture(scope="module")
def freiburg_ros1(tmp_path_factory: pytest.TempPathFactory, ts2) -> Path:
    """The first 40 s of the freiburg twin as a ROS 1 bag (tf2_msgs/TFMessage, Odometry, frames with '/')."""
    from mcap.reader import make_reader
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    ts1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    out = tmp_path_factory.mktemp("ros1") / "freiburg.bag"
    with FREIBURG_MCAP.open("rb") as fh, Writer(out) as w:
        conns = {}
        for schema, channel, message in make_reader(fh).iter_messages():
            if message.log_time > 40 * 10**9:
                break
            msg = ts2.deserialize_cdr(message.data, schema.name)
            if schema.name == "tf2_msgs/msg/TFMessage":
                for tr in msg.transforms:
                    tr.header.frame_id = "/" + tr.header.frame_id
            if channel.topic not in conns:
                conns[channel.topic] = w.add_connection(channel.topic, schema.name, typestore=ts1)
            w.write(conns[channel.topic], message.log_time, ts1.serialize_ros1(_to_ros1(msg, ts1), schema.name))
    return out


def test_ros1_bag_with_tf_gives_the_ros2_poses(tables, freiburg_ros1: Path):
    t, rep = tables(freiburg_ros1)
    full, _ = tables(FREIBURG_ROS2)
    assert rep.format == "ros1" and rep.pose_source == "tf:map" and 150 < rep.scans < 4791
    head = full.slice(0, t.num_rows).cast(t.schema)
    # the ROS 1 reader turns each quaternion into a heading with math.atan2, the ROS 2 one a column at a
    # time with numpy's arctan2, whose SIMD kernels (AVX-512 here) may differ in the last bit
    assert np.allclose(_poses(t), _poses(head), rtol=0, atol=1e-12)
    poses = ["pose_x", "pose_y", "pose_theta"]
    assert t.drop_columns(poses).equals(head.drop_columns(poses))
    odo, rep = tables(freiburg_ros1, pose="/odom")
    full_odo, _ = tables(FREIBURG_ROS2, pose="/odom")
    assert np.allclose(_poses(odo), _poses(full_odo)[: odo.num_rows], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# CARMEN written here


def _flaser(n: int, t: str, x=1.0, y=2.0, th=0.5, r=1.5) -> str:
    return f"FLASER {n} {' '.join([f'{r:g}'] * n)} {x:g} {y:g} {th:g} 0 0 0 {t} host {t}"


def test_carmen_malformed_lines_are_skipped_and_counted(tmp_path: Path):
    lines = ["# a comment", "PARAM robot_frontlaser_offset 0.1 host 0", _flaser(4, "1.0"),
             _flaser(4, "1.1").replace(" 1.5 1.5", " 1.5", 1),  # a reading missing: 14 fields instead of 15
             _flaser(4, "1.2"), "FLASER 4 1 2 x 4 1 2 3 0 0 0 1.3 host 1.3", _flaser(4, "1.4"), "ODOM 1 2 3"]
    log = tmp_path / "a.log"
    log.write_text("\n".join(lines) + "\n")
    assert detect_format(log) == "carmen"
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.scans == 3 and rep.skipped_lines == 2 and rep.first_skipped_line == 4
    w = rep.warnings(str(log))
    assert any("2 malformed lines skipped (the first at line 4)" in x for x in w)
    assert any("line 4 skipped: FLASER with 4 readings needs 15 fields, has 14" in x for x in w)
    assert any("line 6 skipped" in x for x in w)
    t = read_scans(tmp_path / "o.parquet")
    assert t["time_ns"].to_pylist() == [1_000_000_000, 1_200_000_000, 1_400_000_000]
    assert _poses(t)[0] == pytest.approx([1 + 0.1 * math.cos(0.5), 2 + 0.1 * math.sin(0.5), 0.5])
    assert t["angle_min"][0].as_py() == -math.pi / 2 and t["angle_increment"][0].as_py() == math.pi / 3


@pytest.mark.parametrize("n, step_deg, last_deg", [(180, 1.0, 89.0), (181, 1.0, 90.0), (360, 0.5, 89.5),
                                                   (361, 0.5, 90.0), (401, 0.25, 10.0), (4, 60.0, 90.0)])
def test_carmen_flaser_beams_as_carmens_readlog_places_them(tmp_path: Path, n: int, step_deg: float, last_deg: float):
    """readlog.c: the first beam at −90°, carmen_laser_guess_angle_increment(n) apart (a 181-beam scan
    ended at +89.01° with an increment of π/n)."""
    log = tmp_path / "n.log"
    log.write_text(_flaser(n, "1.0") + "\n")
    ingest(log, tmp_path / "o.parquet")
    t = read_scans(tmp_path / "o.parquet")
    a0, inc = t["angle_min"][0].as_py(), t["angle_increment"][0].as_py()
    assert a0 == -math.pi / 2 and math.degrees(inc) == pytest.approx(step_deg)
    assert math.degrees(a0 + (n - 1) * inc) == pytest.approx(last_deg)


def test_carmen_pose_laser_takes_the_line_pose_as_the_lasers(tmp_path: Path):
    """CARMEN's writer puts the laser's pose on an FLASER/RLASER line (offset and, for the rear laser,
    +π applied): --pose laser reads it so, without applying them again; the default reads it as the
    robot's."""
    log = tmp_path / "l.log"
    log.write_text("PARAM robot_frontlaser_offset 0.5 host 0\nPARAM robot_rearlaser_offset 0.3 host 0\n"
                   + _flaser(4, "1.0", x=1.5, y=2.0, th=0.0) + "\n"
                   + _flaser(4, "1.1", x=0.7, y=2.0, th=4.0).replace("FLASER", "RLASER", 1) + "\n")
    for topic, want in (("FLASER", [1.5, 2.0, 0.0]), ("RLASER", [0.7, 2.0, 4.0 - 2 * math.pi])):
        ingest(log, tmp_path / f"{topic}.parquet", IngestParams(scan_topic=topic, pose="laser"))
        got = _poses(read_scans(tmp_path / f"{topic}.parquet"))[0]
        assert got == pytest.approx(want)                  # the heading in [−π, π), as every heading
    ingest(log, tmp_path / "robot.parquet", IngestParams(scan_topic="FLASER"))
    assert _poses(read_scans(tmp_path / "robot.parquet"))[0] == pytest.approx([2.0, 2.0, 0.0])


def test_carmen_rear_laser_has_its_own_range_limit(tmp_path: Path):
    """PARAM robot_rear_laser_max for RLASER (robot_front_laser_max was applied to both)."""
    log = tmp_path / "rr.log"
    log.write_text("PARAM robot_front_laser_max 3.0 host 0\nPARAM robot_rear_laser_max 5.0 host 0\n"
                   + "RLASER 3 2 4 6 1 2 0.5 0 0 0 1.0 host 1.0\n")
    ingest(log, tmp_path / "o.parquet")
    t = read_scans(tmp_path / "o.parquet")
    r = np.asarray(t["ranges"][0].as_py())
    assert t["range_max"][0].as_py() == 5.0 and r[:2] == pytest.approx([2.0, 4.0]) and np.isinf(r[2])


def test_a_carmen_log_with_a_long_comment_header_is_one(tmp_path: Path):
    log = tmp_path / "h.log"
    log.write_text("".join(f"# header line {k}\n" for k in range(80)) + _flaser(4, "1.0") + "\n")
    assert detect_format(log) == "carmen"
    gz = tmp_path / "h.log.gz"
    gz.write_bytes(gzip.compress(log.read_bytes()))
    assert detect_format(gz) == "carmen"


def test_carmen_readings_at_exactly_the_range_limit_are_returns(tmp_path: Path):
    """CARMEN ranges are float64: a reading of exactly robot_front_laser_max 5.6 is a return (float32(5.6)
    lies below 5.6, so a float32 limit alone dropped it); 5.61 is no return."""
    log = tmp_path / "lim.log"
    log.write_text("PARAM robot_front_laser_max 5.6 host 0\n" + "\n".join(
        f"FLASER 3 5.6 5.61 2 1 2 0.5 0 0 0 {t} host {t}" for t in ("1.0", "1.2")) + "\n")
    ingest(log, tmp_path / "o.parquet")
    r = np.asarray(read_scans(tmp_path / "o.parquet")["ranges"][0].as_py())
    assert r[0] == pytest.approx(5.6) and np.isinf(r[1]) and r[2] == pytest.approx(2.0)


def test_carmen_rear_laser_faces_backwards(tmp_path: Path):
    # RLASER: the rear laser sits robot_rearlaser_offset along the robot's x axis, turned by π
    line = _flaser(4, "2.0").replace("FLASER", "RLASER", 1)
    log = tmp_path / "rear.log"
    log.write_text("PARAM robot_rearlaser_offset 0.1 host 0\n" + line + "\n")
    ingest(log, tmp_path / "o.parquet")
    t = read_scans(tmp_path / "o.parquet")
    x, y, th = _poses(t)[0]
    assert (x, y) == pytest.approx((1 + 0.1 * math.cos(0.5), 2 + 0.1 * math.sin(0.5)))
    assert th == pytest.approx(0.5 + math.pi - 2 * math.pi)       # 0.5 + π, wrapped into [−π, π)


def test_carmen_robotlaser_and_errors(tmp_path: Path):
    # ROBOTLASER1 type start fov res max_range accuracy mode n r.. m e.. laser(3) robot(3) tv rv fs ss ta ts host lts
    rl = "ROBOTLASER1 0 -1.5 3.0 0.75 8.0 0.01 0 5 1 2 3 9 4 0 4.0 5.0 1.0 3.9 5.0 1.0 0 0 0 0 0 %s host %s"
    log = tmp_path / "r.log.gz"
    with gzip.open(log, "wt") as fh:
        fh.write("\n".join([rl % ("5.0", "7.0"), rl % ("5.5", "7.5")]) + "\n")
    rep = ingest(log, tmp_path / "o.parquet")
    t = read_scans(tmp_path / "o.parquet")
    assert rep.scan_topic == "ROBOTLASER1" and rep.scans == 2 and t["range_max"][0].as_py() == 8.0
    assert t["time_ns"].to_pylist() == [5_000_000_000, 5_500_000_000]  # ipc_ts, not logger_ts or a pose field
    info = log_info(log)  # opal inspect's line walk finds the same ipc_ts
    assert (info["start_ns"], info["end_ns"]) == (5_000_000_000, 5_500_000_000)
    assert _poses(t)[0] == pytest.approx([4.0, 5.0, 1.0])
    assert t["angle_min"][0].as_py() == -1.5 and t["angle_increment"][0].as_py() == 0.75
    assert np.isinf(_ranges(t)[0][3])  # 9 m > the 8 m maximum
    mixed = tmp_path / "m.log"
    mixed.write_text(_flaser(3, "1.0") + "\n" + (rl % ("2.0", "2.0")) + "\n")
    with pytest.raises(InputError, match=r"several laser message types \(FLASER, ROBOTLASER1 at line 2\)"):
        ingest(mixed, tmp_path / "x.parquet")
    assert ingest(mixed, tmp_path / "m.parquet", IngestParams(scan_topic="robotlaser1")).scans == 1
    beams = tmp_path / "b.log"
    beams.write_text("\n".join([_flaser(3, "1.0"), _flaser(3, "1.1"), _flaser(4, "1.2")]) + "\n")
    with pytest.raises(InputError, match=r"b.log: FLASER changes its beam count at scan 3: 4 beams, 3 in the scans"):
        ingest(beams, tmp_path / "y.parquet")
    none = tmp_path / "n.log"
    none.write_text("# a comment\nPARAM a 1 h 0\nODOM 0 0 0 0 0 0 1.0 h 1.0\n")       # comments are not types
    with pytest.raises(InputError,
                       match=r"n.log: no laser \(FLASER.*\) lines; message types there: ODOM \(1\), PARAM \(1\)"):
        ingest(none, tmp_path / "z.parquet")
    with pytest.raises(InputError, match=r"--pose 'tf:map' is not available for a CARMEN log"):
        ingest(beams, tmp_path / "z.parquet", IngestParams(pose="tf:map"))
    assert not any((tmp_path / n).exists() for n in ("x.parquet", "y.parquet", "z.parquet"))


def test_carmen_gzip_cut_off_reads_what_is_intact(tmp_path: Path, tables):
    full, _ = tables(INTEL_CARMEN)
    data = INTEL_CARMEN.read_bytes()
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(data[: len(data) // 2])
    rep = ingest(cut, tmp_path / "o.parquet")
    assert rep.truncated and 200 < rep.scans < 906
    assert any("cut off" in w and "compressed data ends" in w for w in rep.warnings(str(cut)))
    t = read_scans(tmp_path / "o.parquet")
    assert t.equals(full.slice(0, t.num_rows))
    plain = tmp_path / "cut.log"  # a plain log cut inside its last line
    text = gzip.decompress(data)
    plain.write_bytes(text[: len(text) // 3])
    rep = ingest(plain, tmp_path / "p.parquet")
    assert rep.truncated or rep.skipped_lines <= 1
    assert read_scans(tmp_path / "p.parquet").equals(full.slice(0, rep.scans))


# ---------------------------------------------------------------------------------------------
# units of the tf tree and the pose specs


def test_tf_tree_chain_goes_up_and_down():
    tree = TfTree()
    tree.add(0, "map", "odom", (1.0, 0.0, 0.0), static=True)
    tree.add(0, "odom", "base_link", (0.0, 1.0, math.pi / 2), static=True)
    tree.add(0, "base_link", "laser", (0.5, 0.0, 0.0), static=True)
    tree.add(0, "map", "camera", (0.0, 0.0, math.pi), static=True)
    assert tree.chain("map", "laser") == [("odom", 1), ("base_link", 1), ("laser", 1)]
    assert tree.chain("camera", "laser") == [("camera", -1), ("odom", 1), ("base_link", 1), ("laser", 1)]
    assert tree.chain("map", "nowhere") is None
    p, ok = tree.resolve(tree.chain("map", "laser"), np.array([5]), 0)
    assert ok.all() and p[0] == pytest.approx([1.0, 1.5, math.pi / 2])
    p, _ = tree.resolve(tree.chain("camera", "laser"), np.array([5]), 0)
    assert p[0] == pytest.approx([-1.0, -1.5, -math.pi / 2])
    tree.add(0, "elsewhere", "laser", (0, 0, 0))  # a second parent is ignored and counted
    assert tree.conflicts == 1 and tree.parent["laser"] == "base_link"


def test_tf_chain_up_an_edge_inverts_it():
    """An edge walked from child to parent (the fixed frame below the common ancestor) is inverted:
    a camera at (2, 0) turned 90° in the map sees a laser at map pose (1, 1.5, 90°) at (1.5, 1, 0).
    (A turn of π, as in the test above, is its own inverse and cannot tell.)"""
    tree = TfTree()
    tree.add(0, "map", "laser", (1.0, 1.5, math.pi / 2), static=True)
    tree.add(0, "map", "camera", (2.0, 0.0, math.pi / 2), static=True)
    chain = tree.chain("camera", "laser")
    assert chain == [("camera", -1), ("laser", 1)]
    p, ok = tree.resolve(chain, np.array([5]), 0)
    assert ok.all() and p[0] == pytest.approx([1.5, 1.0, 0.0], abs=1e-12)


def test_pose_specs():
    assert parse_pose_spec("").kind == "auto"
    assert parse_pose_spec("tf:/map").frame == "map" and parse_pose_spec("tf").frame == ""
    assert parse_pose_spec("static:1,-2,0.5").pose == (1.0, -2.0, 0.5)
    assert parse_pose_spec("/amcl_pose").topic == "/amcl_pose"
    for bad, why in (("static:1,2", "static:x,y,theta"), ("static:a,b,c", "static:x,y,theta"),
                     ("static:1,2,nan", "static:x,y,theta"), ("two words", "tf:FRAME, a topic name")):
        with pytest.raises(ParameterError, match=rf"--pose \(IngestParams\.pose\) '{bad}': expected {why}"):
            IngestParams(pose=bad)


# ---------------------------------------------------------------------------------------------
# the CLI


def test_cli_ingest_options(tmp_path: Path):
    out = tmp_path / "f.parquet"
    r = runner.invoke(app, ["ingest", str(FREIBURG_ROS2), "--out", str(out), "--pose", "tf:map"])
    assert r.exit_code == 0, r.output
    assert f"{out}: 4791 scans from {FREIBURG_ROS2} (ros2, /scan, pose tf:map)" in r.output
    out = tmp_path / "s.parquet"
    r = runner.invoke(app, ["ingest", str(SEQ_BAG), "-o", str(out), "--scan-topic", "right_scan",
                            "--pose", "static:1,2,0.5"])
    assert r.exit_code == 0, r.output
    assert "400 scans" in r.output and "static:0,0,0" not in r.output  # no warning about the pose
    assert np.allclose(_poses(read_scans(out)), [1, 2, 0.5])
    md = read_metadata(out)
    assert md["params"]["pose"] == "static:1,2,0.5" and md["params"]["scan_topic"] == "right_scan"
    r = runner.invoke(app, ["ingest", str(DEMO_BAG), "-o", str(tmp_path / "d.parquet")])
    assert r.exit_code == 0 and "opal: warning:" in r.output and "static:0,0,0" in r.output
    r = runner.invoke(app, ["ingest", str(FREIBURG_CARMEN), "-o", str(tmp_path / "c.parquet"),
                            "--pose-tolerance", "0.05"])
    assert r.exit_code == 0 and "4791 scans" in r.output and "(carmen, FLASER, pose corrected)" in r.output


def test_cli_errors_are_one_line(tmp_path: Path):
    for args, msg in [
        (["--pose", "tf:odom"], "no tf path from frame 'odom'"),
        (["--pose", "static:1,2"], "expected static:x,y,theta"),
        (["--scan-topic", "/nope"], "no LaserScan topic /nope"),
        (["--pose-tolerance", "-1"], "--pose-tolerance -1.0 is below its minimum"),
    ]:
        r = runner.invoke(app, ["ingest", str(FREIBURG_ROS2), "-o", str(tmp_path / "o.parquet"), *args])
        assert r.exit_code == 2, (args, r.output)
        assert r.output.strip().count("\n") == 0 and "opal: error:" in r.output and msg in r.output, r.output
    assert not (tmp_path / "o.parquet").exists()


def test_every_reader_error_is_an_opal_error(tmp_path: Path):
    """A folder copy of a rosbag2 bag whose metadata lists a missing file; a random binary file."""
    d = tmp_path / "bag"
    d.mkdir()
    shutil.copy(DEMO_ROS2 / "metadata.yaml", d / "metadata.yaml")
    with pytest.raises(InputError,
                       match=r"metadata.yaml lists demo_stationary_simple_environment.mcap, which is missing"):
        ingest(d, tmp_path / "o.parquet")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(OpalError, match="not a log opal reads"):
        ingest(junk, tmp_path / "o.parquet")


def test_default_pose_takes_the_robots_when_tf_does_not_reach_the_laser(tmp_path: Path, ts2):
    """map → base_link but no base_link → laser (a bag recorded without /tf_static): the laser was taken
    as fixed at the origin, so a moving robot's scans all lay there (and learn-actions learned from a
    robot that never moved). It is now taken at base_link's pose, said in a note; with no robot frame
    either, it is still fixed at the origin."""
    msgs, lone = [], []
    for k in range(5):
        t = T0 + k * S
        msgs.append(("/tf", t, tf_msg(ts2, [(t, "map", "base_link", float(k), 0.0, 0.0)])))
        msgs.append(("/scan", t, scan_msg(ts2, t, [1.0, 2.0], frame="front_laser")))
        lone.append(("/tf", t, tf_msg(ts2, [(t, "map", "arm", float(k), 0.0, 0.0)])))
        lone.append(("/scan", t, scan_msg(ts2, t, [1.0, 2.0], frame="front_laser")))
    log = write_ros2(tmp_path / "nolink.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.pose_source == "tf:map" and rep.scans == 5
    assert np.allclose(_poses(read_scans(tmp_path / "o.parquet"))[:, 0], np.arange(5))
    assert any("no tf path from 'base_link' to the laser frame 'front_laser': the laser is taken at 'base_link''s "
               "pose (frames there: base_link, map)" in w for w in rep.warnings("x"))
    rep = ingest(write_ros2(tmp_path / "lone.mcap", ts2, lone), tmp_path / "l.parquet")
    assert rep.pose_source == "static:0,0,0"
    assert any("the tf tree has no path to the laser frame 'front_laser' (frames there: arm, map)" in w
               for w in rep.warnings("x"))
    with pytest.raises(InputError, match=r"no tf path from frame 'map' to the laser frame 'front_laser'; "
                                         r"frames there: base_link, map"):
        ingest(log, tmp_path / "p.parquet", IngestParams(pose="tf:map"))
    # a pose topic without a tf path to the laser: the laser is taken at the pose's frame (warned)
    msgs += [("/odom", T0 + k * S, odom_msg(ts2, T0 + k * S, "odom", "base_link", 0.0, float(k), 0.0))
             for k in range(5)]
    log = write_ros2(tmp_path / "odom.mcap", ts2, sorted(msgs, key=lambda m: m[1]))
    rep = ingest(log, tmp_path / "q.parquet", IngestParams(pose="/odom"))
    assert np.allclose(_poses(read_scans(tmp_path / "q.parquet"))[:, 1], np.arange(5))
    assert any("no tf path from 'base_link' (the pose of /odom) to the laser frame 'front_laser'" in w
               for w in rep.warnings("x"))


def test_rosbag2_folder_with_split_files(tmp_path: Path, ts2):
    bag = tmp_path / "bag"
    bag.mkdir()
    for i in range(2):
        write_ros2(bag / f"bag_{i}.mcap", ts2,
                   [("/scan", T0 + (10 * i + k) * S, scan_msg(ts2, T0 + (10 * i + k) * S, [1.0 + i, 2.0]))
                    for k in range(10)])
    (bag / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
        "  relative_file_paths:\n  - bag_0.mcap\n  - bag_1.mcap\n  version: 9\n")
    rep = ingest(bag, tmp_path / "o.parquet", IngestParams(pose="static:0,0,0"))
    t = read_scans(tmp_path / "o.parquet")
    assert rep.scans == 20 and _ranges(t)[:, 0].tolist() == [1.0] * 10 + [2.0] * 10
    assert rep.messages_read == 20  # added up over the files
    # no relative_file_paths: the files in the order of their split index (bag_9 before bag_10, not by name);
    # compression_mode NONE is no compression
    (bag / "bag_0.mcap").rename(bag / "bag_9.mcap")
    (bag / "bag_1.mcap").rename(bag / "bag_10.mcap")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
                                       "  compression_mode: NONE\n  compression_format: ''\n")
    ingest(bag, tmp_path / "n.parquet", IngestParams(pose="static:0,0,0"))
    assert read_scans(tmp_path / "n.parquet").equals(t)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n")
    with pytest.raises(InputError, match=r"bag: a folder but not a rosbag2 bag \(.*no .mcap or .db3 file"):
        ingest(bag, tmp_path / "p.parquet")      # SQLite storage named, but only MCAP files there
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: hdf5\n")
    with pytest.raises(InputError, match=r"rosbag2 storage 'hdf5' is not supported, only mcap and sqlite3"):
        ingest(bag, tmp_path / "p.parquet")


def test_tf_messages_with_several_transforms_give_the_same_poses(tmp_path: Path, ts2):
    """/tf messages of one transform are decoded column-wise, others one by one: the same poses."""
    one, two = [], []
    for k in range(30):
        t = T0 + k * S
        a = (t, "map", "odom", 0.5 * k, 0.0, 0.1 * k)
        b = (t, "odom", "base_link", 0.0, 0.2 * k, -0.05 * k)
        one += [("/tf", t, tf_msg(ts2, [a])), ("/tf", t, tf_msg(ts2, [b]))]
        two += [("/tf", t, tf_msg(ts2, [a, b]))]
        if 0 < k < 29:
            scan = ("/scan", t + S // 3, scan_msg(ts2, t + S // 3, [1.0, 2.0], frame="base_link"))
            one.append(scan)
            two.append(scan)
    poses = []
    for name, msgs in (("one", one), ("two", two)):
        log = write_ros2(tmp_path / f"{name}.mcap", ts2, msgs)
        rep = ingest(log, tmp_path / f"{name}.parquet", IngestParams(batch_scans=8))
        assert rep.scans == 28 and rep.pose_source == "tf:map"
        poses.append(_poses(read_scans(tmp_path / f"{name}.parquet")))
    assert np.allclose(poses[0], poses[1], atol=1e-12)
    tt = 0.1 * np.arange(1, 29) + 1 / 30  # seconds after T0
    ox, oth = 5 * tt, tt
    bx, by, bth = 0 * tt, 2 * tt, -0.5 * tt
    expect = np.column_stack([ox + np.cos(oth) * bx - np.sin(oth) * by, np.sin(oth) * bx + np.cos(oth) * by,
                              oth + bth])
    assert np.allclose(poses[0], expect, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# ROS 1 bytes built by hand (the layout of http://wiki.ros.org/Bags/Format/2.0)


def _fields(fields: dict[str, bytes]) -> bytes:
    """A record header (or a connection's data): uint32 length, then name=value, for each field."""
    return b"".join(struct.pack("<I", len(k) + 1 + len(v)) + k.encode() + b"=" + v for k, v in fields.items())


def _record(fields: dict[str, bytes], data: bytes) -> bytes:
    head = _fields(fields)
    return struct.pack("<I", len(head)) + head + struct.pack("<I", len(data)) + data


def _ros1_scan(sec: int, nsec: int, ranges, intensities=()) -> bytes:
    """A ROS 1 sensor_msgs/LaserScan: seq, stamp, frame_id "laser", 7 float32, ranges, intensities."""
    return (struct.pack("<4I", 7, sec, nsec, 5) + b"laser" + struct.pack("<7f", -1.0, 1.0, 0.5, 0.0, 0.1, 0.1, 10.0)
            + struct.pack(f"<I{len(ranges)}f", len(ranges), *ranges)
            + struct.pack(f"<I{len(intensities)}f", len(intensities), *intensities))


def test_ros1_laserscan_decoded_by_hand():
    b = _ros1_scan(1_700_000_000, 250_000_000, [1.0, 2.0, 3.0, 4.0, 5.0], [9.0] * 5)
    t, frame, a0, inc, rmin, rmax, r = laserscan_ros1(b)
    assert (t, frame, a0, inc, rmax) == (1_700_000_000_250_000_000, b"laser", -1.0, 0.5, 10.0)
    assert rmin == pytest.approx(0.1) and r.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    with pytest.raises(ValueError, match="bad header stamp"):   # nanoseconds must stay below 1e9
        laserscan_ros1(_ros1_scan(1, 1_000_000_000, [1.0]))
    with pytest.raises(ValueError, match=r"the ranges \(5\) and intensities \(5\) run past"):
        laserscan_ros1(b[:-4])                                  # the last intensity missing


def _hand_bag(k: int = 3) -> bytes:
    """A bag of one chunk (no compression, no index) holding a /scan connection and ``k`` scans whose
    header stamps are 0: each is timed by its record's time, (1_700_000_000 + i) s + 0.25 s."""
    conn = _record({"op": b"\x07", "conn": struct.pack("<I", 0), "topic": b"/scan"},
                   _fields({"topic": b"/scan", "type": b"sensor_msgs/LaserScan", "md5sum": b"0" * 32,
                            "message_definition": b""}))
    msgs = b"".join(_record({"op": b"\x02", "conn": struct.pack("<I", 0),
                             "time": struct.pack("<II", 1_700_000_000 + i, 250_000_000)},
                            _ros1_scan(0, 0, [1.0 + i, 2.0, 3.0, 4.0, 5.0])) for i in range(k))
    inner = conn + msgs
    return b"#ROSBAG V2.0\n" + _record({"op": b"\x05", "compression": b"none",
                                        "size": struct.pack("<I", len(inner))}, inner)


def test_a_bag_without_index_built_byte_by_byte(tmp_path: Path):
    bag = tmp_path / "hand.bag"
    bag.write_bytes(_hand_bag())
    rep = ingest(bag, tmp_path / "a.parquet")
    t = read_scans(tmp_path / "a.parquet")
    assert rep.format == "ros1" and rep.truncated and "no readable index" in rep.problem
    assert t["time_ns"].to_pylist() == [(1_700_000_000 + i) * 10**9 + 250_000_000 for i in range(3)]
    assert _ranges(t)[:, 0].tolist() == [1.0, 2.0, 3.0]
    # cut 2 bytes short: the chunk (at byte 13, after the 13-byte first line) runs past the end; its
    # complete records are read, and the report names the chunk, not the record cut inside it
    bag.write_bytes(_hand_bag()[:-2])
    rep = ingest(bag, tmp_path / "b.parquet")
    assert rep.scans == 2 and rep.problem.endswith("; record at byte 13 of the file runs past its end")


def test_a_bz2_chunk_cut_off_says_so():
    data = bz2.compress(b"x" * 1000)
    assert _decompress("bz2", data) == (b"x" * 1000, "")
    out, problem = _decompress("bz2", data[:-8])
    assert problem == "its bz2 data is cut off" and (b"x" * 1000).startswith(out)


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_pose_topic_child_frame_and_a_nan_pose(tmp_path: Path, ts2, fmt: str):
    """/odom (odom → base_footprint, its child_frame_id) with /tf_static base_footprint → laser: the
    laser's pose is the odometry's plus 0.3 m; a NaN odometry message is skipped, not interpolated."""
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_footprint", "laser", 0.3, 0.0, 0.0)]))]
    for k in range(11):
        t = T0 + k * S
        msgs.append(("/odom", t, odom_msg(ts2, t, "odom", "base_footprint", math.nan if k == 5 else 0.1 * k, 0.0, 0.0)))
        if k < 10:
            msgs.append(("/scan", t + S // 2, scan_msg(ts2, t + S // 2, [1.0, 2.0])))
    log = (write_ros2(tmp_path / "o.mcap", ts2, msgs) if fmt == "ros2"
           else write_ros1(tmp_path / "o.bag", msgs))
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(pose="/odom"))
    p = _poses(read_scans(tmp_path / "o.parquet"))
    assert rep.scans == 10 and not any("no tf path" in w for w in rep.warnings("x"))
    assert p[:, 0] == pytest.approx(0.1 * np.arange(10) + 0.05 + 0.3) and np.allclose(p[:, 1:], 0)


def _cdr2(b: bytes) -> bytes:
    """The same bytes under plain CDR2's encapsulation (00 06 big-endian, 00 07 little-endian)."""
    return b[:1] + bytes([b[1] + 6]) + b[2:]


def test_cdr2_encapsulations_and_bad_strings(ts2):
    r = np.array([1.0, 2.5, 3.0], dtype=np.float32)
    for le in (True, False):   # a LaserScan has no 8-byte field: its CDR2 bytes are its CDR bytes
        b = _cdr2(bytes(ts2.serialize_cdr(scan_msg(ts2, T0 + 7, r, frame="laser"), "sensor_msgs/msg/LaserScan",
                                          little_endian=le)))
        t, fr, *_, ranges = laserscan_cdr(b)
        assert (t, fr) == (T0 + 7, b"laser") and ranges.tolist() == r.tolist()
    # an Odometry in little-endian plain CDR2 (00 07), built by hand: doubles aligned to 4, not 8
    b = (b"\x00\x07\x00\x00" + struct.pack("<iII", 5, 250, 5) + b"odom\x00" + bytes(3)    # offsets 0-19
         + struct.pack("<I", 10) + b"base_link\x00" + bytes(2)                               # 20-35
         + struct.pack("<7d", 1.5, -2.0, 0.0, 0.0, 0.0, math.sin(0.2), math.cos(0.2)))      # 36: the pose
    t, frame, child, (x, y, yaw) = pose_msg_cdr(b, "nav_msgs/msg/Odometry")
    assert (t, frame, child, x, y) == (5_000_000_250, "odom", "base_link", 1.5, -2.0)
    assert yaw == pytest.approx(0.4)
    # a string of length 0 has not even its NUL: no CDR writer makes one
    good = struct.pack("<iII", 5, 250, 1) + b"\x00" + bytes(3) + struct.pack("<7fI", 0, 1, 0.5, 0, 0, 0, 9, 0)
    bad = struct.pack("<iII", 5, 250, 0) + struct.pack("<7fI", 0, 1, 0.5, 0, 0, 0, 9, 0)
    assert laserscan_cdr(b"\x00\x01\x00\x00" + good + struct.pack("<I", 0))[1] == b""
    with pytest.raises(ValueError, match="bad header"):
        laserscan_cdr(b"\x00\x01\x00\x00" + bad + struct.pack("<I", 0))


def test_batched_tf_refuses_a_stamp_of_1e9_nanoseconds(ts2):
    T = ts2.types

    def one(nsec: int) -> bytes:
        m = tf_msg(ts2, [(T0, "map", "base_link", 1.0, 2.0, 0.3)])
        m.transforms[0].header.stamp = T["builtin_interfaces/msg/Time"](sec=7, nanosec=nsec)
        return bytes(ts2.serialize_cdr(m, "tf2_msgs/msg/TFMessage"))

    (parent, child, t, p), = tfmessages_batch([one(999_999_999)] * 2)
    assert (parent, child, t.tolist()) == ("map", "base_link", [7_999_999_999] * 2)
    with pytest.raises(ValueError, match="nanoseconds >= 1e9"):
        tfmessages_batch([one(999_999_999), one(1_000_000_000)])


def _tilted(ts2, yaw: float, roll: float):
    """Rz(yaw) · Rx(roll): a laser tilted about its x axis keeps its heading ``yaw``."""
    a, b = yaw / 2, roll / 2
    return ts2.types["geometry_msgs/msg/Quaternion"](x=math.cos(a) * math.sin(b), y=math.sin(a) * math.sin(b),
                                                   z=math.sin(a) * math.cos(b), w=math.cos(a) * math.cos(b))


def test_a_tilted_transform_keeps_its_heading(tmp_path: Path, ts2):
    """The heading of a quaternion that also rolls: each /tf alone (decoded column-wise) and two in one
    message (decoded one by one) give the yaw, not a mix of the roll in."""
    msgs = []
    for k in range(10):
        t = T0 + k * S
        m = tf_msg(ts2, [(t, "map", "laser", 0.0, 0.0, 0.0)])
        m.transforms[0].transform.rotation = _tilted(ts2, 0.1 * k, 0.4)
        msgs += [("/tf", t, m), ("/scan", t, scan_msg(ts2, t, [1.0, 2.0]))]
    log = write_ros2(tmp_path / "tilt.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(batch_scans=4))
    assert rep.scans == 10 and np.allclose(_poses(read_scans(tmp_path / "o.parquet"))[:, 2], 0.1 * np.arange(10))
    m = tf_msg(ts2, [(T0, "map", "a", 0, 0, 0), (T0, "map", "b", 0, 0, 0)])
    m.transforms[0].transform.rotation = _tilted(ts2, 1.2, 0.4)
    m.transforms[1].transform.rotation = _tilted(ts2, -2.5, -0.7)
    got = tfmessage_cdr(bytes(ts2.serialize_cdr(m, "tf2_msgs/msg/TFMessage")))
    assert [g[5] for g in got] == [pytest.approx(1.2), pytest.approx(-2.5)]


# ---------------------------------------------------------------------------------------------
# more CARMEN, tf and detection cases written here


def test_carmen_odometry_fields_and_stamps(tmp_path: Path):
    # --pose odom reads odom_x odom_y odom_theta, not the corrected x y theta before them
    line = _flaser(4, "1.0").replace(" 0 0 0 1.0 host", " -3 4 0.25 1.0 host")
    log = tmp_path / "odom.log"
    log.write_text("PARAM robot_frontlaser_offset 0.1 host 0\n" + line + "\n")
    ingest(log, tmp_path / "o.parquet", IngestParams(pose="odom"))
    assert _poses(read_scans(tmp_path / "o.parquet"))[0] == pytest.approx(
        [-3 + 0.1 * math.cos(0.25), 4 + 0.1 * math.sin(0.25), 0.25])
    # decimal seconds exact, and an exponent's rounded to the nearest ns (1.001 * 1e9 = 1000999999.9999999)
    assert stamp_ns(b"1071078718.462310") == 1_071_078_718_462_310_000 and stamp_ns(b"5") == 5_000_000_000
    assert stamp_ns(b"1.001e0") == 1_001_000_000


def test_carmen_range_limits_hold_from_the_first_scan(tmp_path: Path):
    # PARAM robot_front_laser_max after the first scan does not change the limit (80 m by default):
    # the second scan's 50 m readings are returns like the first's
    log = tmp_path / "late.log"
    log.write_text("\n".join([_flaser(3, "1.0", r=50), "PARAM robot_front_laser_max 40 host 0",
                              _flaser(3, "1.1", r=50)]) + "\n")
    ingest(log, tmp_path / "o.parquet")
    assert _ranges(read_scans(tmp_path / "o.parquet")).tolist() == [[50.0] * 3] * 2
    # nor does a later ROBOTLASER1 line's max_range (8 m, then 4 m): its 5 m reading stays a return
    rl = "ROBOTLASER1 0 -1.5 3.0 0.75 %s 0.01 0 5 1 2 3 5 4 0 4.0 5.0 1.0 3.9 5.0 1.0 0 0 0 0 0 %s host %s"
    log = tmp_path / "rl.log"
    log.write_text("\n".join([rl % ("8.0", "1.0", "1.0"), rl % ("4.0", "1.1", "1.1"),
                              (rl % ("8.0", "1.2", "1.2")).replace(" 0 0 0 0 0 ", " 0 0 0 0 0 0 ")]) + "\n")
    rep = ingest(log, tmp_path / "r.parquet")
    assert rep.scans == 2 and _ranges(read_scans(tmp_path / "r.parquet"))[:, 3].tolist() == [5.0, 5.0]
    assert rep.skipped_lines == 1   # the third line: one field too many
    assert any("line 3 skipped: ROBOTLASER1 with 5 readings and 0 remissions needs 29 fields, has 30" in w
               for w in rep.warnings("x"))


def test_carmen_last_line_cut_off(tmp_path: Path):
    log = tmp_path / "cut.log"
    log.write_text(_flaser(4, "1.0") + "\n" + _flaser(4, "1.1") + "\n" + _flaser(4, "1.2")[:20])
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.scans == 2 and rep.truncated and rep.problem == "line 3 is cut off" and rep.skipped_lines == 0
    assert rep.messages_read == 2                         # the cut line is not a message read


def test_carmen_last_line_without_its_end_is_said(tmp_path: Path):
    """A plain log cut inside a line of a type not read (ODOM) read on silently; a last line without
    its line end is now noted, the scans kept. A log that ends its last line is not."""
    whole = _flaser(4, "1.0") + "\n" + _flaser(4, "1.1") + "\nODOM 1.0 2.0 0.5 0 0 0 1.2 host 1.2\n"
    log = tmp_path / "odom_cut.log"
    log.write_text(whole[:-12])
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.scans == 2 and not rep.truncated
    assert any("line 3, the last, has no line end: the log may have been cut off there" in w
               for w in rep.warnings(str(log)))
    log.write_text(whole)
    rep = ingest(log, tmp_path / "p.parquet")
    assert rep.scans == 2 and not any("line end" in w for w in rep.warnings(str(log)))


def test_tf_inverse_and_self_edges():
    a = np.array([[1.0, 2.0, 0.5], [-3.0, 0.5, -2.0]])
    assert np.allclose(compose_poses(a, invert_poses(a)), 0, atol=1e-12)
    assert np.allclose(compose_poses(invert_poses(a), a), 0, atol=1e-12)
    tree = TfTree()
    tree.add(0, "base_link", "base_link", (1.0, 0.0, 0.0), static=True)   # a frame is not its own parent
    tree.add(0, "map", "base_link", (2.0, 0.0, 0.0), static=True)
    assert tree.parent == {"base_link": "map"} and tree.conflicts == 0


def test_a_second_parent_in_many_transform_messages_is_ignored(tmp_path: Path, ts2):
    """Messages of two transforms each (decoded one by one, the known edges straight to their tracks):
    a later odom → base_link for the child of map → base_link is ignored and counted, not taken."""
    msgs = []
    for k in range(10):
        t = T0 + k * S
        parent = "odom" if k == 6 else "map"
        msgs += [("/tf", t, tf_msg(ts2, [(t, parent, "base_link", 99.0 if k == 6 else 0.1 * k, 0.0, 0.0),
                                         (t, "base_link", "laser", 0.3, 0.0, 0.0)])),
                 ("/scan", t, scan_msg(ts2, t, [1.0, 2.0]))]
    log = write_ros2(tmp_path / "two.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(batch_scans=4))
    p = _poses(read_scans(tmp_path / "o.parquet"))
    assert rep.scans == 10 and rep.pose_source == "tf:map"
    assert p[:, 0] == pytest.approx(0.1 * np.arange(10) + 0.3)
    assert any("1 transforms ignored: they gave a frame a second parent" in w for w in rep.warnings("x"))


def test_only_tf_static_gives_the_mount(tmp_path: Path, ts2):
    """A log with /tf_static and no /tf (a robot standing still): the default pose is the static tree's."""
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_link", "laser", 0.2, -0.1, 0.5)]))]
    msgs += [("/scan", T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0, 2.0])) for k in range(5)]
    log = write_ros2(tmp_path / "static.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.pose_source == "tf:base_link" and np.allclose(_poses(read_scans(tmp_path / "o.parquet")),
                                                           [0.2, -0.1, 0.5])


def test_small_changes_of_the_beam_angles_are_errors(tmp_path: Path, ts2):
    for kw in ({"a0": -math.pi / 2 + 1e-4}, {"inc": math.pi / 180 + 1e-6}):
        msgs = [("/scan", T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0] * 5, **(kw if k == 2 else {})))
                for k in range(3)]
        log = write_ros2(tmp_path / "a.mcap", ts2, msgs)
        with pytest.raises(InputError, match=r"a.mcap: /scan changes its beam angles at scan 3"):
            ingest(log, tmp_path / "o.parquet")


def test_binary_file_starting_with_a_carmen_word(tmp_path: Path):
    f = tmp_path / "x.dat"
    f.write_bytes(b"ODOM 1 2 3\n" + bytes(range(256)))
    with pytest.raises(InputError, match="x.dat: not a log opal reads"):
        detect_format(f)


def test_a_tf_sample_repeated_at_its_stamp_counts_as_the_later(tmp_path: Path, ts2):
    """Two /tf samples of one edge at the same stamp (x = 1, then 5): decoded column-wise, as one by one,
    both are kept and a scan between that stamp and the next (x = 6) interpolates from the later: 5.5."""
    samples = [(0, 0.0), (S, 1.0), (S, 5.0), (2 * S, 6.0)]
    msgs = [("/tf", T0 + t, tf_msg(ts2, [(T0 + t, "map", "laser", x, 0.0, 0.0)])) for t, x in samples]
    msgs.append(("/scan", T0 + 3 * S // 2, scan_msg(ts2, T0 + 3 * S // 2, [1.0, 2.0])))
    log = write_ros2(tmp_path / "dup.mcap", ts2, msgs)
    ingest(log, tmp_path / "o.parquet", IngestParams(batch_scans=8))
    assert _poses(read_scans(tmp_path / "o.parquet"))[0] == pytest.approx([5.5, 0.0, 0.0])


def test_a_tf_static_edge_after_tf_named_the_parent_is_a_conflict(tmp_path: Path, ts2):
    """/tf names odom the parent of base_link at T0; half a second later /tf_static names map. The first
    parent seen in log order holds, though the /tf messages wait to be decoded in a batch: the static
    edge is the conflict, and the poses follow odom → base_link (x = 5 + 0.1 k), not map → base_link (100)."""
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_link", "laser", 0.0, 0.0, 0.0)]))]
    msgs += [("/tf", T0 + k * S, tf_msg(ts2, [(T0 + k * S, "map", "odom", 5.0, 0.0, 0.0),
                                              (T0 + k * S, "odom", "base_link", 0.1 * k, 0.0, 0.0)]))
             for k in range(4)]
    msgs.append(("/tf_static", T0 + S // 2, tf_msg(ts2, [(T0 + S // 2, "map", "base_link", 100.0, 0.0, 0.0)])))
    msgs += [("/scan", T0 + k * S, scan_msg(ts2, T0 + k * S, [1.0, 2.0, 3.0])) for k in (1, 2, 3)]
    log = write_ros2(tmp_path / "order.mcap", ts2, sorted(msgs, key=lambda m: m[1]))
    rep = ingest(log, tmp_path / "o.parquet")
    assert _poses(read_scans(tmp_path / "o.parquet"))[:, 0] == pytest.approx([5.1, 5.2, 5.3], abs=1e-12)
    assert any("transforms ignored" in n for n in rep.notes)


def test_the_commands_clock_offset_is_the_median_over_the_scans(tmp_path: Path, ts2):
    """Five scans logged 3 s after their stamps, one 100 s after (a stamp from another clock): the
    offset is the median, 3 s (the mean would be 19.2 s), so a Twist logged at T0 + 10 s is on the
    scans' clock at T0 + 7 s."""
    from stages.readers.commands import read_ros_commands

    T = ts2.types
    vec = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=vec(x=0.2, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.4))
    msgs = [("/scan", T0 + k * 10 * S, scan_msg(ts2, T0 + k * 10 * S - (1000 if k == 2 else 30) * S, [1.0, 2.0]))
            for k in range(6)]
    msgs.append(("/cmd_vel", T0 + 100 * S, twist))
    rc = read_ros_commands(write_ros2(tmp_path / "clock.mcap", ts2, sorted(msgs, key=lambda m: m[1])))
    assert rc.clock_offset_ns == 30 * S
    assert rc.time_ns.tolist() == [T0 + 70 * S] and rc.v.tolist() == [0.2] and rc.omega.tolist() == [0.4]


def test_a_pose_topic_is_one_edge(tmp_path: Path, ts2):
    """/odom's first message names odom → base_link; messages on it naming another pair (here
    base_link → laser at x = 50, which as a pose topic's edge would take over the static mount) are
    not that edge and are ignored: the laser follows x = 0.1 k."""
    msgs = [("/tf_static", T0, tf_msg(ts2, [(T0, "base_link", "laser", 0.0, 0.0, 0.0)]))]
    for k in range(6):
        t = T0 + k * S
        msgs.append(("/odom", t, odom_msg(ts2, t, "odom", "base_link", 0.1 * k, 0.0, 0.0)))
        msgs.append(("/odom", t + 1, odom_msg(ts2, t + 1, "base_link", "laser", 50.0, 0.0, 0.0)))
        if k < 5:
            msgs.append(("/scan", t + S // 2, scan_msg(ts2, t + S // 2, [1.0, 2.0])))
    log = write_ros2(tmp_path / "pair.mcap", ts2, msgs)
    rep = ingest(log, tmp_path / "o.parquet", IngestParams(pose="/odom"))
    assert rep.scans == 5
    assert _poses(read_scans(tmp_path / "o.parquet"))[:, 0] == pytest.approx(0.1 * np.arange(5) + 0.05)


def test_a_damaged_bag_index_is_said_without_the_python_tuple(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """rosbags words a damaged index as "Bag index looks damaged: ('Header could not be read from
    file.',)"; the warning gives the text, not the tuple."""
    from rosbags.rosbag1 import Reader, ReaderError

    from stages.readers.ros1 import bag_index

    def damaged(self):
        raise ReaderError(f"Bag index looks damaged: {('Header could not be read from file.',)}")

    monkeypatch.setattr(Reader, "open", damaged)
    bag = tmp_path / "hand.bag"
    bag.write_bytes(_hand_bag())
    with bag_index(bag) as (reader, why):
        assert reader is None and why == "Bag index looks damaged: Header could not be read from file."


def test_ingest_refuses_to_write_into_a_rosbag2_folder_it_reads(tmp_path: Path):
    """`opal ingest BAG --out BAG/scans.parquet` wrote the table into the log (R19), changing it."""
    from stages.errors import OutputError
    from stages.ingest import ingest

    bag = tmp_path / "bag"
    shutil.copytree(DEMO_ROS2, bag)
    before = sorted(p.name for p in bag.iterdir())
    with pytest.raises(OutputError, match=r"scans.parquet: inside the log .*bag itself; write the scan table "
                                          r"elsewhere"):
        ingest(bag, bag / "scans.parquet", force=True)
    assert sorted(p.name for p in bag.iterdir()) == before


def test_a_damaged_rosbag2_metadata_file_is_said(tmp_path: Path):
    """A metadata.yaml that is no rosbag2 metadata was passed over in silence (R19): the storage files
    are read without it, and ingest says so."""
    import warnings

    from stages.ingest import ingest

    bag = tmp_path / "bag"
    shutil.copytree(DEMO_ROS2, bag)
    (bag / "metadata.yaml").write_text("{{ not: yaml: [\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rep = ingest(bag, tmp_path / "s.parquet")
    assert rep.scans == 1265
    said = [str(w.message) for w in caught if "metadata.yaml" in str(w.message)]
    assert said == [f"{bag}: {bag / 'metadata.yaml'}: not a rosbag2 metadata file (no rosbag2_bagfile_information); "
                    "the folder's storage files are read without it"], said
