"""A simulated babbling log rewritten as a ROS 2 MCAP or a ROS 1 bag, as a robot running ROS would record
it: ``/scan`` (sensor_msgs/LaserScan, float32 ranges), ``/tf`` (map → base_link at each scan), ``/tf_static``
(base_link → laser) and the commands on ``/cmd_vel`` (geometry_msgs/Twist, or TwistStamped). Messages are
serialised by rosbags (an encoder independent of our decoders)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stages.filters import base_pose, sim_log_inputs


EPOCH_NS = 1_700_000_000 * 10**9
"""The simulator's clock starts at 0; a ROS stamp of 0 means "unset", so the rewritten log's clock starts here."""


def ros_messages(sim_log: Path, scans, mount: tuple[float, float, float], ts, *,
                 no_commands: Sequence[tuple[int, int]] = (), skew_ns: int = 0, stamped: bool = False,
                 mount_on_tf: bool = False, mount_sway: float = 0.0, tf: str = "all",
                 cmd_stamp_skew_ns: int = 0) -> list[tuple[str, int, object]]:
    """``(topic, log time, message)`` in log-time order; stamps are the simulator's times plus
    :data:`EPOCH_NS`, every log time the stamp plus ``skew_ns`` (a recorder whose clock runs ahead of the
    robot's); commands within the ``no_commands`` windows [a, b) (simulator times, ns) are left out.
    ``mount_on_tf``: base_link → laser goes with every /tf message instead of once on /tf_static (as ROS 1's
    static_transform_publisher does); ``mount_sway`` (m): with it, the laser slides back and forth along
    the base's x axis by up to that much (a laser on a moving joint). ``tf``: ``"all"``, ``"no_mount"``
    (map → base_link only: a recording without /tf_static), ``"mount_only"`` (base_link → laser on
    /tf_static, no /tf) or ``"none"`` (no /tf, no /tf_static);
    ``cmd_stamp_skew_ns``: stamped commands' stamps that far ahead of the scans' clock."""
    T = ts.types
    Header = T["std_msgs/msg/Header"]

    def stamp(t: int):
        t = int(t) + EPOCH_NS
        return T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)

    def quat(yaw: float):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def transform(t: int, parent: str, child: str, x: float, y: float, yaw: float):
        return T["geometry_msgs/msg/TransformStamped"](
            header=Header(stamp=stamp(t), frame_id=parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                                                       rotation=quat(yaw)))

    out: list[tuple[str, int, object]] = []
    tn = scans["time_ns"].to_numpy()
    laser = np.column_stack([scans[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta")])
    base = base_pose(laser, mount)
    a0, inc = scans["angle_min"].to_numpy(), scans["angle_increment"].to_numpy()
    rmax = scans["range_max"].to_numpy()
    TF = T["tf2_msgs/msg/TFMessage"]
    if not mount_on_tf and tf in ("all", "mount_only"):
        mount_tf = transform(int(tn[0]), "base_link", "laser", *mount)
        out.append(("/tf_static", int(tn[0]) + EPOCH_NS + skew_ns, TF(transforms=[mount_tf])))
    for k in range(tn.size):
        r = np.asarray(scans["ranges"][k].values.to_numpy(zero_copy_only=False), dtype=np.float32)
        t = int(tn[k])
        edges = [transform(t, "map", "base_link", *base[k])]
        if mount_on_tf:
            sway = mount_sway * math.sin(0.3 * k)
            edges.append(transform(t, "base_link", "laser", mount[0] + sway, *mount[1:]))
        if tf not in ("none", "mount_only"):
            out.append(("/tf", t + EPOCH_NS + skew_ns, TF(transforms=edges)))
        out.append(("/scan", t + EPOCH_NS + skew_ns, T["sensor_msgs/msg/LaserScan"](
            header=Header(stamp=stamp(t), frame_id="laser"), angle_min=float(a0[k]),
            angle_max=float(a0[k] + (r.size - 1) * inc[k]), angle_increment=float(inc[k]), time_increment=0.0,
            scan_time=1 / 12, range_min=0.02, range_max=float(rmax[k]), ranges=r,
            intensities=np.zeros(0, dtype=np.float32))))
    cmds = sim_log_inputs(sim_log)[1]      # the commands the simulator applied (/cmd: active_v, active_w)
    ct, cv, cw = cmds.time_ns, cmds.v, cmds.omega
    V3 = T["geometry_msgs/msg/Vector3"]
    for t, v, w in zip(ct, cv, cw):
        if any(a <= t < b for a, b in no_commands):
            continue
        tw = T["geometry_msgs/msg/Twist"](linear=V3(x=float(v), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=float(w)))
        msg = T["geometry_msgs/msg/TwistStamped"](header=Header(stamp=stamp(int(t) + cmd_stamp_skew_ns),
                                                                frame_id="base_link"),
                                                  twist=tw) if stamped else tw
        out.append(("/cmd_vel", int(t) + EPOCH_NS + skew_ns, msg))
    out.sort(key=lambda m: m[1])
    return out


def write_ros2(path: Path, ts, messages, little_endian: bool = True, empty: dict[str, str] | None = None,
               **writer: Any) -> Path:
    """An MCAP of (topic, log_time_ns, msg) in order, CDR as rosbag2 writes it; ``empty``: topics
    (→ message type) declared with no message; ``writer``: the ``mcap`` Writer's own arguments
    (``chunk_size``, ``compression``)."""
    from mcap.writer import Writer

    with path.open("wb") as fh:
        w = Writer(fh, **writer)
        w.start(profile="ros2", library="opal tests")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic, name in (empty or {}).items():
            schemas[name] = w.register_schema(name, "ros2msg", b"")
            channels[topic] = w.register_channel(topic, "cdr", schemas[name])
        for topic, t, msg in messages:
            name = msg.__msgtype__
            if name not in schemas:
                schemas[name] = w.register_schema(name, "ros2msg", b"")
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "cdr", schemas[name])
            w.add_message(channels[topic], t, bytes(ts.serialize_cdr(msg, name, little_endian=little_endian)), t)
        w.finish()
    return path


def to_ros1(obj, ts1):
    """A ROS 2 message (rosbags' classes) as the same ROS 1 message (``seq`` 0 in its headers)."""
    import dataclasses

    if hasattr(obj, "__msgtype__"):
        cls = ts1.types[obj.__msgtype__]
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {n: to_ros1(getattr(obj, n), ts1) for n in names if hasattr(obj, n)}
        if "seq" in names:
            kw["seq"] = 0
        return cls(**kw)
    if isinstance(obj, list):
        return [to_ros1(o, ts1) for o in obj]
    return obj


def write_ros1(path: Path, messages) -> Path:
    """The same messages as a ROS 1 bag (tf2_msgs/TFMessage registered: Noetic's store lacks it)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    ts1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    with Writer(path) as w:
        conns = {}
        for topic, t, msg in messages:
            name = msg.__msgtype__
            if topic not in conns:
                conns[topic] = w.add_connection(topic, name, typestore=ts1)
            w.write(conns[topic], t, ts1.serialize_ros1(to_ros1(msg, ts1), name))
    return path


def convert(sim_log: Path, dest: Path, fmt: str = "ros2", **kw) -> Path:
    """``sim_log`` as a ROS 2 MCAP (``fmt`` "ros2") or a ROS 1 bag ("ros1") at ``dest``; ``kw`` as
    :func:`ros_messages`."""
    import tempfile

    from rosbags.typesys import Stores, get_typestore

    from stages.ingest import ingest, read_scans

    with tempfile.TemporaryDirectory() as d:
        ingest(sim_log, Path(d) / "scans.parquet")
        scans = read_scans(Path(d) / "scans.parquet")
    _, _, mount = sim_log_inputs(sim_log)
    assert mount is not None
    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    msgs = ros_messages(sim_log, scans, mount, ts2, **kw)
    return write_ros2(dest, ts2, msgs) if fmt == "ros2" else write_ros1(dest, msgs)


def write_rosbag2_sqlite(src: Path, dest: Path, storage: str = "sqlite3", compression: str = "") -> Path:
    """The ROS 2 log ``src`` (a rosbag2 folder, or a ``.mcap`` file) re-written by rosbags as a rosbag2
    folder ``dest`` in SQLite storage (``metadata.yaml`` + ``dest.name.db3``), every message's bytes as
    they are: what ``ros2 bag convert`` to sqlite3 gives. ``storage`` "mcap": MCAP storage instead;
    ``compression`` "message" or "file": zstd, as ``ros2 bag record --compression-mode`` writes it.
    Returns the storage file."""
    import shutil
    import tempfile

    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)    # for files that carry no message definitions (ours)

    with tempfile.TemporaryDirectory() as tmp:
        if src.is_file():      # rosbags reads folders: give the file a minimal metadata.yaml beside it
            folder = Path(tmp) / "src"
            folder.mkdir()
            shutil.copy(src, folder / src.name)
            _mcap_metadata(folder / src.name)
            src = folder
        w = Writer(dest, version=9, storage_plugin=StoragePlugin[storage.upper()])
        if compression:
            w.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
        with Reader(src) as r, w:
            conns = {c.id: (w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest)
                            if c.msgdef.data and c.digest else w.add_connection(c.topic, c.msgtype, typestore=ts))
                     for c in r.connections}
            for c, t, data in r.messages():
                w.write(conns[c.id], t, data)
    suffix = ".db3" if storage == "sqlite3" else ".mcap"
    return dest / f"{dest.name}{suffix}{'.zstd' if compression == 'file' else ''}"


def _mcap_metadata(mcap: Path) -> None:
    """A rosbag2 ``metadata.yaml`` for one MCAP file (topics, counts, times from its summary)."""
    from mcap.reader import make_reader

    with mcap.open("rb") as fh:
        s = make_reader(fh).get_summary()
    st = s.statistics
    topics = "".join(
        f"  - message_count: {st.channel_message_counts.get(c.id, 0)}\n    topic_metadata:\n"
        f"      name: {c.topic}\n      offered_qos_profiles: ''\n      serialization_format: cdr\n"
        f"      type: {s.schemas[c.schema_id].name}\n      type_description_hash: ''\n"
        for c in s.channels.values())
    (mcap.parent / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n"
        f"  duration:\n    nanoseconds: {st.message_end_time - st.message_start_time}\n"
        f"  starting_time:\n    nanoseconds_since_epoch: {st.message_start_time}\n"
        f"  message_count: {st.message_count}\n  topics_with_message_count:\n{topics}"
        "  compression_format: ''\n  compression_mode: ''\n"
        f"  relative_file_paths:\n  - {mcap.name}\n  files: []\n  custom_data: {{}}\n  ros_distro: ''\n")
