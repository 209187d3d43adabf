"""`opal learn-actions` on ROS logs: velocity commands (geometry_msgs Twist / TwistStamped) read from a
ROS 2 MCAP or a ROS 1 bag, put on the scans' clock, cut into trials at pauses; the percepts equal those
of the simulated log the ROS log was rewritten from (tests/stages/ros_babbling.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.errors import InputError
from stages.filters import (FilterParams, check_ros_babbling_log, extract_percepts, percepts_metadata, read_percepts,
                            sim_log_inputs)
from stages.readers.commands import pick_command_topic, read_ros_commands, static_mount, twist_cdr, twist_ros1
from tests.stages.ros_babbling import EPOCH_NS, convert, write_rosbag2_sqlite
from tests.stages.test_learn_actions_cli import _log, _scenario

runner = CliRunner()
S = 10**9


@pytest.fixture(scope="module")
def one_trial(tmp_path_factory) -> tuple[Path, Path]:
    """A simulated log of one 40 s trial and its folder."""
    tmp = tmp_path_factory.mktemp("ros_babble")
    sc = _scenario(tmp, "one", trials=1, trial_duration=40.0)
    return _log(tmp, sc, 1, 56.0), tmp


def _percepts(log: Path, tmp: Path, name: str, **kw) -> pa.Table:
    fp = FilterParams(location_from="snapshot_centre", **kw)
    return read_percepts(extract_percepts(log, tmp / f"{name}.parquet", fp, work=tmp / f"work_{name}", force=True))


@pytest.fixture(scope="module")
def sim_percepts(one_trial) -> pa.Table:
    log, tmp = one_trial
    return _percepts(log, tmp, "sim")


def _same_percepts(ros: pa.Table, sim: pa.Table) -> None:
    assert ros.num_rows == sim.num_rows > 30
    assert np.array_equal(ros["time_ns"].to_numpy() - EPOCH_NS, sim["time_ns"].to_numpy())
    for col in ("scan_index", "segment", "v", "omega", "valid", "tracker_id", "distance", "robot_theta"):
        assert np.array_equal(ros[col].to_numpy(zero_copy_only=False), sim[col].to_numpy(zero_copy_only=False),
                              equal_nan=col not in ("scan_index", "segment", "valid", "tracker_id")), col
    # the ROS log's beam angles are float32
    for col in ("angle", "object_theta"):
        np.testing.assert_allclose(ros[col].to_numpy(zero_copy_only=False), sim[col].to_numpy(zero_copy_only=False),
                                   atol=1e-5, err_msg=col)
    for col in ("location", "robot_location", "robot_heading"):
        a, b = (np.array(t[col].to_pylist(), dtype=float) for t in (ros, sim))
        np.testing.assert_allclose(a, b, atol=1e-6, err_msg=col)
    assert int(np.sum(ros["valid"].to_numpy())) > 15


@pytest.mark.parametrize("fmt, suffix", [("ros2", "mcap"), ("ros1", "bag"), ("ros2", "db3"), ("ros2", "zstd")])
def test_ros_log_gives_the_percepts_of_the_simulated_log(one_trial, sim_percepts, fmt: str, suffix: str) -> None:
    """Unstamped Twist commands on a recorder clock 7 s ahead of the robot's: moved onto the scans' clock,
    each step gets the command the simulator applied; the mount comes from /tf_static. ``db3``: the ROS 2
    MCAP re-written by rosbags as a rosbag2 folder in SQLite storage; ``zstd``: the same with each message
    zstd-compressed."""
    log, tmp = one_trial
    trials, _, _ = sim_log_inputs(log)
    ros = convert(log, tmp / f"one_{suffix}.{suffix if suffix in ('mcap', 'bag') else 'mcap'}", fmt,
                  no_commands=[(0, int(trials.start_ns[0]))], skew_ns=7 * S)
    if suffix in ("db3", "zstd"):
        ros = write_rosbag2_sqlite(ros, tmp / f"one_{suffix}_bag", compression="message" if suffix == "zstd" else "")
        ros = ros.parent
    got = _percepts(ros, tmp, suffix)
    _same_percepts(got, sim_percepts)
    md = percepts_metadata(tmp / f"{suffix}.parquet")
    assert md["mount"] == [0.1, 0.0, 0.0] and md["robot_pose"].startswith("base pose")
    assert "/cmd_vel (geometry_msgs/msg/Twist" in md["commands_source"] and "log time − 7 s" in md["commands_source"]
    assert md["location_source"].startswith("snapshot centre")


def test_mount_published_on_tf(one_trial, sim_percepts) -> None:
    """base_link → laser on every /tf message, none on /tf_static (ROS 1's static_transform_publisher):
    the mount is still found, the percepts the same."""
    log, tmp = one_trial
    trials, _, _ = sim_log_inputs(log)
    for fmt, name in (("ros2", "tf_mount.mcap"), ("ros1", "tf_mount.bag")):
        ros = convert(log, tmp / name, fmt, no_commands=[(0, int(trials.start_ns[0]))], mount_on_tf=True)
        assert read_ros_commands(ros).mount == pytest.approx((0.1, 0.0, 0.0))
    _same_percepts(_percepts(ros, tmp, "tf_mount"), sim_percepts)


def test_a_mount_that_moves_on_tf_is_not_taken_for_a_fixed_joint(one_trial, recwarn) -> None:
    """base_link → laser on /tf sliding by 5 cm: not a fixed joint, so no mount (warned, naming the edge);
    sliding by 0.1 mm (below FIXED_TOLERANCE): the mount, from the first message, and no warning."""
    log, tmp = one_trial
    trials, _, _ = sim_log_inputs(log)
    ros = convert(log, tmp / "sway.mcap", "ros2", no_commands=[(0, int(trials.start_ns[0]))], mount_on_tf=True,
                  mount_sway=0.05)
    with pytest.warns(UserWarning, match=r"sway.mcap: the base→laser mount is not fixed on /tf "
                                         r"\(base_link→laser moved 0.05 over"):
        assert read_ros_commands(ros).mount is None
    # the command prints it as its one-line warning, not as Python's file, line and source
    r = runner.invoke(app, ["learn-actions", str(ros), "--out", str(tmp / "sway.json"), "--work", str(tmp / "w_sway")])
    lines = [ln for ln in r.output.splitlines() if "mount is not fixed" in ln]
    assert len(lines) == 1 and lines[0].startswith("opal: warning: ") and "UserWarning" not in r.output, r.output
    ros = convert(log, tmp / "still.mcap", "ros2", no_commands=[(0, int(trials.start_ns[0]))], mount_on_tf=True,
                  mount_sway=1e-4)
    recwarn.clear()
    assert read_ros_commands(ros).mount == pytest.approx((0.1, 0.0, 0.0), abs=1e-4)
    assert not [w for w in recwarn if "mount" in str(w.message)]


def test_twist_stamped_is_timed_by_its_stamp(one_trial, sim_percepts) -> None:
    log, tmp = one_trial
    trials, _, _ = sim_log_inputs(log)
    ros = convert(log, tmp / "stamped.mcap", "ros2", no_commands=[(0, int(trials.start_ns[0]))], skew_ns=-3 * S,
                  stamped=True)
    rc = read_ros_commands(ros)
    assert rc.msgtype == "geometry_msgs/msg/TwistStamped" and rc.clock_offset_ns == -3 * S
    _same_percepts(_percepts(ros, tmp, "stamped"), sim_percepts)
    # stamps on a clock 2.5 s ahead of the laser's: used as they are, but no longer without a word
    skewed = convert(log, tmp / "skewed.mcap", "ros2", no_commands=[(0, int(trials.start_ns[0]))],
                     stamped=True, cmd_stamp_skew_ns=2_500_000_000)
    with pytest.warns(UserWarning, match=r"skewed\.mcap: the stamps on /cmd_vel are \+2\.5 s off the scans' clock"):
        read_ros_commands(skewed)


def test_a_pause_in_the_commands_ends_a_trial_and_the_cli_learns(tmp_path: Path) -> None:
    """Two simulated trials, the first 6 s of the second without commands: two trials (segments) in the
    ROS log, whose object is found anywhere in each (no placement at the start to go by)."""
    sc = _scenario(tmp_path, "short", trials=2, trial_duration=24.0)
    log = _log(tmp_path, sc, 1, 64.0)
    trials, _, _ = sim_log_inputs(log)
    a, b = (int(t) for t in trials.start_ns)
    ros = convert(log, tmp_path / "short.mcap", "ros2", no_commands=[(0, a), (b, b + 6 * S)], skew_ns=3 * S)
    got = _percepts(ros, tmp_path, "ros")
    seg = got["segment"].to_numpy()
    assert sorted(set(seg)) == [1, 2]
    t = got["time_ns"].to_numpy() - EPOCH_NS
    assert t[seg == 1].min() == a and t[seg == 2].min() == b + 6 * S
    for k in (1, 2):
        assert np.mean(got["valid"].to_numpy()[seg == k]) > 0.5
    out = tmp_path / "actions.json"
    r = runner.invoke(app, ["learn-actions", str(ros), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "2 trials" in r.output and out.exists()
    assert "Action I" in r.output
    # the actions section judges adequacy against the simulator's physics: simulated logs only
    r = runner.invoke(app, ["evaluate", "actions", str(ros), "--out", str(tmp_path / "ev")])
    assert r.exit_code == 2 and f"{ros}: a ROS 2 log, not a simulated one" in r.output
    assert not (tmp_path / "ev").exists()
    one = _percepts(ros, tmp_path, "ros_gap7", trial_gap_s=7.0)    # the 6 s pause no longer ends a trial
    assert set(one["segment"].to_numpy()) == {1} and one.num_rows == got.num_rows + 6
    # a gap below the commands' period (12 Hz) made every command a trial: the learner then said only
    # that angle is never defined at two successive steps of one trial
    with pytest.raises(InputError, match=r"short\.mcap: --trial-gap 0\.05 s is shorter than most pauses between "
                                         r"the commands on /cmd_vel \(they come every 0\.0833 s\)"):
        _percepts(ros, tmp_path, "ros_gap005", trial_gap_s=0.05)


def test_command_topic_choice(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    tw, st = "geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"
    assert pick_command_topic(p, {"/scan": "sensor_msgs/msg/LaserScan", "/teleop": tw}) == "/teleop"
    assert pick_command_topic(p, {"/a": tw, "/cmd_vel": st}) == "/cmd_vel"
    assert pick_command_topic(p, {"/a": tw, "/b": tw}, "b") == "/b"
    with pytest.raises(InputError, match=r"x.mcap: several velocity-command topics \(/a, /b\): choose one with "
                                         r"--command-topic"):
        pick_command_topic(p, {"/a": tw, "/b": tw})
    with pytest.raises(InputError, match=r"x.mcap: command topic /scan is sensor_msgs/msg/LaserScan, not"):
        pick_command_topic(p, {"/scan": "sensor_msgs/msg/LaserScan", "/a": tw}, "/scan")
    with pytest.raises(InputError, match=r"x.mcap: no command topic /c; velocity-command topics there: /a"):
        pick_command_topic(p, {"/a": tw}, "/c")
    with pytest.raises(InputError, match=r"x.mcap: no velocity-command topic .*topics there: /scan "
                                         r"\(sensor_msgs/msg/LaserScan\)"):
        pick_command_topic(p, {"/scan": "sensor_msgs/msg/LaserScan"})


def test_twist_decoders_against_rosbags_serialisers() -> None:
    from rosbags.typesys import Stores, get_typestore

    ts2, ts1 = get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)
    for ts, ser, dec in ((ts2, "cdr", twist_cdr), (ts1, "ros1", twist_ros1)):
        T = ts.types
        V3 = T["geometry_msgs/msg/Vector3"]
        tw = T["geometry_msgs/msg/Twist"](linear=V3(x=0.2, y=9.0, z=9.0), angular=V3(x=9.0, y=9.0, z=-0.4))
        for frame in ("", "b", "base", "base_link"):       # every padding after the frame id
            hk = {"seq": 3} if ser == "ros1" else {}
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=345), frame_id=frame,
                                           **hk)
            st = T["geometry_msgs/msg/TwistStamped"](header=hdr, twist=tw)
            for le in ((True, False) if ser == "cdr" else (True,)):
                if ser == "cdr":
                    b_tw = ts.serialize_cdr(tw, tw.__msgtype__, little_endian=le)
                    b_st = ts.serialize_cdr(st, st.__msgtype__, little_endian=le)
                else:
                    b_tw, b_st = ts.serialize_ros1(tw, tw.__msgtype__), ts.serialize_ros1(st, st.__msgtype__)
                assert dec(bytes(b_tw), False) == (0, 0.2, -0.4)
                assert dec(bytes(b_st), True) == (12 * S + 345, 0.2, -0.4)


def test_static_mount_composes_the_chain_up_to_the_base() -> None:
    edges = {"laser": ("plate", 0.1, 0.0, math.pi / 2), "plate": ("base_link", 0.2, 0.05, -math.pi / 2)}
    x, y, th = static_mount(edges, "laser")
    # laser at (0.1, 0) in plate; plate turned −90° at (0.2, 0.05): (0.2 + 0, 0.05 − 0.1), heading 0
    assert (x, y, th) == pytest.approx((0.2, -0.05, 0.0))
    assert static_mount({"laser": ("odom", 0, 0, 0)}, "laser") is None
    assert static_mount({"laser": ("a", 0, 0, 0), "a": ("laser", 0, 0, 0)}, "laser") is None   # a loop
    assert static_mount({}, "base_link") == (0.0, 0.0, 0.0)


def test_a_ros_log_without_commands(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_typestore

    from tests.stages.ros_babbling import write_ros2

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="laser")
    scan = T["sensor_msgs/msg/LaserScan"](header=hdr, angle_min=-1.0, angle_max=1.0, angle_increment=1.0,
                                          time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=5.0,
                                          ranges=np.ones(3, np.float32), intensities=np.zeros(0, np.float32))
    p = write_ros2(tmp_path / "s.mcap", ts, [("/scan", S, scan)])
    # scans only: no velocity-command topic, said before any stage runs
    with pytest.raises(InputError, match=r"s.mcap: no velocity-command topic"):
        read_ros_commands(p)
    r = runner.invoke(app, ["learn-actions", str(p), "--out", str(tmp_path / "a.json")])
    assert r.exit_code == 2 and "no velocity-command topic" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "a.json").exists()
    # the topic declared, with no message: said before any stage runs too (it was said after ingest,
    # individuate and track, which left their artifacts in the work folder)
    q = write_ros2(tmp_path / "e.mcap", ts, [("/scan", S, scan)], empty={"/cmd_vel": "geometry_msgs/msg/Twist"})
    r = runner.invoke(app, ["learn-actions", str(q), "--out", str(tmp_path / "e.json"), "--work", str(tmp_path / "w")])
    assert r.exit_code == 2 and "e.mcap: no messages on the command topic /cmd_vel" in r.output, r.output
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "w").exists()
    # and so in a rosbag2 folder (from its metadata.yaml), SQLite or MCAP, and in a .db3 by itself
    for storage in ("sqlite3", "mcap"):
        folder = tmp_path / f"bag_{storage}"
        db = write_rosbag2_sqlite(q, folder, storage=storage)
        for log in (folder, db) if storage == "sqlite3" else (folder,):
            with pytest.raises(InputError, match=rf"{log.name}: no messages on the command topic /cmd_vel"):
                check_ros_babbling_log(log)
    # a topic with messages passes, as does a folder whose metadata.yaml is gone (the reader tells)
    twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.2, y=0.0, z=0.0),
                                         angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    ok = write_ros2(tmp_path / "ok.mcap", ts, [("/scan", S, scan), ("/cmd_vel", S, twist)])
    ok_db = write_rosbag2_sqlite(ok, tmp_path / "ok_bag")
    check_ros_babbling_log(ok_db.parent)
    check_ros_babbling_log(ok_db)
    (folder / "metadata.yaml").unlink()
    check_ros_babbling_log(folder)


# ---------------------------------------------------------------------------------------------
# the object's model learned by circling it (chapter 5), as a robot without our catalogue would


@pytest.fixture(scope="module")
def bin_models(tmp_path_factory) -> Path:
    """A folder `opal build-models` wrote from a log of the robot circling the recycle-bin once."""
    from simulator.scenario import simulate
    from stages.individuate import individuate
    from stages.ingest import ingest
    from stages.structural import build_models
    from stages.track import track

    tmp = tmp_path_factory.mktemp("circle_bin")
    text = (Path(__file__).resolve().parents[2] / "data" / "scenarios" / "circling_quick.toml").read_text()
    lines = ['objects = ["recycle-bin"]' if ln.startswith("objects =") else
             "observations = 1" if ln.startswith("observations =") else ln for ln in text.splitlines()]
    sc = tmp / "circling_bin.toml"
    sc.write_text("\n".join(lines).replace('name = "circling_quick"', 'name = "circling_bin"'))
    log = tmp / "bin.mcap"
    simulate(str(sc), 1, log)
    folder = tmp / "bin"
    folder.mkdir()
    ingest(log, folder / "scans.parquet")
    individuate(folder / "scans.parquet", folder)
    track(folder)
    build_models(folder)
    return folder


def test_built_shape_chooses_and_refuses(bin_models: Path, tmp_path: Path) -> None:
    from stages.filters import built_shape

    sh = built_shape(bin_models)
    assert sh.built and sh.name == f"shape model 0 of {bin_models / 'models.parquet'}"
    assert sh.sources()[0].startswith(sh.name + " (ch. 5, by `opal build-models`) localised")
    assert len(sh.model.scans) > 10 and sh.ref[2] == 0.0
    with pytest.raises(InputError, match=r"models.parquet: no model 7; models there: 0"):
        built_shape(bin_models, 7)
    with pytest.raises(InputError, match=rf"{tmp_path}: no models.parquet \(make one with `opal build-models`"):
        built_shape(tmp_path)
    r = runner.invoke(app, ["learn-actions", str(bin_models), "--out", str(tmp_path / "a.json"), "--object-model-id",
                            "0"])
    assert r.exit_code == 2 and "--object-model-id needs --object-model" in r.output


def test_ros_log_localised_against_the_model_learned_by_circling(one_trial, bin_models: Path) -> None:
    """The ROS log's object localised against the bin's model built from the circling log agrees with the
    simulated log's, localised against the catalogue bin's model (two models of one object)."""
    from stages.filters import built_shape

    log, tmp = one_trial
    trials, _, _ = sim_log_inputs(log)
    ros = convert(log, tmp / "one_m.mcap", "ros2", no_commands=[(0, int(trials.start_ns[0]))], skew_ns=S)
    got = read_percepts(extract_percepts(ros, tmp / "built.parquet", work=tmp / "work_built", force=True,
                                         shape=built_shape(bin_models)))
    ref = read_percepts(extract_percepts(log, tmp / "catalogue.parquet", work=tmp / "work_cat", force=True))
    assert percepts_metadata(tmp / "built.parquet")["location_source"].startswith("shape model 0 of")
    a, b = (np.array(t["location"].to_pylist(), dtype=float) for t in (got, ref))
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    assert ok.sum() >= 0.8 * int(np.sum(ref["valid"].to_numpy()))
    d = np.linalg.norm(a[ok] - b[ok], axis=1)
    # measured: median 6.6 mm; four of 25 steps 3.6-8 cm apart (jumps of the built model's fixes)
    assert np.median(d) < 0.01 and np.mean(d > 0.03) < 0.25 and d.max() < 0.15
    h = np.array(got["heading"].to_pylist(), dtype=float)
    assert np.allclose(np.linalg.norm(h[ok], axis=1), 1.0)


def test_malformed_and_nan_commands(tmp_path: Path) -> None:
    from mcap.writer import Writer

    def log(name: str, payloads: list[bytes]) -> Path:
        p = tmp_path / name
        with p.open("wb") as fh:
            w = Writer(fh)
            w.start(profile="ros2", library="opal tests")
            ch = w.register_channel("/cmd_vel", "cdr", w.register_schema("geometry_msgs/msg/Twist", "ros2msg", b""))
            for k, b in enumerate(payloads):
                w.add_message(ch, (k + 1) * S, b, (k + 1) * S)
            w.finish()
        return p

    cut = log("cut.mcap", [b"\x00\x01\x00\x00" + bytes(20)])          # 6 doubles need 48 bytes
    with pytest.raises(InputError, match=r"cut.mcap: malformed /cmd_vel message at log time 1000000000 ns"):
        read_ros_commands(cut)
    nan = np.full(6, np.nan).tobytes()
    with pytest.raises(InputError, match=r"nan.mcap: every command on /cmd_vel is NaN or infinite"):
        read_ros_commands(log("nan.mcap", [b"\x00\x01\x00\x00" + nan] * 2))
    ok = np.array([0.2, 0, 0, 0, 0, np.nan]).tobytes(), np.array([0.0, 0, 0, 0, 0, 0.4]).tobytes()
    rc = read_ros_commands(log("some.mcap", [b"\x00\x01\x00\x00" + b for b in ok]))
    assert rc.v.tolist() == [0.0] and rc.omega.tolist() == [0.4] and rc.mount is None and rc.clock_offset_ns == 0


def test_opal_run_learns_from_a_ros_log_given_its_command_topic(tmp_path: Path) -> None:
    """`opal run` gives a ROS log the percepts stage (and the fleet its actions) only with --command-topic:
    most robot logs carry velocity commands without being babbling logs."""
    from stages.learn_actions import read_actions

    sc = _scenario(tmp_path, "three", trials=3, trial_duration=30.0)
    log = _log(tmp_path, sc, 2, 110.0)
    starts = [int(t) for t in sim_log_inputs(log)[0].start_ns]      # a 6 s pause opens each trial
    ros = convert(log, tmp_path / "three.mcap", "ros2", no_commands=[(t, t + 6 * S) for t in starts])
    for extra, has in (([], False), (["--command-topic", "/nope"], False), (["--command-topic", "/cmd_vel"], True)):
        r = runner.invoke(app, ["run", str(ros), "--out", str(tmp_path / "plan"), "--dry-run", *extra])
        assert r.exit_code == 0, r.output
        plan = "\n".join(ln for ln in r.output.splitlines() if not ln.startswith("opal: warning"))
        assert ("percepts" in plan) is has and ("learn-actions" in plan) is has
        # a topic asked for that the log lacks is said, once, with the topics it has
        said = [ln for ln in r.output.splitlines() if "no command topic" in ln]
        assert len(said) == (extra == ["--command-topic", "/nope"]), r.output
        assert not said or said[0].endswith("no command topic /nope; velocity-command topics there: /cmd_vel "
                                            "(so no percepts or actions are made from it)")
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", str(ros), "--out", str(out), "--command-topic", "/cmd_vel"])
    assert r.exit_code == 0, r.output
    got = read_percepts(out / "three" / "percepts.parquet")
    direct = read_percepts(extract_percepts(ros, tmp_path / "direct.parquet", FilterParams(command_topic="/cmd_vel"),
                                            work=tmp_path / "work_direct"))
    # the first spin of the empty room is a run of commands too: four segments
    assert got.num_rows > 60 and set(got["segment"].to_numpy()) == {1, 2, 3, 4}
    for col in ("time_ns", "segment", "valid", "v", "omega", "distance", "angle"):
        assert np.array_equal(got[col].to_numpy(), direct[col].to_numpy(), equal_nan=col in ("distance", "angle"))
    assert percepts_metadata(out / "three" / "percepts.parquet")["commands_source"].startswith("/cmd_vel")
    assert read_actions(out / "actions.json")


def test_a_ros_logs_trials_run_from_a_first_command_to_a_period_after_the_last(tmp_path: Path) -> None:
    """Commands at 1, 2, 3 s and at 10, 11 s (a pause of 7 s, more than trial_gap_s): two trials, each
    ending one command period (1 s) after its last command, so that its last command's step is kept."""
    from mcap.writer import Writer

    from stages.filters import ros_log_inputs

    log = tmp_path / "two.mcap"
    with log.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="opal tests")
        ch = w.register_channel("/cmd_vel", "cdr", w.register_schema("geometry_msgs/msg/Twist", "ros2msg", b""))
        for t in (1, 2, 3, 10, 11):
            w.add_message(ch, t * S, b"\x00\x01\x00\x00" + np.array([0.2, 0, 0, 0, 0, -0.1]).tobytes(), t * S)
        w.finish()
    trials, cmds, mount, _ = ros_log_inputs(log, FilterParams())
    assert trials.number.tolist() == [1, 2] and not trials.placed_at_start
    assert trials.start_ns.tolist() == [1 * S, 10 * S] and trials.end_ns.tolist() == [4 * S, 12 * S]
    assert cmds.v.tolist() == [0.2] * 5 and cmds.omega.tolist() == [-0.1] * 5 and mount is None


def test_a_ros_log_without_the_robots_pose_is_refused_and_one_without_the_mount_takes_the_bases(
        one_trial) -> None:
    """No tf at all: the laser was taken as fixed at the origin and the actions learned from a robot
    that never moved (exit 0). Now refused in one line. map → base_link without base_link → laser
    (no /tf_static): the laser is taken at the base's pose, so the robot's location is the log's."""
    log, tmp = one_trial
    bare = convert(log, tmp / "no_tf.mcap", tf="none")
    with pytest.raises(InputError, match=r"no_tf\.mcap: no robot pose: its scans were read with the laser fixed at "
                                         r"static:0,0,0; .*record /tf"):
        _percepts(bare, tmp, "no_tf", command_topic="/cmd_vel")
    r = runner.invoke(app, ["learn-actions", str(bare), "--out", str(tmp / "no_tf.json"), "--command-topic",
                            "/cmd_vel", "--work", str(tmp / "no_tf_cli")])
    assert r.exit_code == 2 and "no robot pose" in r.output and not (tmp / "no_tf.json").exists()
    # /tf_static's base_link → laser and no /tf: read as tf:base_link, a pose that never changes
    still = convert(log, tmp / "mount_only.mcap", tf="mount_only")
    with pytest.raises(InputError, match=r"mount_only\.mcap: no robot pose: its scans were read with the pose "
                                         r"tf:base_link, which never changes"):
        _percepts(still, tmp, "mount_only", command_topic="/cmd_vel")
    unmounted = _percepts(convert(log, tmp / "no_mount.mcap", tf="no_mount"), tmp, "no_mount",
                          command_topic="/cmd_vel")
    whole = _percepts(convert(log, tmp / "whole.mcap"), tmp, "whole", command_topic="/cmd_vel")
    a, b = (np.array(t["robot_location"].to_pylist(), dtype=float) for t in (unmounted, whole))
    assert a.shape == b.shape and np.ptp(b, axis=0).max() > 0.3        # (the robot moves)
    np.testing.assert_allclose(a, b, atol=1e-6)
