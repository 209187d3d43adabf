"""ROS 2 logs in rosbag2's SQLite storage (``.db3``): the real ROS 2 twins re-written by rosbags (an
independent writer) must give the scan tables of their MCAP originals, as a rosbag2 folder and as a
bare ``.db3`` file; an older schema, messages stored out of time order, a cut-off or damaged file,
an SQLite file that is no bag, and `opal run` finding a ``.db3`` in a folder of logs."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.errors import InputError
from stages.ingest import ingest, read_scans
from stages.readers import detect_format
from stages.readers.commands import log_topics
from tests.stages.ros_babbling import write_rosbag2_sqlite

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
DEMO_ROS2 = REAL / "ros2" / "demo_stationary_simple_environment"
FREIBURG_ROS2 = REAL / "ros2" / "freiburg-079"

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason="the real logs are not there")

runner = CliRunner()


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path, object]]:
    """name → (SQLite rosbag2 folder, its .db3, the MCAP original's scan table)."""
    d = tmp_path_factory.mktemp("db3")
    out = {}
    for name, src in (("demo", DEMO_ROS2), ("freiburg", FREIBURG_ROS2)):
        db3 = write_rosbag2_sqlite(src, d / name)
        ingest(src, d / f"{name}_mcap.parquet")
        out[name] = (d / name, db3, read_scans(d / f"{name}_mcap.parquet"))
    return out


@pytest.mark.parametrize("name, scans", [("demo", 1265), ("freiburg", 4791)])
def test_sqlite_twin_gives_the_mcap_table(twins, tmp_path: Path, name: str, scans: int):
    folder, db3, want = twins[name]
    assert "storage_identifier: sqlite3" in (folder / "metadata.yaml").read_text()
    for src in (folder, db3):
        assert detect_format(src) == "ros2"
        rep = ingest(src, tmp_path / "t.parquet", force=True)
        got = read_scans(tmp_path / "t.parquet")
        assert rep.scans == got.num_rows == scans and not rep.truncated
        assert got.equals(want)               # every column, ranges and poses alike
    fmt, topics = log_topics(db3)
    assert fmt == "ros2" and topics is not None and topics["/scan"] == "sensor_msgs/msg/LaserScan"


def _old_schema_copy(db3: Path, dest: Path, reverse: bool) -> Path:
    """``db3``'s topics and messages in the schema of rosbag2 before Foxy (no QoS column, no index, no
    schema table), the messages inserted newest first when ``reverse`` (a reader must order them by time)."""
    src = sqlite3.connect(db3)
    dst = sqlite3.connect(dest)
    dst.executescript("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
                      "serialization_format TEXT NOT NULL);"
                      "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, "
                      "timestamp INTEGER NOT NULL, data BLOB NOT NULL);")
    dst.executemany("INSERT INTO topics VALUES (?, ?, ?, ?)",
                    src.execute("SELECT id, name, type, serialization_format FROM topics"))
    rows = src.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id").fetchall()
    dst.executemany("INSERT INTO messages(topic_id, timestamp, data) VALUES (?, ?, ?)",
                    rows[::-1] if reverse else rows)
    dst.commit()
    src.close()
    dst.close()
    return dest


def test_old_schema_and_messages_out_of_time_order(twins, tmp_path: Path):
    _, db3, want = twins["demo"]
    old = _old_schema_copy(db3, tmp_path / "old.db3", reverse=True)
    ingest(old, tmp_path / "t.parquet")
    assert read_scans(tmp_path / "t.parquet").equals(want)
    assert not any(p.name.startswith("old.db3-") for p in tmp_path.iterdir())  # no journal or WAL left beside it


def test_cut_off_and_foreign_sqlite_files_are_one_line_errors(twins, tmp_path: Path):
    _, db3, _ = twins["demo"]
    data = db3.read_bytes()
    cut = tmp_path / "cut.db3"
    for size in (len(data) // 2, len(data) - 100):   # SQLite itself reads the second without an error
        cut.write_bytes(data[:size])
        with pytest.raises(InputError, match=rf"cut.db3: an SQLite file, cut off: its header counts {len(data)} "
                                             rf"bytes, the file holds {size}"):
            ingest(cut, tmp_path / "o.parquet")
    other = tmp_path / "other.db3"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE readings(x REAL)")
    con.commit()
    con.close()
    with pytest.raises(InputError, match=r"other.db3: an SQLite file but not a rosbag2 bag .*no such table: topics"):
        ingest(other, tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()
    r = runner.invoke(app, ["ingest", str(cut), "-o", str(tmp_path / "o.parquet")])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "Traceback" not in r.output, r.output


def test_a_message_row_damaged_in_place_keeps_what_came_before(twins, tmp_path: Path):
    """A row no recorder writes (its data turned into text part way) ends the read there, as a cut-off
    MCAP does: the scans before it are kept, the report says the file is damaged."""
    _, db3, want = twins["demo"]
    bad = tmp_path / "bad.db3"
    shutil.copy(db3, bad)
    con = sqlite3.connect(bad)
    scan_id = con.execute("SELECT id FROM topics WHERE name = '/scan'").fetchone()[0]
    ids = [r[0] for r in con.execute("SELECT id FROM messages WHERE topic_id = ? ORDER BY timestamp", (scan_id,))]
    con.execute("UPDATE messages SET data = 'x' WHERE id = ?", (ids[600],))
    con.commit()
    con.close()
    rep = ingest(bad, tmp_path / "t.parquet")
    got = read_scans(tmp_path / "t.parquet")
    assert rep.truncated and "damaged after" in rep.problem
    assert 500 < got.num_rows <= 600 and got.equals(want.slice(0, got.num_rows))


def test_opal_run_finds_a_db3_in_a_folder_of_logs(twins, tmp_path: Path):
    _, db3, _ = twins["demo"]
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(db3, logs / "robot.db3")
    r = runner.invoke(app, ["run", str(logs), "--out", str(tmp_path / "out"), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "robot" in r.output and "ingest" in r.output


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("compression", ["message", "file"])
def test_zstd_compressed_rosbag2_gives_the_same_table(twins, tmp_path: Path, storage: str, compression: str):
    """``ros2 bag record --compression-mode message|file --compression-format zstd``, in either storage:
    each message, or each storage file whole, zstd-compressed (written by rosbags)."""
    _, _, want = twins["demo"]
    stored = write_rosbag2_sqlite(DEMO_ROS2, tmp_path / "bag", storage=storage, compression=compression)
    meta = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert f"compression_mode: {compression}" in meta and "compression_format: zstd" in meta
    assert stored.is_file() and stored.name.endswith(".zstd") == (compression == "file")
    assert detect_format(tmp_path / "bag") == "ros2"
    rep = ingest(tmp_path / "bag", tmp_path / "t.parquet")
    assert rep.scans == 1265 and read_scans(tmp_path / "t.parquet").equals(want)
    assert not list(tmp_path.glob("opal-rosbag2-*"))


def test_compressed_rosbag2_errors_name_the_bags_file(twins, tmp_path: Path):
    write_rosbag2_sqlite(DEMO_ROS2, tmp_path / "bag", compression="file")
    stored = tmp_path / "bag" / "bag.db3.zstd"
    stored.write_bytes(b"\x28\xb5\x2f\xfd" + b"junk" * 10)         # a zstd magic, then nothing that decodes
    with pytest.raises(InputError, match=r"bag\.db3\.zstd: does not zstd-decompress"):
        ingest(tmp_path / "bag", tmp_path / "o.parquet")
    # cut off before its first whole block: it decompresses to nothing (said as 'empty file (0 bytes)')
    cut = write_rosbag2_sqlite(DEMO_ROS2, tmp_path / "cut", storage="mcap", compression="file")
    cut.write_bytes(cut.read_bytes()[:5000])
    with pytest.raises(InputError, match=r"cut\.mcap\.zstd: its zstd stream decompresses to nothing \(5000 bytes"):
        ingest(tmp_path / "cut", tmp_path / "o.parquet")
    meta = tmp_path / "bag" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("compression_format: zstd", "compression_format: lz4"))
    with pytest.raises(InputError, match=r"compression_format 'lz4' is not supported, only zstd"):
        ingest(tmp_path / "bag", tmp_path / "o.parquet")
    write_rosbag2_sqlite(DEMO_ROS2, tmp_path / "msg", compression="message")
    meta = tmp_path / "msg" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("compression_mode: message", "compression_mode: ''"))
    with pytest.raises(InputError, match=r"msg\.db3: malformed /scan message"):   # compressed, not said
        ingest(tmp_path / "msg", tmp_path / "o.parquet")
    meta.write_text(meta.read_text().replace("compression_mode: ''", "compression_mode: chunk"))
    with pytest.raises(InputError, match=r"unknown compression_mode 'chunk'"):
        ingest(tmp_path / "msg", tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


def test_message_compression_without_recorded_sizes(twins, tmp_path: Path):
    """zstd frames that do not record their content size (a streaming compressor's) decode too."""
    import zstandard

    folder, db3, want = twins["demo"]
    bag = tmp_path / "bag"
    shutil.copytree(folder, bag)
    con = sqlite3.connect(bag / db3.name)
    cz = zstandard.ZstdCompressor(write_content_size=False)
    con.executemany("UPDATE messages SET data = ? WHERE id = ?",
                    [(cz.compress(d), i) for i, d in con.execute("SELECT id, data FROM messages").fetchall()])
    con.commit()
    con.close()
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    assert "compression_mode: ''" in text and "compression_format: ''" in text
    meta.write_text(text.replace("compression_mode: ''", "compression_mode: message")
                    .replace("compression_format: ''", "compression_format: zstd"))
    ingest(bag, tmp_path / "t.parquet")
    assert read_scans(tmp_path / "t.parquet").equals(want)


def test_a_file_compressed_bags_topics_come_from_its_metadata(twins, tmp_path: Path, monkeypatch):
    """Its topics are known without decompressing anything: a wrong --scan-topic is refused at once, and
    `opal run --command-topic` sees that the bag has no such topic (so plans no percepts for it)."""
    from stages import pipeline as pl
    from stages.ingest import IngestParams
    from stages.readers import ros2

    write_rosbag2_sqlite(FREIBURG_ROS2, tmp_path / "bag", compression="file")
    assert ros2.declared_topics(tmp_path / "bag") == ros2.declared_topics(FREIBURG_ROS2)

    def no_walk(*_a, **_k):
        raise AssertionError("the bag was opened")

    monkeypatch.setattr(ros2, "open_ros2_file", no_walk)
    with pytest.raises(InputError, match=r"no LaserScan topic /nope"):
        ingest(tmp_path / "bag", tmp_path / "o.parquet", IngestParams(scan_topic="/nope"))
    params = pl.load_run_params(overrides={"filters": {"command_topic": "/cmd_vel"}})
    assert not pl.is_babbling_log(tmp_path / "bag", params)


def test_the_header_size_counts_only_when_its_version_matches(twins, tmp_path: Path):
    """SQLite's in-header database size (bytes 28-31) holds only when the version-valid-for number (92-95)
    equals the change counter (24-27): a file whose numbers differ (a writer before SQLite 3.7.0) and whose
    size field says more than it holds is read, not refused as cut off."""
    _, db3, want = twins["demo"]
    data = bytearray(db3.read_bytes())
    data[92:96] = (int.from_bytes(data[24:28], "big") + 1).to_bytes(4, "big")
    data[28:32] = (int.from_bytes(data[28:32], "big") * 2).to_bytes(4, "big")
    old = tmp_path / "old.db3"
    old.write_bytes(bytes(data))
    ingest(old, tmp_path / "t.parquet")
    assert read_scans(tmp_path / "t.parquet").equals(want)


def test_a_cut_off_file_of_64k_pages(twins, tmp_path: Path):
    """A page size of 65536 is written 1 in the header (bytes 16-17): the size it counts is pages × 65536."""
    _, db3, _ = twins["demo"]
    big = tmp_path / "big.db3"
    shutil.copy(db3, big)
    con = sqlite3.connect(big)
    con.execute("PRAGMA journal_mode=DELETE")
    con.execute("PRAGMA page_size=65536")
    con.execute("VACUUM")
    con.close()
    data = big.read_bytes()
    assert data[16:18] == b"\x00\x01" and len(data) % 65536 == 0
    big.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=rf"big.db3: an SQLite file, cut off: its header counts {len(data)} bytes, "
                                         rf"the file holds {len(data) // 2}"):
        ingest(big, tmp_path / "o.parquet")
