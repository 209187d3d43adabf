"""Fuzzing the readers with damaged copies of the real logs: every reader either reads what is intact
or raises an OpalError (one line, nothing written), never another exception.

The corpus is small so the whole module runs in well under a minute: the first ~200 KB of the real
files (no index, no summary: the linear-walk paths), a plain-text prefix of a CARMEN log (so flipped
bytes reach the line parser, not only gzip's CRC), and three small *complete* logs re-written from the
real ones (a ROS 1 bag with its index, read by rosbags; a ROS 2 MCAP with its summary; that MCAP as a
rosbag2 SQLite file, written by rosbags), so flipped bytes also reach the paths of intact files.
Hypothesis draws a truncation offset, a few flipped bytes, or both. ``OPAL_FUZZ_EXAMPLES`` raises the
number of examples per corpus file (default 30); the examples are derandomised so a run is
reproducible (``OPAL_FUZZ_RANDOM=1``: fresh ones each run).
"""

from __future__ import annotations

import gzip
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from stages.errors import OpalError
from stages.ingest import ingest, read_scans
from tests.stages.ros_babbling import write_rosbag2_sqlite

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
PREFIX = 200_000

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason="the real logs are not there")

EXAMPLES = int(os.environ.get("OPAL_FUZZ_EXAMPLES", "30"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not os.environ.get("OPAL_FUZZ_RANDOM"), database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _small_ros1_bag(out: Path, scans: int = 150) -> None:
    """The first scans of the demo bag, re-written with rosbags (so the bag has its index)."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(REAL / "leg_tracker" / "demo_stationary_simple_environment.bag") as r, Writer(out) as w:
        conns = {}
        for k, (c, t, raw) in enumerate(r.messages()):
            if k >= scans:
                break
            if c.id not in conns:
                conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            w.write(conns[c.id], t, raw)


def _small_ros2_mcap(out: Path, seconds: float = 30.0) -> None:
    """The first seconds of the freiburg twin (/scan, /tf, /tf_static, /odom), uncompressed, with a summary."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with (REAL / "ros2" / "freiburg-079" / "freiburg-079.mcap").open("rb") as fh, out.open("wb") as dst:
        w = Writer(dst, compression=CompressionType.NONE, chunk_size=64_000)
        w.start(profile="ros2", library="opal fuzz corpus")
        ids: dict[int, int] = {}
        schemas: dict[int, int] = {}
        for schema, channel, message in make_reader(fh).iter_messages():
            if message.log_time > seconds * 1e9:
                break
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in ids:
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            w.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[bytes, str]]:
    """name → (bytes, file name) of each corpus file."""
    d = tmp_path_factory.mktemp("corpus")
    out: dict[str, tuple[bytes, str]] = {}
    for name, rel, size in [
        ("demo_bag_head", "leg_tracker/demo_stationary_simple_environment.bag", PREFIX),
        ("sequence_bag_head", "leg_tracker/positive_1_sequence.bag", PREFIX),
        ("freiburg_mcap_head", "ros2/freiburg-079/freiburg-079.mcap", 240_000),  # its first zstd chunk
        ("freiburg_carmen_head", "carmen/freiburg-079-corrected.log.gz", PREFIX),
        ("intel_carmen_head", "carmen/intel-corrected.log.gz", PREFIX),
    ]:
        with (REAL / rel).open("rb") as fh:
            out[name] = (fh.read(size), Path(rel).name)
    out["intel_carmen_text"] = (gzip.decompress((REAL / "carmen/intel-corrected.log.gz").read_bytes())[:PREFIX],
                                "intel.log")
    _small_ros1_bag(d / "small.bag")
    out["small_complete_bag"] = ((d / "small.bag").read_bytes(), "small.bag")
    _small_ros2_mcap(d / "small.mcap")
    out["small_complete_mcap"] = ((d / "small.mcap").read_bytes(), "small.mcap")
    db3 = write_rosbag2_sqlite(d / "small.mcap", d / "small_sqlite")
    out["small_complete_db3"] = (db3.read_bytes(), "small.db3")
    return out


@pytest.fixture(scope="module")
def baseline(corpus, tmp_path_factory: pytest.TempPathFactory):
    """The table of each undamaged corpus file (None when it has no readable scan)."""
    d = tmp_path_factory.mktemp("baseline")
    out = {}
    for name, (data, fname) in corpus.items():
        f = d / name / fname
        f.parent.mkdir()
        f.write_bytes(data)
        try:
            ingest(f, d / name / "t.parquet")
            out[name] = read_scans(d / name / "t.parquet")
        except OpalError:
            out[name] = None
    return out


def test_corpus_files_are_readable(baseline):
    """The undamaged corpus reads (so the fuzzing starts from logs with scans in them)."""
    assert {k: (v.num_rows if v is not None else 0) > 20 for k, v in baseline.items()} == \
        {k: True for k in baseline}


@st.composite
def corruptions(draw, size: int):
    kind = draw(st.sampled_from(["truncate", "flip", "both"]))
    cut = draw(st.integers(0, size)) if kind != "flip" else size
    flips = [] if kind == "truncate" else draw(st.lists(
        st.tuples(st.integers(0, max(size - 1, 0)), st.integers(1, 255)), min_size=1, max_size=6))
    return kind, cut, flips


def _damage(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
    b = bytearray(data[:cut])
    for off, x in flips:
        if off < len(b):
            b[off] ^= x
    return bytes(b)


@pytest.mark.parametrize("name", ["demo_bag_head", "sequence_bag_head", "freiburg_mcap_head", "freiburg_carmen_head",
                                  "intel_carmen_head", "intel_carmen_text", "small_complete_bag",
                                  "small_complete_mcap", "small_complete_db3"])
def test_damaged_logs_read_what_is_intact_or_raise_an_opal_error(corpus, baseline, name):
    data, fname = corpus[name]

    @FUZZ
    @given(corruptions(len(data)))
    def run(c) -> None:
        kind, cut, flips = c
        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / fname
            f.write_bytes(_damage(data, cut, flips))
            out = Path(d) / "t.parquet"
            try:
                rep = ingest(f, out)
            except OpalError as err:
                assert "\n" not in str(err) and str(f) in str(err)
                assert not out.exists()
                return
            t = read_scans(out)
            assert t.num_rows == rep.scans > 0
            if kind == "truncate" and baseline[name] is not None:
                # only complete messages are read: the table is the start of the undamaged one
                assert t.equals(baseline[name].slice(0, t.num_rows))

    run()
