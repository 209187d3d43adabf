"""``opal inspect`` on logs: each format's topics, counts and span from its index against an independent
count of its messages (the ``mcap`` library's reader, rosbags' or our record walk, a plain read of the
text), on the real logs and on the rosbag2 variants rosbags writes; cut-off files; folders; errors."""

from __future__ import annotations

import gzip
import json
import re
import shutil
import sqlite3
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.errors import InputError
from stages.inspect import check_content, inspect_all, inspect_path, render
from stages.readers.info import log_info
from tests.stages.ros_babbling import write_rosbag2_sqlite

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
DEMO_ROS2 = REAL / "ros2" / "demo_stationary_simple_environment"
FREIBURG_ROS2 = REAL / "ros2" / "freiburg-079"
real = pytest.mark.skipif(not REAL.is_dir(), reason="the real logs are not there")

runner = CliRunner()


def _mcap_library_counts(path: Path) -> tuple[Counter[str], int, int]:
    """Messages per topic and the first and last log time, by the ``mcap`` library's own reader."""
    from mcap.reader import make_reader

    counts: Counter[str] = Counter()
    times = []
    with path.open("rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            counts[channel.topic] += 1
            times.append(message.log_time)
    return counts, min(times), max(times)


def _counts(info: dict) -> Counter[str]:
    return Counter({t: v["messages"] for t, v in info["topics"].items() if v["messages"]})


def test_a_simulated_log_from_its_summary(discovery_log: Path):
    info = log_info(discovery_log)
    assert info["format"] == "sim_mcap" and info["read_from"] == "its summary"
    assert info["scenario"] == "discovery" and info["seed"] == 1
    counts, lo, hi = _mcap_library_counts(discovery_log)
    assert _counts(info) == counts and info["messages"] == sum(counts.values())
    assert (info["start_ns"], info["end_ns"]) == (lo, hi)
    assert info["topics"]["/scan"] == {"type": "foxglove.LaserScan", "messages": counts["/scan"]}
    assert counts["/scan"] == 360                     # 30 s at 12 Hz
    assert info["duration_s"] == pytest.approx(359 / 12)
    head = render(info, details=False)
    assert head.startswith(f"{discovery_log}: simulated MCAP log (discovery, seed 1), ")
    assert "in 8 topics over 29.9 s" in head and head.endswith("(from its summary)")


def test_a_cut_off_mcap_is_walked(discovery_log: Path, tmp_path: Path):
    from stages.ingest import ingest

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(discovery_log.read_bytes()[: discovery_log.stat().st_size * 3 // 5])
    info = log_info(cut)
    assert info["read_from"].startswith("a walk of its messages: ") and "past the end" in info["read_from"]
    full = log_info(discovery_log)
    assert 0 < info["topics"]["/scan"]["messages"] < full["topics"]["/scan"]["messages"]
    assert info["topics"]["/scan"]["messages"] == ingest(cut, tmp_path / "s.parquet").scans
    assert info["scenario"] is None                   # its metadata record was in the part cut off


@real
@pytest.mark.parametrize("path", [FREIBURG_ROS2, FREIBURG_ROS2 / "freiburg-079.mcap", DEMO_ROS2])
def test_real_ros2_logs_against_the_mcap_library(path: Path):
    info = log_info(path)
    mcap = path if path.is_file() else next(path.glob("*.mcap"))
    counts, lo, hi = _mcap_library_counts(mcap)
    assert info["format"] == "ros2" and _counts(info) == counts and (info["start_ns"], info["end_ns"]) == (lo, hi)
    assert info["topics"]["/scan"]["type"] == "sensor_msgs/msg/LaserScan"
    assert info["topics"]["/scan"]["messages"] == (4791 if "freiburg" in str(path) else 1265)


@real
@pytest.mark.parametrize("storage, compression", [("sqlite3", ""), ("sqlite3", "message"), ("sqlite3", "file"),
                                                  ("mcap", "message"), ("mcap", "file")])
def test_rosbag2_storages_and_compressions_give_the_same_figures(tmp_path: Path, storage: str, compression: str):
    want = log_info(DEMO_ROS2)
    stored = write_rosbag2_sqlite(DEMO_ROS2, tmp_path / "bag", storage=storage, compression=compression)
    for p in (tmp_path / "bag", stored) if not compression else (tmp_path / "bag",):
        info = log_info(p)
        assert _counts(info) == _counts(want) and (info["start_ns"], info["end_ns"]) == (want["start_ns"],
                                                                                       want["end_ns"])
        assert {t: v["type"] for t, v in info["topics"].items()} == {t: v["type"] for t, v in want["topics"].items()}
    assert info["read_from"] == ("its SQLite tables" if storage == "sqlite3" else "its summary")
    assert not list(tmp_path.glob("opal-rosbag2-*"))


@real
@pytest.mark.parametrize("name", ["demo_stationary_simple_environment.bag", "positive_1_sequence.bag",
                                  "positive_1_annotated.bag"])
def test_ros1_bags_from_their_index_against_a_walk(name: str, tmp_path: Path):
    from stages.readers.ros1 import BagWalk

    bag = REAL / "leg_tracker" / name
    info = log_info(bag)
    walk = [(c.topic, t) for c, t, _ in BagWalk(bag)]
    assert info["format"] == "ros1" and info["read_from"] == "its index"
    assert _counts(info) == Counter(t for t, _ in walk)
    assert (info["start_ns"], info["end_ns"]) == (min(t for _, t in walk), max(t for _, t in walk))
    cut = tmp_path / name
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size * 2 // 3])
    part = log_info(cut)
    assert part["read_from"].startswith("a walk of its messages: ")
    assert 0 < part["messages"] < info["messages"]


@real
@pytest.mark.parametrize("name, lasers", [("intel-corrected.log.gz", 910), ("freiburg-079-corrected.log.gz", 4791)])
def test_carmen_logs_against_a_plain_read(name: str, lasers: int):
    log = REAL / "carmen" / name
    info = log_info(log)
    lines = [ln.split() for ln in gzip.open(log, "rt")]
    kinds = Counter(t[0] for t in lines if t and not t[0].startswith("#"))
    assert info["format"] == "carmen" and _counts(info) == kinds and info["topics"]["FLASER"]["messages"] == lasers
    stamps = [float(t[-3]) for t in lines if t and t[0] in ("FLASER", "ODOM")]
    assert info["start_ns"] / 1e9 == pytest.approx(min(stamps), abs=1e-6)
    assert info["end_ns"] / 1e9 == pytest.approx(max(stamps), abs=1e-6)


@real
def test_a_gzip_log_damaged_past_its_head_is_read_to_the_damage(tmp_path: Path):
    """A flipped byte deep in intel's gzip stream makes zlib raise its own error (not EOFError or
    BadGzipFile), which gave a traceback: now the lines before it are counted, the damage said, as
    ingest does."""
    import zlib

    data = bytearray((REAL / "carmen" / "intel-corrected.log.gz").read_bytes())
    data[323735] ^= 0x55                                    # past the 64 KiB the format detection reads
    bad = tmp_path / "intel.log.gz"
    bad.write_bytes(bytes(data))
    with pytest.raises(zlib.error), gzip.open(bad, "rb") as fh:
        fh.read()
    info = log_info(bad)
    assert info["format"] == "carmen" and 0 < info["topics"]["FLASER"]["messages"] < 910
    assert info["read_from"] == "a walk of its lines: Error -3 while decompressing data: invalid code lengths set"
    shutil.copy(REAL / "carmen" / "intel-corrected.log.gz", tmp_path / "ok.log.gz")
    r = runner.invoke(app, ["inspect", str(tmp_path)])
    assert r.exit_code == 0 and len([ln for ln in r.output.splitlines() if "CARMEN log" in ln]) == 2, r.output


def test_a_folder_holds_logs_artifacts_and_documents(discovery_log: Path, discovery_scans: Path, tmp_path: Path):
    shutil.copy(discovery_log, tmp_path / "discovery.mcap")
    shutil.copy(discovery_scans, tmp_path / "scans.parquet")
    (tmp_path / "results.json").write_text('{"mota": 0.9, "met": true, "idf1": null, "scenario": "discovery", '
                                           '"perturbation": [0.1, 0.1]}')
    (tmp_path / "other.json").write_text('{"mota": 0.9}')         # JSON that is neither: passed over
    (tmp_path / "notes.txt").write_text("not a log")
    got = inspect_all([tmp_path])
    assert [(Path(d["path"]).name, d["kind"]) for d in got] == [("discovery.mcap", "log"),
                                                                 ("results.json", "document"),
                                                                 ("scans.parquet", "artifact")]
    assert got[1]["items"] == {"numbers": 1, "booleans": 1, "null": 1, "text": 1, "lists": 1}
    assert got[1]["params"] == {"perturbation": [0.1, 0.1], "scenario": "discovery"}
    r = runner.invoke(app, ["inspect", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert len(r.output.splitlines()) == 3            # a head line each
    r = runner.invoke(app, ["inspect", str(tmp_path / "results.json")])
    assert r.exit_code == 0 and r.output.splitlines() == [
        f"{tmp_path / 'results.json'}: evaluation figures (results.json), 93 B; numbers: 1, booleans: 1, null: 1, "
        "text: 1, lists: 1", "  params  perturbation = [0.1, 0.1]", '  params  scenario = "discovery"'], r.output
    # a results.json that is not flat (an object in it, or a list of lists) is no evaluation's: refused
    (tmp_path / "results.json").write_text('{"mota": {"seed1": 0.9}}')
    with pytest.raises(InputError, match="results.json: not an opal document"):
        inspect_path(tmp_path / "results.json")
    (tmp_path / "results.json").write_text('{"mota": [[0.9]]}')
    with pytest.raises(InputError, match="results.json: not an opal document"):
        inspect_path(tmp_path / "results.json")
    r = runner.invoke(app, ["inspect", str(tmp_path / "discovery.mcap")])
    assert r.exit_code == 0 and "  topic  /scan " in r.output and "360 messages, 12.03 Hz" in r.output


def test_what_is_not_a_log_is_a_one_line_error(tmp_path: Path):
    (tmp_path / "notes.txt").write_text("hello\n")
    with pytest.raises(InputError, match="not a log opal reads"):
        inspect_path(tmp_path / "notes.txt")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no artifacts, opal JSON documents or logs in this folder"):
        inspect_all([empty])
    r = runner.invoke(app, ["inspect", str(tmp_path / "notes.txt")])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and r.output.startswith(f"opal: error: {tmp_path}")
    r = runner.invoke(app, ["inspect", str(tmp_path / "nowhere.bag")])
    assert r.exit_code == 2 and r.output.strip() == f"opal: error: {tmp_path / 'nowhere.bag'}: no such file"


def test_a_damaged_file_does_not_hide_the_others(discovery_scans: Path, tmp_path: Path):
    """Each readable file is still described, the damaged one by its error in its place; exit 2 with a
    last line that counts them. One damaged file named alone is the one-line error it was."""
    for name in ("a.parquet", "c.parquet"):
        shutil.copy(discovery_scans, tmp_path / name)
    (tmp_path / "b.parquet").write_bytes(discovery_scans.read_bytes()[:3000])      # cut off: no footer
    got = inspect_all([tmp_path])
    assert [d["kind"] for d in got] == ["artifact", "error", "artifact"]
    assert got[1]["error"].startswith(f"{tmp_path / 'b.parquet'}: not a Parquet file")
    r = runner.invoke(app, ["inspect", str(tmp_path)])
    lines = r.output.splitlines()
    assert r.exit_code == 2 and len(lines) == 4, r.output
    assert lines[0].startswith(f"{tmp_path / 'a.parquet'}: scans") and lines[2].startswith(f"{tmp_path / 'c.parquet'}")
    assert lines[1] == got[1]["error"]
    assert lines[3] == f"opal: error: 1 of 3 files unreadable: {got[1]['error']}"
    r = runner.invoke(app, ["inspect", str(tmp_path / "a.parquet"), str(tmp_path / "b.parquet"), "--json"])
    assert r.exit_code == 2 and json.loads(r.output[:r.output.rindex("]") + 1])[1]["kind"] == "error"
    r = runner.invoke(app, ["inspect", str(tmp_path / "b.parquet")])
    assert r.exit_code == 2 and r.output == f"opal: error: {got[1]['error']}\n"


def test_an_unreadable_sub_folder_does_not_hide_the_others(discovery_scans: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch):
    """It is listed by its error in its place (it stopped the whole listing, naming a metadata.yaml
    inside it); the folder named itself unreadable is the one-line error."""
    for rel in ("a.parquet", "locked/x.parquet", "z/y.parquet"):
        (tmp_path / rel).parent.mkdir(exist_ok=True)
        shutil.copy(discovery_scans, tmp_path / rel)
    locked = tmp_path / "locked"
    iterdir = Path.iterdir

    def refuse(self: Path):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))
        return iterdir(self)

    monkeypatch.setattr(Path, "iterdir", refuse)     # as root, a mode of 000 would not stop the listing
    got = inspect_all([tmp_path])
    assert [(Path(d["path"]).relative_to(tmp_path).as_posix(), d["kind"]) for d in got] == [
        ("a.parquet", "artifact"), ("locked", "error"), ("z/y.parquet", "artifact")]
    assert got[1]["error"] == f"{locked}: cannot read this folder (Permission denied)"
    r = runner.invoke(app, ["inspect", str(tmp_path)])
    assert r.exit_code == 2 and r.output.splitlines()[-1] == f"opal: error: 1 of 3 files unreadable: {got[1]['error']}"
    with pytest.raises(InputError, match=r"locked: cannot read this folder \(Permission denied\)$"):
        inspect_all([locked])


def test_a_run_folder_is_listed_with_its_log_folders_but_not_its_manifests(discovery_scans: Path, tmp_path: Path):
    out = tmp_path / "run"
    (out / "log_a" / ".opal").mkdir(parents=True)
    shutil.copy(discovery_scans, out / "log_a" / "scans.parquet")
    shutil.copy(discovery_scans, out / "log_a" / ".opal" / "scans.parquet")      # hidden: passed over
    (out / "log_a" / ".opal" / "ingest.json").write_text('{"key": "k", "state": "done"}')
    shutil.copy(discovery_scans, out / "z.parquet")
    got = [Path(d["path"]).relative_to(out).as_posix() for d in inspect_all([out])]
    assert got == ["z.parquet", "log_a/scans.parquet"]                             # files, then sub-folders


def test_metadata_that_is_not_json_or_not_utf8_is_shown_not_dropped(tmp_path: Path) -> None:
    """An artifact whose opal:params another writer (or damage) made invalid JSON or invalid UTF-8:
    inspect shows the text, marked, and exits 0 (it crashed on the bytes, and dropped the text)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from stages.artifacts import declared_schema

    schema = declared_schema("tracks")
    good = pa.table({n: pa.array([1], pa.int64()) for n in schema.names}, schema=schema)
    for name, raw, shown in (("bin", b"\xff\xfe", '"\ufffd\ufffd"'), ("nj", b"{not json", '"{not json"')):
        f = tmp_path / f"{name}.parquet"
        pq.write_table(good.replace_schema_metadata({b"opal:artifact": b'"tracks"', b"opal:params": raw}), f)
        r = runner.invoke(app, ["inspect", str(f)])
        assert r.exit_code == 0 and "Traceback" not in r.output, r.output   # the declared schema: exit 0
        lines = r.output.splitlines()
        assert lines[0].endswith("schema as declared") and f"  params = {shown} (not a JSON object)" in lines, r.output
        # a table whose columns differ from the declared schema: the text still shown, then exit 2, saying why
        f = tmp_path / f"{name}_x.parquet"
        pq.write_table(pa.table({"x": [1]}).replace_schema_metadata({b"opal:artifact": b'"tracks"',
                                                                     b"opal:params": raw}), f)
        r = runner.invoke(app, ["inspect", str(f)])
        lines = r.output.splitlines()
        assert r.exit_code == 2 and "Traceback" not in r.output, r.output
        assert f"  params = {shown} (not a JSON object)" in lines, r.output
        assert lines[-1] == f"opal: error: {f}: columns differ from the declared tracks schema", r.output


def test_metadata_or_a_document_nested_too_deeply_is_no_traceback(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pa.table({"x": [1]})
    for name, raw in (("dict500", b'{"a":' * 500 + b"1" + b"}" * 500), ("list5000", b"[" * 5000 + b"]" * 5000)):
        f = tmp_path / f"{name}.parquet"
        pq.write_table(t.replace_schema_metadata({b"opal:artifact": b'"tracks"', b"opal:params": raw}), f)
        for args in (["inspect", str(f)], ["inspect", "--json", str(f)]):
            r = runner.invoke(app, args)
            assert "Traceback" not in r.output and "params" in r.output, (name, r.output)
            # the params are shown, and the table (one column x) still judged against the declared schema
            assert r.exit_code == 2 and r.output.endswith(f"opal: error: {f}: columns differ from the declared "
                                                          "tracks schema\n"), (name, r.output[-300:])
    deep = tmp_path / "deep.json"
    deep.write_text('{"format": "opal.actions/1", "x": ' + "[" * 5000 + "]" * 5000 + "}")
    r = runner.invoke(app, ["inspect", str(deep)])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "deep.json: JSON nested too deeply to read" in r.output
    nan = tmp_path / "nan.json"
    nan.write_text('{"format": "opal.actions/1", "actions": [], "x": NaN}')
    r = runner.invoke(app, ["inspect", str(nan)])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "nan.json: not JSON (a bare NaN" in r.output, r.output


def test_render_log_rates_and_log_relative_times():
    # a topic's mean rate only from three messages on (3 in 2 s: 1.50 Hz); times before 1980 are
    # log-relative seconds, later ones UTC dates
    d = {"kind": "log", "format_name": "CARMEN log", "path": "x.log", "bytes": 10, "messages": 5, "duration_s": 2.0,
         "start_ns": 5_000_000_000, "end_ns": 7_000_000_000, "read_from": "a read of the text",
         "topics": {"/a": {"type": "FLASER", "messages": 2}, "/b": {"type": "ODOM", "messages": 3}}}
    lines = render(d).splitlines()
    assert "over 2.0 s, 5.000 s to 7.000 s (from a read of the text)" in lines[0]
    assert lines[1].endswith("2 messages") and lines[2].endswith("3 messages, 1.50 Hz")
    d.update(start_ns=1_700_000_000 * 10**9, end_ns=1_700_000_002 * 10**9)
    assert "2023-11-14T22:13:20Z to 2023-11-14T22:13:22Z" in render(d, details=False)


def test_the_stages_overlays_are_named_as_overlays(discovery_scans: Path, tmp_path: Path):
    """individuate's and track's Foxglove overlays are MCAP files with no simulation record: inspect
    named them 'simulated MCAP log'."""
    import warnings

    from stages.individuate import individuate
    from stages.track import track, write_overlay

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        individuate(discovery_scans, tmp_path / "d", overlay=tmp_path / "ind.mcap")
        track(tmp_path / "d")
    write_overlay(tmp_path / "d", tmp_path / "trk.mcap")
    got = inspect_all([tmp_path / "ind.mcap", tmp_path / "trk.mcap"])
    names = {Path(d["path"]).name: d["format_name"] for d in got}
    assert names == {"ind.mcap": "opal individuate overlay (MCAP for Foxglove)",
                     "trk.mcap": "opal track overlay (MCAP for Foxglove)"}


# --- --verify: every byte read and checked ---------------------------------------------------------


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x40
    path.write_bytes(bytes(data))


def test_verify_finds_a_damaged_page_that_the_footer_does_not_show(tmp_path: Path):
    """A flipped bit in a float column of an uncompressed table decodes to another number with no
    error at all; opal's tables carry each page's CRC-32, which --verify checks."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from stages.artifacts import parquet_options

    t = pa.table({"x": np.arange(1000, dtype=np.float64)})
    p = tmp_path / "t.parquet"
    pq.write_table(t, p, **{**parquet_options(t.schema), "compression": "none"})
    col = pq.ParquetFile(p).metadata.row_group(0).column(0)
    _flip(p, col.data_page_offset + col.total_compressed_size // 2)
    assert pq.read_table(p)["x"].to_pylist() != t["x"].to_pylist()      # silently other numbers
    r = runner.invoke(app, ["inspect", str(p)])
    assert r.exit_code == 0, r.output                                   # the footer is intact
    r = runner.invoke(app, ["inspect", str(p), "--verify"])
    assert r.exit_code == 2 and r.output.startswith(f"opal: error: {p}: cannot read it after row 0 ("), r.output
    assert r.output.count("\n") == 1


def test_verify_reads_every_format_and_says_what_it_checked(discovery_log: Path, discovery_scans: Path,
                                                            tmp_path: Path):
    shutil.copy(discovery_scans, tmp_path / "scans.parquet")
    gz = tmp_path / "c.log.gz"
    gz.write_bytes(gzip.compress(b"ODOM 0 0 0 0 0 0 1.0 host 1.0\n"))
    recs = inspect_all([discovery_log, tmp_path / "scans.parquet", gz], verify=True)
    n = log_info(discovery_log)["messages"]
    assert [r["verified"] for r in recs] == [
        f"every chunk's CRC checked ({n:,} messages)",
        f"every page read, CRCs checked where written ({recs[1]['rows']:,} rows)",
        "decompressed to the end (30 B, CRC-32 checked)"]
    assert "\n  verified  every chunk's CRC checked" in render(recs[0], details=False)
    # a chunk of the log damaged: its CRC (or its zstd frame) says so, the summary does not
    bad = tmp_path / "bad.mcap"
    shutil.copy(discovery_log, bad)
    _flip(bad, bad.stat().st_size // 3)
    assert inspect_all([bad])[0]["kind"] == "log"
    rec = inspect_all([bad], verify=True)[0]
    assert rec["kind"] == "error" and rec["error"].startswith(f"{bad}: damaged ("), rec
    # cut in half: said so (the mcap library's own error read "HEADER record has length 159...")
    half = tmp_path / "half.mcap"
    half.write_bytes(discovery_log.read_bytes()[: discovery_log.stat().st_size // 2])
    err = inspect_all([half], verify=True)[0]["error"]
    assert re.fullmatch(rf"{re.escape(str(half))}: damaged \((chunk )?record at byte \d+ (runs past the end of the "
                        r"file|is cut off)\)", err), err
    # a plain CARMEN log: whole, and cut inside its last line (which passed as "nothing to check")
    plain = tmp_path / "c.log"
    plain.write_bytes(b"ODOM 0 0 0 0 0 0 1.0 host 1.0\n" * 3)
    assert inspect_all([plain], verify=True)[0]["verified"] == ("nothing to check (no checksums in this format; "
                                                                "its last line ends)")
    plain.write_bytes(plain.read_bytes()[:-7])
    assert inspect_all([plain], verify=True)[0]["error"] == f"{plain}: cut off (its last line has no line end)"
    # a gzip CARMEN log cut short of its end: its CRC and length are gone
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(gzip.compress(b"ODOM 0 0 0 0 0 0 1.0 host 1.0\n" * 2000)[:-6])
    assert inspect_all([cut], verify=True)[0]["kind"] == "error"
    # zstd frames (a rosbag2 file compressed whole): whole, two of them; then cut inside the second,
    # which zstandard's stream reader passed over without a word
    import zstandard

    from stages.inspect import check_content

    c = zstandard.ZstdCompressor(write_checksum=True)
    z = tmp_path / "x.mcap.zstd"
    data = c.compress(b"a" * 20_000) + c.compress(b"b" * 30_000)
    z.write_bytes(data)
    assert check_content(z) == "decompressed to the end (50.0 kB)"
    z.write_bytes(data[:-10])
    with pytest.raises(InputError, match="cut off inside a zstd frame"):
        check_content(z)


@real
def test_verify_on_the_real_logs():
    recs = inspect_all([REAL / "leg_tracker" / "positive_1_sequence.bag", FREIBURG_ROS2], verify=True)
    assert recs[0]["verified"] == "every message read (400 messages; the format has no checksums)"
    assert recs[1]["verified"] == ("freiburg-079.mcap: every chunk's CRC checked (14,374 messages); "
                                   "metadata.yaml: nothing to check (no checksums in this format)")


def test_verify_runs_sqlites_integrity_check_on_a_db3(tmp_path: Path):
    """A rosbag2 .db3 whose index page is damaged still reads (every row is there) but fails
    PRAGMA integrity_check: --verify says so, naming the file."""
    p = tmp_path / "bag_0.db3"
    db = sqlite3.connect(p)
    db.execute("create table messages(id integer primary key, topic_id integer, timestamp integer, data blob)")
    db.execute("create index ts on messages(timestamp)")
    db.executemany("insert into messages(topic_id, timestamp, data) values (1, ?, ?)",
                   [(i * 1000, bytes(20)) for i in range(200)])
    db.commit()
    root = db.execute("select rootpage from sqlite_master where name = 'ts'").fetchone()[0]
    page = db.execute("pragma page_size").fetchone()[0]
    db.close()
    assert check_content(p) == "SQLite integrity check ok"
    data = bytearray(p.read_bytes())
    data[(root - 1) * page + page - 5] ^= 0x55          # a key in the index's b-tree page
    p.write_bytes(bytes(data))
    with sqlite3.connect(p) as db:                      # (it still reads)
        assert db.execute("select count(*) from messages").fetchone() == (200,)
    with pytest.raises(InputError, match=r"bag_0\.db3: SQLite integrity check failed \(row \d+ missing from index ts"):
        check_content(p)


def test_temporary_files_a_killed_run_left_are_said(discovery_scans: Path, tmp_path: Path):
    """A run killed outright leaves `.NAME.XXXX.tmp` beside its outputs, which no later run removes;
    inspect listed the folder as if whole (R19)."""
    import warnings

    shutil.copy(discovery_scans, tmp_path / "scans.parquet")
    (tmp_path / ".scans.parquet.k3j2h1g0.tmp").write_bytes(b"x" * 2000)
    (tmp_path / "sub").mkdir()
    shutil.copy(discovery_scans, tmp_path / "sub" / "scans.parquet")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = inspect_all([tmp_path])
    assert [d["kind"] for d in got] == ["artifact", "artifact"]
    said = [str(w.message) for w in caught]
    assert said == [f"{tmp_path}: 1 temporary file of opal's left beside the outputs: .scans.parquet.k3j2h1g0.tmp "
                    "(2.0 kB); a run killed outright leaves them (the outputs beside them are the earlier ones), "
                    "unless one is writing them now: remove them"], said
