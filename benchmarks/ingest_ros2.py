"""Scans per second of `opal ingest` on ROS 2 MCAP logs (target >= 20,000 scans/s).

    .venv/bin/python benchmarks/ingest_ros2.py [--scans 50000] [--beams 360] [--repeats 5]

Writes a long ROS 2 MCAP with the mcap library's writer (zstd chunks, as rosbag2 writes them):
``--scans`` CDR sensor_msgs/msg/LaserScan messages at 10 Hz on /scan, a tf2_msgs/msg/TFMessage
``map → base_link`` (a robot driving a circle) on /tf for every scan and one ``base_link → laser``
on /tf_static, so the laser's pose goes through the tf tree. Ingests it several times and prints
each run's rate and the median; then the same for the real rosbag2 demo log (1265 scans, static
pose). The same long log is then written in rosbag2's SQLite storage (a ``.db3``, Humble's schema),
ingested the same way, and the ratio of the two medians printed. Each log is ingested once untimed
first, and the logs then take turns in every repeat. With --log PATH it ingests that log instead of
writing one.
"""

from __future__ import annotations

import argparse
import math
import statistics
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from stages.ingest import IngestParams, ingest

REAL_DEMO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "ros2" / \
    "demo_stationary_simple_environment"

ENCAP = b"\x00\x01\x00\x00"  # little-endian CDR


def _pad(body: bytearray, n: int) -> None:
    body.extend(b"\0" * (-len(body) % n))


def _string(body: bytearray, s: str) -> None:
    _pad(body, 4)
    b = s.encode() + b"\0"
    body.extend(struct.pack("<I", len(b)) + b)


def laserscan_cdr(t_ns: int, frame: str, a0: float, inc: float, rmin: float, rmax: float,
                  ranges: np.ndarray) -> bytes:
    body = bytearray(struct.pack("<iI", t_ns // 1_000_000_000, t_ns % 1_000_000_000))
    _string(body, frame)
    _pad(body, 4)
    n = len(ranges)
    body.extend(struct.pack("<7fI", a0, a0 + (n - 1) * inc, inc, 0.0, 0.1, rmin, rmax, n))
    body.extend(np.asarray(ranges, "<f4").tobytes())
    body.extend(struct.pack("<I", 0))  # no intensities
    return ENCAP + bytes(body)


def tfmessage_cdr(items: list[tuple[int, str, str, float, float, float]]) -> bytes:
    body = bytearray(struct.pack("<I", len(items)))
    for t_ns, parent, child, x, y, yaw in items:
        _pad(body, 4)
        body.extend(struct.pack("<iI", t_ns // 1_000_000_000, t_ns % 1_000_000_000))
        _string(body, parent)
        _string(body, child)
        _pad(body, 8)
        body.extend(struct.pack("<7d", x, y, 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
    return ENCAP + bytes(body)


def write_long_log(path: Path, scans: int, beams: int, seed: int = 1) -> None:
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(seed)
    base = rng.uniform(0.5, 8.0, size=(64, beams)).astype(np.float32)
    base[:, ::17] = np.inf  # some beams without a return
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="opal benchmarks/ingest_ros2.py")
        s_scan = w.register_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"")
        s_tf = w.register_schema("tf2_msgs/msg/TFMessage", "ros2msg", b"")
        c_scan = w.register_channel("/scan", "cdr", s_scan)
        c_tf = w.register_channel("/tf", "cdr", s_tf)
        c_static = w.register_channel("/tf_static", "cdr", s_tf)
        t0 = 1_700_000_000_000_000_000
        w.add_message(c_static, t0, tfmessage_cdr([(t0, "base_link", "laser", 0.1, 0.0, 0.0)]), t0)
        inc = math.pi / beams
        for k in range(scans):
            t = t0 + k * 100_000_000
            a = 0.01 * k
            w.add_message(c_tf, t, tfmessage_cdr([(t, "map", "base_link", 5 * math.cos(a), 5 * math.sin(a),
                                                   a + math.pi / 2)]), t)
            w.add_message(c_scan, t, laserscan_cdr(t, "laser", -math.pi / 2, inc, 0.02, 30.0, base[k % 64]), t)
        w.finish()


def mcap_to_db3(src: Path, dest: Path) -> None:
    """The messages of ROS 2 MCAP ``src`` in a rosbag2 SQLite file ``dest`` (the tables of Humble's
    rosbag2_storage_sqlite3: topics, messages, the timestamp index; schema version 3)."""
    import sqlite3

    from mcap.reader import make_reader

    con = sqlite3.connect(dest)
    con.executescript(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);"
        "INSERT INTO schema VALUES (3, 'humble');"
        "CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);"
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
        "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);"
        "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, "
        "data BLOB NOT NULL);"
        "CREATE INDEX timestamp_idx ON messages (timestamp ASC);")
    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        con.executemany("INSERT INTO topics VALUES (?, ?, ?, 'cdr', '')",
                        [(c.id, c.topic, summary.schemas[c.schema_id].name) for c in summary.channels.values()])
        con.executemany("INSERT INTO messages(topic_id, timestamp, data) VALUES (?, ?, ?)",
                        ((ch.id, m.log_time, m.data) for _, ch, m in reader.iter_messages()))
    con.commit()
    con.close()


def _size_mb(log: Path) -> float:
    return (log.stat().st_size if log.is_file() else sum(f.stat().st_size for f in log.iterdir())) / 1e6


def run_once(log: Path, out: Path, label: str, k: int) -> tuple[float, float]:
    """One timed ingest of ``log``: (scans per wall second, scans per CPU second), printed."""
    t0, c0 = time.perf_counter(), time.process_time()
    rep = ingest(log, out, IngestParams())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out.unlink()
    print(f"{label} run {k + 1}: {rep.scans} scans ({_size_mb(log):.1f} MB, pose {rep.pose_source}) in {wall:.3f} s "
          f"= {rep.scans / wall:,.0f} scans/s ({cpu:.3f} s CPU = {rep.scans / cpu:,.0f} scans per CPU second)")
    return rep.scans / wall, rep.scans / cpu


def bench(logs: dict[str, Path], repeats: int, d: Path) -> dict[str, float]:
    """Median rates of each log in ``logs`` (label → log). Each is ingested once untimed first (the
    process's first ingest of a format pays its imports and caches: about 0.2 s, which otherwise
    fell on the first-listed log's first run), then the logs take turns in every repeat, so that a
    ratio of two medians compares runs made side by side."""
    for log in logs.values():
        ingest(log, d / "warm.parquet", IngestParams())
        (d / "warm.parquet").unlink()
    rates: dict[str, list[tuple[float, float]]] = {label: [] for label in logs}
    for k in range(repeats):
        for label, log in logs.items():
            rates[label].append(run_once(log, d / f"scans_{k}.parquet", label, k))
    med = {}
    for label, rs in rates.items():
        med[label] = statistics.median(r for r, _ in rs)
        print(f"{label}: median {med[label]:,.0f} scans/s wall, {statistics.median(c for _, c in rs):,.0f} scans per "
              f"CPU second, over {repeats} runs after one untimed (target >= 20,000; wall time suffers when other "
              "processes share the CPUs)")
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=50_000, help="scans of the written log")
    ap.add_argument("--beams", type=int, default=360, help="beams per scan of the written log")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--log", type=Path, default=None, help="ingest this ROS 2 log instead of writing one")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        if a.log is not None:
            bench({str(a.log): a.log}, a.repeats, d)
            return
        log = d / "long_ros2.mcap"
        t0 = time.perf_counter()
        write_long_log(log, a.scans, a.beams)
        print(f"wrote {log.name}: {a.scans} scans x {a.beams} beams + /tf in {time.perf_counter() - t0:.1f} s")
        db3 = d / "long_ros2.db3"
        t0 = time.perf_counter()
        mcap_to_db3(log, db3)
        print(f"wrote {db3.name} (rosbag2 SQLite) in {time.perf_counter() - t0:.1f} s")
        logs = {"long ROS 2 MCAP": log, "long ROS 2 SQLite": db3}
        if REAL_DEMO.is_dir():
            logs["real rosbag2 demo"] = REAL_DEMO
        med = bench(logs, a.repeats, d)
        print(f"SQLite / MCAP median rate: {med['long ROS 2 SQLite'] / med['long ROS 2 MCAP']:.2f} (runs alternated)")


if __name__ == "__main__":
    main()
