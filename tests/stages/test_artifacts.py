"""The artifact registry and ``describe`` (what ``opal inspect`` prints): round trips through written
artifacts, the schema check against the declared schema, and the bad-input paths."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stages.artifacts import (ARTIFACTS, artifact_id, declared_schema, describe, render_description, type_name,
                             write_table)
from opal_cli.interrupts import signals_raised_between_imports
from stages.errors import InputError, OutputError
from stages.inspect import inspect_all
from stages.track import TRACKS_SCHEMA
from tests.handlers import default_handlers


def _tracks(path: Path, **kw) -> Path:
    t = pa.table({"tracker_id": [1, 1, 2], "snapshot_id": [10, 11, 12], "scan_index": [0, 1, 1],
                  "time_ns": [0, 83_000_000, 83_000_000]})
    return write_table(t, path, TRACKS_SCHEMA, "tracks", **kw)


def test_every_declared_artifact_has_a_schema():
    for name in ARTIFACTS:
        schema = declared_schema(name)
        assert isinstance(schema, pa.Schema) and len(schema) > 0, name


def test_writing_an_undeclared_artifact_is_refused(tmp_path: Path):
    with pytest.raises(ValueError, match="'trakcs' is not declared"):
        write_table(pa.table({"tracker_id": [1]}), tmp_path / "x.parquet", TRACKS_SCHEMA, "trakcs")
    assert not (tmp_path / "x.parquet").exists()


def test_describe_round_trips_what_was_written(tmp_path: Path):
    p = _tracks(tmp_path / "tracks.parquet", params={"delta_T": 1.0, "grid": {"resolution": 0.1}},
                source={"snapshots": "s.parquet"}, extra={"counts": {"trackers": 2}})
    d = describe(p)
    assert d["artifact"] == "tracks" and d["rows"] == 3 and d["row_groups"] == 1
    assert d["bytes"] == p.stat().st_size
    assert d["columns"] == {f.name: type_name(f.type) for f in TRACKS_SCHEMA} == {
        "tracker_id": "int64", "snapshot_id": "int64", "scan_index": "int64", "time_ns": "int64"}
    assert d["schema_check"] == "as declared" and d["schema_problems"] == []
    assert d["params"] == {"delta_T": 1.0, "grid": {"resolution": 0.1}}
    assert d["source"] == {"snapshots": "s.parquet"} and d["metadata"] == {"counts": {"trackers": 2}}
    assert d["id"] == artifact_id("tracks", {"delta_T": 1.0, "grid": {"resolution": 0.1}}, {"snapshots": "s.parquet"})
    text = render_description(d).splitlines()
    size = p.stat().st_size
    assert 1000 <= size < 1_000_000       # the size is written in kB then
    assert text[0] == (f"{p}: tracks (opal {d['opal_version']}), 3 rows in 1 row group, {size / 1e3:.1f} kB; "
                       "schema as declared")
    assert "  column  tracker_id   int64" in text
    assert '  params  grid.resolution = 0.1' in text and '  source  snapshots = "s.parquet"' in text
    assert "  metadata  counts.trackers = 2" in text
    assert render_description(d, details=False) == text[0]
    # a long list (a models table's 481 skipped groups were one line of 60 kB): its first items and length
    d["metadata"] = {"skipped": [[k, "why"] for k in range(20)], "few": [1, 2]}
    text = render_description(d).splitlines()
    assert '  metadata  few = [1, 2]' in text
    assert ('  metadata  skipped = [[0, "why"], [1, "why"], [2, "why"], [3, "why"], [4, "why"], [5, "why"], '
            '[6, "why"], [7, "why"], … 12 more] (20 items)') in text


def test_a_file_that_differs_from_its_declared_schema_is_named(tmp_path: Path):
    t = pa.table({"tracker_id": pa.array([1], pa.int32()), "snapshot_id": [2], "scan_index": [0], "extra": [1.5]})
    t = t.replace_schema_metadata({b"opal:artifact": b"tracks", b"opal:version": b"0.1.0"})
    p = tmp_path / "tracks.parquet"
    pq.write_table(t, p)
    d = describe(p)
    assert d["schema_check"] == "differs"
    assert d["schema_problems"] == ["missing time_ns", "type of tracker_id (int32, expected int64)",
                                    "undeclared column extra"]
    assert render_description(d, details=False).endswith(
        "schema differs: missing time_ns; type of tracker_id (int32, expected int64); undeclared column extra")


def test_parquet_without_opal_metadata_and_unknown_artifacts(tmp_path: Path):
    pq.write_table(pa.table({"x": [1, 2]}), tmp_path / "plain.parquet")
    d = describe(tmp_path / "plain.parquet")
    assert d["artifact"] is None and d["schema_check"] == "no opal metadata" and d["rows"] == 2
    head = render_description(d, details=False)
    assert head.startswith(f"{tmp_path / 'plain.parquet'}: not an opal artifact, 2 rows in 1 row group")
    pq.write_table(pa.table({"x": [1]}).replace_schema_metadata({b"opal:artifact": b"future"}), tmp_path / "f.parquet")
    assert describe(tmp_path / "f.parquet")["schema_check"] == "not declared"


def test_a_folder_lists_its_artifacts_and_opal_documents(tmp_path: Path):
    _tracks(tmp_path / "tracks.parquet")
    (tmp_path / "actions.json").write_text(json.dumps(
        {"format": "opal.actions/1", "opal_version": "0.1.0", "params": {"min_gain": 0.01}, "source": {},
         "actions": [{}, {}]}))
    (tmp_path / "results.json").write_text(json.dumps({"mota": 0.9}))     # an evaluation's figures
    (tmp_path / "other.json").write_text(json.dumps({"mota": 0.9}))       # neither: passed over
    (tmp_path / "notes.txt").write_text("not an artifact")
    got = inspect_all([tmp_path])
    assert [Path(d["path"]).name for d in got] == ["actions.json", "results.json", "tracks.parquet"]
    assert got[1]["artifact"] == "evaluation figures (results.json)" and got[1]["items"]["numbers"] == 1
    assert got[0]["artifact"] == "opal.actions/1" and got[0]["items"] == {"actions": 2}
    assert render_description(got[0], details=False).endswith("; actions: 2")


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("{not json", "not JSON"),
    (json.dumps({"mota": 1.0}), 'not an opal document'),
])
def test_bad_input_is_an_error_naming_the_file(tmp_path: Path, content, message):
    p = tmp_path / "doc.json"
    if content is not None:
        p.write_text(content)
    with pytest.raises(InputError, match=message) as err:
        describe(p)
    assert str(err.value).startswith(f"{p}: ")


def test_bad_folders_and_non_parquet_files(tmp_path: Path):
    (tmp_path / "x.parquet").write_text("not parquet")
    with pytest.raises(InputError, match=f"{tmp_path / 'x.parquet'}: not a Parquet file"):
        describe(tmp_path / "x.parquet")
    # in a folder it is listed by its error (test_inspect: the others are still described)
    assert [d["kind"] for d in inspect_all([tmp_path])] == ["error"]


def test_new_files_removed_on_failure_touches_only_the_paths_it_owns(tmp_path) -> None:
    from stages.artifacts import new_files_removed_on_failure

    old = tmp_path / "work" / "old.parquet"
    old.parent.mkdir()
    old.write_text("earlier")
    owned = [tmp_path / "log.mcap", tmp_path / "work", tmp_path / "report"]
    with pytest.raises(RuntimeError, match="step 3 failed"):
        with new_files_removed_on_failure(owned):
            (tmp_path / "log.mcap").write_text("new")
            (tmp_path / "work" / "new.parquet").write_text("new")
            (tmp_path / "report" / "sec").mkdir(parents=True)
            (tmp_path / "report" / "sec" / "r.md").write_text("new")
            (tmp_path / "neighbour.txt").write_text("someone else's")
            raise RuntimeError("step 3 failed")
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == [
        "neighbour.txt", "work", "work/old.parquet"]
    with new_files_removed_on_failure(owned):        # success: everything stays
        (tmp_path / "log.mcap").write_text("new")
    assert (tmp_path / "log.mcap").read_text() == "new"


def test_earlier_outputs_come_back_whole_when_a_forced_rerun_is_cut_off(tmp_path: Path) -> None:
    """`opal demo --force` interrupted after its first steps left the new log and snapshots beside the
    earlier tracks and report (R19): now the earlier set comes back whole; a success replaces it."""
    from stages.artifacts import earlier_outputs_kept_on_failure

    def tree() -> dict[str, str]:
        return {str(p.relative_to(tmp_path)): p.read_text() for p in sorted(tmp_path.rglob("*")) if p.is_file()}

    (tmp_path / "log.mcap").write_text("old log")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "snapshots.parquet").write_text("old snapshots")
    (tmp_path / "work" / "tracks.parquet").write_text("old tracks")
    (tmp_path / "neighbour.txt").write_text("someone else's")
    earlier = tree()
    owned = [tmp_path / "log.mcap", tmp_path / "work", tmp_path / "report"]
    with pytest.raises(KeyboardInterrupt):
        with earlier_outputs_kept_on_failure(owned):
            assert not (tmp_path / "work").exists()          # set aside while the steps run
            (tmp_path / "log.mcap").write_text("new log")
            (tmp_path / "work").mkdir()
            (tmp_path / "work" / "snapshots.parquet").write_text("new snapshots")
            (tmp_path / "report").mkdir()
            raise KeyboardInterrupt
    assert tree() == earlier and not (tmp_path / "report").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap", "neighbour.txt", "work"]
    (tmp_path / "work" / "notes").mkdir()
    (tmp_path / "work" / "notes" / "mine.txt").write_text("a user's notes")
    with earlier_outputs_kept_on_failure(owned):
        (tmp_path / "log.mcap").write_text("new log")
        (tmp_path / "work").mkdir()
        (tmp_path / "work" / "snapshots.parquet").write_text("new snapshots")
    # what the block wrote replaces the earlier; what it did not write (the earlier tracks, a user's
    # notes) is as it was (R21: a succeeding demo deleted every file of its folders it had not written)
    assert tree() == {"log.mcap": "new log", "neighbour.txt": "someone else's",
                      "work/notes/mine.txt": "a user's notes", "work/snapshots.parquet": "new snapshots",
                      "work/tracks.parquet": "old tracks"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap", "neighbour.txt", "work"]


def test_atomic_path_replaces_only_on_success_and_leaves_no_temporary(tmp_path: Path) -> None:
    from stages.artifacts import atomic_path

    dest = tmp_path / "out.bin"
    dest.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            assert tmp.parent == tmp_path and tmp != dest
            tmp.write_bytes(b"half")
            raise RuntimeError("the writer failed")
    assert dest.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with atomic_path(dest) as tmp:
        tmp.write_bytes(b"new")
        assert dest.read_bytes() == b"old"                             # not in place until the block ends
    assert dest.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_outputs_renamed_together_are_all_new_or_all_old(tmp_path: Path) -> None:
    """Two outputs of one command: the first is not in place when its own block ends but when the group's
    does; an interrupt while the second is written leaves both earlier files (a new first beside an old
    second, before) and no temporary file."""
    from stages.artifacts import atomic_path, renamed_together

    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"old a")
    b.write_bytes(b"old b")
    with pytest.raises(KeyboardInterrupt):
        with renamed_together():
            with atomic_path(a) as tmp:
                tmp.write_bytes(b"new a")
            assert a.read_bytes() == b"old a"
            with atomic_path(b) as tmp:
                tmp.write_bytes(b"half")
                raise KeyboardInterrupt
    assert (a.read_bytes(), b.read_bytes()) == (b"old a", b"old b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin"]
    with renamed_together():
        for p, text in ((a, b"new a"), (b, b"new b")):
            with atomic_path(p) as tmp:
                tmp.write_bytes(text)
        assert a.read_bytes() == b"old a"
    assert (a.read_bytes(), b.read_bytes()) == (b"new a", b"new b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin"]


def test_an_interrupted_track_keeps_the_earlier_pair(discovery_scans: Path, tmp_path: Path, monkeypatch) -> None:
    """opal track --force over an earlier result, interrupted while it writes track_relations.parquet: the
    earlier tracks.parquet stays beside it (it used to be replaced already)."""
    import shutil

    import stages.artifacts as art
    from stages.individuate import individuate
    from stages.track import track

    d = tmp_path / "d"
    d.mkdir()
    shutil.copy(discovery_scans, d / "scans.parquet")
    individuate(d / "scans.parquet", d)
    track(d)
    before = {n: (d / n).read_bytes() for n in ("tracks.parquet", "track_relations.parquet")}
    real = art.pq.write_table

    def cut(table, where, **kw):
        if ".track_relations.parquet." in str(where):
            raise KeyboardInterrupt
        return real(table, where, **kw)

    monkeypatch.setattr(art.pq, "write_table", cut)
    from stages.discovery_params import DiscoveryParams

    with pytest.raises(KeyboardInterrupt):
        track(d, DiscoveryParams(delta_T=0.9), force=True)
    assert {n: (d / n).read_bytes() for n in before} == before
    assert not list(d.glob(".*.tmp"))


def test_written_columns_are_cast_to_the_declared_types(tmp_path: Path) -> None:
    t = pa.table({n: pa.array([1, 2], pa.int32()) for n in ("tracker_id", "snapshot_id", "scan_index", "time_ns")})
    p = write_table(t, tmp_path / "tracks.parquet", TRACKS_SCHEMA, "tracks")
    assert pq.read_schema(p).remove_metadata().equals(TRACKS_SCHEMA.remove_metadata())
    assert describe(p)["schema_check"] == "as declared"


def test_results_json_writes_nan_and_inf_as_null(tmp_path: Path) -> None:
    from stages.artifacts import strict_json, write_results_json

    p = tmp_path / "results.json"
    write_results_json(p, {"a": float("nan"), "b": float("inf"), "c": 1.5, "d": "x"})
    assert strict_json(p.read_text()) == {"a": None, "b": None, "c": 1.5, "d": "x"}
    # a nested object's entries become dotted keys: the file stays flat
    write_results_json(p, {"params.align": {"bound_margin": 7, "lm": {"tol": 1e-6}}, "n": 2})
    assert strict_json(p.read_text()) == {"params.align.bound_margin": 7, "params.align.lm.tol": 1e-6, "n": 2}
    # and a list (the shapes section's eval.perturbation was one) is one string: every value a scalar
    write_results_json(p, {"eval": {"perturbation": (0.1, 0.1, 0.1)}})
    assert strict_json(p.read_text()) == {"eval.perturbation": "0.1,0.1,0.1"}


def test_outputs_are_compared_once_resolved_and_must_be_writable(tmp_path: Path) -> None:
    from stages.artifacts import check_distinct, check_writable
    from stages.errors import OutputError

    (tmp_path / "sub").mkdir()
    with pytest.raises(OutputError, match="is an input of this command"):     # the same file, spelled otherwise
        check_distinct([tmp_path / "sub" / ".." / "in.mcap"], [tmp_path / "in.mcap"])
    with pytest.raises(OutputError, match="is given for two of this command's outputs"):
        check_distinct([tmp_path / "o.parquet", tmp_path / "sub" / ".." / "o.parquet"])
    with pytest.raises(OutputError, match="/proc/opal-o.parquet: cannot write there"):   # no file can be made in /proc
        check_writable(Path("/proc") / "opal-o.parquet", force=False)


def _wait_for_signal(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(0.01)


@default_handlers
def test_a_signal_during_the_renames_lets_all_of_them_finish(tmp_path: Path, monkeypatch):
    import stages.artifacts as art

    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"old")
    b.write_bytes(b"old")
    real = os.replace

    def replace(src, dst):
        real(src, dst)
        if Path(dst).name == "a.bin":        # Ctrl-C between the first rename and the second
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)

    monkeypatch.setattr(art.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        with signals_raised_between_imports():
            with art.renamed_together():
                for p in (a, b):
                    with art.atomic_path(p) as tmp:
                        tmp.write_bytes(b"new")
            _wait_for_signal(2.0)
    assert (a.read_bytes(), b.read_bytes()) == (b"new", b"new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin"]


def test_a_folder_that_a_file_blocks_is_said_so(tmp_path: Path) -> None:
    """'cannot create folder (File exists)' (or 'Not a directory' for a file among its parents) named
    neither the file nor the problem plainly."""
    from stages.artifacts import make_folder
    from stages.errors import OutputError

    f = tmp_path / "index.md"
    f.write_text("x")
    with pytest.raises(OutputError, match=rf"^{f}: cannot create folder \(a file is there\)$"):
        make_folder(f)
    with pytest.raises(OutputError, match=rf"^{f / 'x'}: cannot create folder \(a file is there: {f}\)$"):
        make_folder(f / "x")


def test_a_device_or_pipe_is_never_overwritten(tmp_path: Path):
    from stages.artifacts import check_destination

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for force in (False, True):            # --force overwrites earlier results; a pipe is not one
        with pytest.raises(OutputError, match=r"fifo: is not a regular file \(a device, pipe or socket\)"):
            check_destination(fifo, force)
    assert fifo.exists() and not fifo.is_file()


def test_a_full_disk_is_said_naming_the_file_and_leaves_no_temporary_file(tmp_path: Path, monkeypatch):
    import errno

    from stages.artifacts import TableWriter, atomic_path, write_failure

    # pyarrow's OSError carries the errno only in its text
    assert write_failure(OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")) == \
        "No space left on device"
    assert write_failure(OSError(errno.EDQUOT, "quota")) == os.strerror(errno.EDQUOT)
    assert write_failure(OSError(errno.ENOENT, "gone")) is None and write_failure(ValueError("x")) is None
    dest = tmp_path / "a.json"
    with pytest.raises(OutputError, match=r"a.json: cannot write \(No space left on device\)"):
        with atomic_path(dest) as tmp:
            tmp.write_text("{")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert list(tmp_path.iterdir()) == []
    # a Parquet footer that cannot be written: the temporary file goes at once (it went only when the
    # generator was collected, after the command had kept the folder it made, then empty)
    w = TableWriter(tmp_path / "t.parquet", TRACKS_SCHEMA, "tracks")
    w.__enter__()
    w.write({name: [1, 2] for name in TRACKS_SCHEMA.names})
    real_close = w._writer.close

    def full() -> None:
        real_close()
        raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(w._writer, "close", full)
    with pytest.raises(OutputError, match=r"t.parquet: cannot write \(No space left on device\)"):
        w.__exit__(None, None, None)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_foxglove_write_is_raised_as_its_os_error():
    import errno
    import logging

    from stages.mcap_io import close_foxglove

    class Failed:
        closed = False

        def close(self) -> None:
            self.closed = True
            raise RuntimeError("FoxgloveError: MCAP error: attempted another write after a write method failed")

    sink = logging.getLogger("foxglove.log_sink_set")
    seen: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: seen.append(r.getMessage())        # type: ignore[method-assign]
    sink.addHandler(handler)
    try:
        sink.warning('error logging message: McapError(Io(Os { code: 28, kind: StorageFull, message: "No space" }))')
        sink.warning("error logging message: McapError(AttemptedWriteAfterFailure)")
        sink.warning("something else the SDK says")
    finally:
        sink.removeHandler(handler)
    assert seen == ["something else the SDK says"]               # one line per message kept off stderr
    w = Failed()
    with pytest.raises(OSError) as err:
        close_foxglove(w, last=lambda: None)
    assert err.value.errno == errno.ENOSPC and w.closed
    with pytest.raises(RuntimeError, match="attempted another write"):     # no cause seen: the SDK's error
        close_foxglove(Failed())


def test_a_damaged_page_is_refused_not_read_as_other_numbers(tmp_path: Path):
    from stages.artifacts import read_parquet, read_table

    p = tmp_path / "tracks.parquet"
    n = 5000
    write_table(pa.table({name: pa.array(range(n), pa.int64()) for name in TRACKS_SCHEMA.names}),
                p, TRACKS_SCHEMA, "tracks")
    b = bytearray(p.read_bytes())
    first = pq.ParquetFile(p).metadata.row_group(0).column(0)
    b[first.data_page_offset + first.total_compressed_size // 2] ^= 0xFF        # inside the first data page
    p.write_bytes(bytes(b))
    # the page's checksum is checked before it is decompressed: a flip that still decompressed was read
    # as other numbers (a scan table's time_ns, in the review), one that does not gave zstd's error
    with pytest.raises(InputError, match=r"tracks.parquet: cannot read \(.*CRC checksum verification failed"):
        read_table(p, TRACKS_SCHEMA, "tracks")
    with pytest.raises(OSError, match="CRC checksum verification failed"):
        read_parquet(p)


def test_an_artifact_from_an_earlier_opal_is_told_apart_from_another_table(tmp_path: Path):
    """A tracks table that lacks a column its schema now has (an earlier opal's) is said to be one,
    with what to do; a table some other program wrote is only said to miss the columns."""
    from stages.artifacts import read_table

    old = pa.schema([f for f in TRACKS_SCHEMA if f.name != "time_ns"])
    p = tmp_path / "tracks.parquet"
    write_table(pa.table({f.name: pa.array([1], f.type) for f in old}), p, old, "tracks")
    with pytest.raises(InputError, match=r"missing column\(s\) time_ns \(a tracks table from an earlier opal, "
                                         r"whose tracks tables lack them: make it again with this one\); expected"):
        read_table(p, TRACKS_SCHEMA, "tracks")
    q = tmp_path / "other.parquet"
    pq.write_table(pa.table({f.name: pa.array([1], f.type) for f in old}), q)
    with pytest.raises(InputError) as err:
        read_table(q, TRACKS_SCHEMA, "tracks")
    assert "missing column(s) time_ns; expected" in str(err.value) and "earlier opal" not in str(err.value)


def test_check_destination_refuses_an_existing_file_without_force_and_a_folder_always(tmp_path: Path):
    from stages.artifacts import check_destination
    from stages.errors import OutputError

    f = tmp_path / "x.parquet"
    f.write_bytes(b"old")
    with pytest.raises(OutputError, match=r"x\.parquet: already exists"):
        check_destination(f, force=False)
    assert check_destination(f, force=True) == f and f.read_bytes() == b"old"   # checked, not yet replaced
    with pytest.raises(OutputError, match="is a folder"):
        check_destination(tmp_path, force=True)


def test_counts_agree_with_their_nouns():
    from stages.artifacts import count_text, of_text

    assert [count_text(n, "log") for n in (0, 1, 2, 1234)] == ["0 logs", "1 log", "2 logs", "1,234 logs"]
    assert of_text(0, 1, "log") == "0 of 1 log" and of_text(1, 3, "log") == "1 of 3 logs"
