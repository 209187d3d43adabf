"""The stage graph and its runner: order, cache hits and misses, resume, pool and Dask alike."""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages import pipeline as pl
from stages.errors import InputError, OutputError, ParameterError
from stages.heap import lifts_here

runner = CliRunner()


@pytest.fixture(scope="module")
def logs(discovery_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of two logs: 30 s of discovery and 60 s of babbling (40 s held too few steps for an action)."""
    from simulator.scenario import simulate

    d = tmp_path_factory.mktemp("fleet")
    shutil.copy(discovery_log, d / "a_discovery.mcap")
    simulate("babbling", 2, d / "b_babbling.mcap", duration=60.0)
    return d


@pytest.fixture(scope="module")
def done(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of a complete serial run over ``logs``."""
    out = tmp_path_factory.mktemp("run") / "out"
    rep = pl.run_pipeline([logs], out, distances=True)
    assert not rep.failed, [r.error for r in rep.failed]
    return out


def _copy(done: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(done, out)
    return out


def _ran(rep: pl.RunReport) -> dict[str, set[str]]:
    d = {Path(r.folder).name: {n for n, _ in r.ran} for r in rep.logs}
    d["fleet"] = {n.split()[0] for n, s in rep.fleet if s == "ran"}
    return d


def test_graph_order_makes_every_input_before_it_is_read():
    order = pl.graph_order()
    assert order[:5] == ["ingest", "individuate", "track", "shapes", "models"]
    assert order.index("percepts") > order.index("track")
    assert order[-3:] == ["classify", "learn-actions", "distances"]
    prod = pl.producers()
    for s in pl.LOG_STAGES:
        for i in s.inputs:
            assert i == "log" or order.index(prod[i]) < order.index(s.name)


def test_stage_keys_depend_on_what_a_stage_reads_only():
    p = pl.load_run_params()
    q = pl.load_run_params(overrides={"discovery": {"delta_T": 0.8}})
    ind, trk = pl.stage("individuate"), pl.stage("track")
    assert ind.params_used(p) == ind.params_used(q)  # δ_T is tracking's
    assert trk.params_used(p) != trk.params_used(q)
    assert pl.stage_key("x", {"a": 1}, {"i": "k"}) != pl.stage_key("x", {"a": 2}, {"i": "k"})
    assert pl.stage_key("x", {"a": 1}, {"i": "k"}) != pl.stage_key("x", {"a": 1}, {"i": "j"})


def test_a_stage_revision_changes_its_key_and_only_its_key(monkeypatch):
    before = {n: pl.stage_key(n, {"a": 1}, {"i": "k"}) for n in ("ingest", "track")}
    monkeypatch.setitem(pl.STAGE_REVISIONS, "ingest", pl.STAGE_REVISIONS["ingest"] + 1)
    assert pl.stage_key("ingest", {"a": 1}, {"i": "k"}) != before["ingest"]
    assert pl.stage_key("track", {"a": 1}, {"i": "k"}) == before["track"]


def test_a_change_of_the_stages_code_changes_every_key(tmp_path: Path, monkeypatch):
    """A stage's output changed with its code, but its key did not (every commit is opal 0.1.0): a
    cache made before was reused. The key holds a digest of the stages package's source."""
    before = pl.stage_key("track", {"a": 1}, {"i": "k"})
    assert pl.code_digest() == pl.code_digest.__wrapped__()      # the package's own source, read once
    monkeypatch.setattr(pl, "code_digest", lambda: "other code")
    assert pl.stage_key("track", {"a": 1}, {"i": "k"}) != before


def test_complete_run_writes_every_artifact_and_rerun_does_nothing(done: Path, logs: Path):
    for name in ("scans", "grid", "snapshots", "labels", "tracks", "track_relations", "shapes", "models",
                 "classes", "assignments"):
        assert (done / "a_discovery" / pl.FILES[name]).exists(), name
    assert (done / "b_babbling" / "percepts.parquet").exists()
    assert not (done / "a_discovery" / "percepts.parquet").exists()  # not a babbling log
    assert (done / "classes.parquet").exists() and (done / "actions.json").exists()

    models = sum(pq.read_metadata(done / f / "models.parquet").num_rows for f in ("a_discovery", "b_babbling"))
    dist = pq.read_table(done / "shape_distances.parquet")
    assert dist.num_rows == models * (models - 1) // 2 and models >= 2
    assert (dist["f_c"].to_numpy() >= 0).all()
    t0 = time.perf_counter()
    rep = pl.run_pipeline([logs], done, distances=True)
    assert rep.work_done == 0 and time.perf_counter() - t0 < 2.0
    assert all(s == "cached" for _, s in rep.fleet)


def test_a_changed_parameter_reruns_only_the_stages_downstream_of_it(done: Path, logs: Path, tmp_path: Path):
    out = _copy(done, tmp_path)
    rep = pl.run_pipeline([logs], out, pl.load_run_params(overrides={"discovery": {"delta_T": 0.9}}))
    ran = _ran(rep)
    assert ran["a_discovery"] == {"track", "shapes", "models"}
    assert ran["b_babbling"] == {"track", "shapes", "models", "percepts"}
    for r in rep.logs:      # each stage's seconds are those its manifest records
        for name, seconds in r.ran:
            assert pl.read_manifest(Path(r.folder), name)["seconds"] == round(seconds, 3) > 0, (r.folder, name)
    assert ran["fleet"] == {"classify", "classes", "learn-actions"}
    # a shape parameter: shapes and the class set, nothing upstream, not the structural models
    rep = pl.run_pipeline([logs], out, pl.load_run_params(overrides={"discovery": {"delta_T": 0.9},
                                                                     "shapes": {"delta_C": 0.3}}))
    ran = _ran(rep)
    assert ran["a_discovery"] == {"shapes"} and ran["b_babbling"] == {"shapes"}
    assert ran["fleet"] == {"classify", "classes"}
    # an artifact changed by hand is made again, and what reads it
    (out / "a_discovery" / "tracks.parquet").unlink()
    ran = _ran(pl.run_pipeline([logs], out, pl.load_run_params(overrides={"discovery": {"delta_T": 0.9},
                                                                          "shapes": {"delta_C": 0.3}})))
    assert ran["a_discovery"] == {"track", "shapes", "models"} and ran["b_babbling"] == set()


def test_ros_only_filter_fields_do_not_count_in_a_simulated_logs_percepts_key(done: Path, logs: Path,
                                                                             tmp_path: Path):
    """A simulated log's commands are ``/cmd`` and its trials numbered: ``command_topic`` and
    ``trial_gap_s`` change nothing there, so they neither change its percepts key nor rerun it."""
    out = _copy(done, tmp_path)
    other = pl.load_run_params(overrides={"filters": {"command_topic": "/cmd_vel", "trial_gap_s": 9.0}})
    perc = pl.stage("percepts")
    assert perc.params_used(other, logs / "b_babbling.mcap") == perc.params_used(pl.load_run_params(),
                                                                                 logs / "b_babbling.mcap")
    assert perc.params_used(other) != perc.params_used(pl.load_run_params())   # a ROS log reads them
    rep = pl.run_pipeline([logs], out, other)
    assert rep.work_done == 0, _ran(rep)
    ran = _ran(pl.run_pipeline([logs], out, pl.load_run_params(overrides={"filters": {"step_s": 2.0}})))
    assert ran["b_babbling"] == {"percepts"} and ran["a_discovery"] == set()


def test_every_stage_and_fleet_step_runs_with_a_reusable_heap(done: Path, logs: Path, tmp_path: Path,
                                                              monkeypatch):
    entered: list[int] = []

    @contextlib.contextmanager
    def counted():
        entered.append(1)
        yield True

    monkeypatch.setattr(pl, "reusable_heap", counted)
    out = _copy(done, tmp_path)
    rep = pl.run_pipeline([logs], out, pl.load_run_params(overrides={"discovery": {"delta_T": 0.9}}),
                          distances=True)
    per_log = sum(len(r.ran) for r in rep.logs)
    fleet = [n.split()[0] for n, s in rep.fleet if s == "ran"]
    models = sum(pq.read_metadata(out / f / "models.parquet").num_rows for f in ("a_discovery", "b_babbling"))
    blocks = math.ceil(models * (models - 1) // 2 / pl.DISTANCE_BLOCK)
    assert per_log == 7 and fleet.count("classify") == 2 and "learn-actions" in fleet and "distances" in fleet
    assert len(entered) == per_log + 2 + 1 + blocks  # "classes" only copies a file


def test_an_interrupted_run_leaves_no_half_artifact_and_resumes(done: Path, logs: Path, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch):
    out = _copy(done, tmp_path)
    for f in (out / "a_discovery").glob("models.parquet"):
        f.unlink()
    shutil.rmtree(out / "b_babbling")
    real = pl._run_models

    def killed(log: Path, folder: Path, params: pl.RunParams, workers: int = 1) -> None:
        raise KeyboardInterrupt  # the user's Ctrl-C in the middle of the stage

    stages = tuple(s if s.name != "models" else pl.Stage(**{**s.__dict__, "run": killed}) for s in pl.LOG_STAGES)
    monkeypatch.setattr(pl, "LOG_STAGES", stages)
    with pytest.raises(KeyboardInterrupt):
        pl.run_pipeline([logs], out)
    assert not (out / "a_discovery" / "models.parquet").exists()
    assert not [p for p in out.rglob("*.tmp")]
    assert pl.read_manifest(out / "a_discovery", "models")["state"] == "running"
    monkeypatch.setattr(pl, "LOG_STAGES", tuple(s if s.name != "models" else pl.Stage(**{**s.__dict__, "run": real})
                                               for s in stages))
    ran = _ran(pl.run_pipeline([logs], out))
    assert ran["a_discovery"] == {"models"}
    assert ran["b_babbling"] == {"ingest", "individuate", "track", "shapes", "models", "percepts"}
    assert pl.folder_digests(out) == pl.folder_digests(done)


def _wait_for_the_models_stage(proc: subprocess.Popen, out: Path) -> None:
    """Until the run in ``proc`` has started a_discovery's models stage (or has ended)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        m = pl.read_manifest(out / "a_discovery", "models")
        if m is not None and m.get("state") == "running":
            return
        time.sleep(0.05)


def test_a_run_killed_outright_resumes_and_clears_its_temporary_files(done: Path, logs: Path, tmp_path: Path):
    """SIGKILL in the middle of a stage: no artifact, a stale temporary file; the next run resumes."""
    import os
    import signal
    out = _copy(done, tmp_path)
    (out / "a_discovery" / "models.parquet").unlink()
    shutil.rmtree(out / "b_babbling")
    proc = subprocess.Popen([sys.executable, "-m", "opal_cli.main", "run", str(logs / "a_discovery.mcap"),
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=Path(__file__).resolve().parents[2])
    _wait_for_the_models_stage(proc, out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "a_discovery" / "models.parquet").exists()
    # what the killed writer would have left (it cannot clean up after SIGKILL)
    (out / "a_discovery" / ".models.parquet.abc123.tmp").write_bytes(b"half")
    ran = _ran(pl.run_pipeline([logs / "a_discovery.mcap"], out))
    assert ran["a_discovery"] == {"models"}
    assert not list((out / "a_discovery").glob(".*.tmp"))
    assert pl.artifact_digest(out / "a_discovery" / "models.parquet") == \
        pl.artifact_digest(done / "a_discovery" / "models.parquet")


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the run's processes in /proc")
def test_a_run_sent_sigterm_stops_every_process_and_leaves_no_temporary_file(done: Path, logs: Path,
                                                                              tmp_path: Path):
    """``kill PID`` (or a CI job's time limit) in the middle of a stage with worker processes: Python's
    default died on the spot, leaving a temporary file and the workers running with no parent. Now it
    is one line, exit 143, and nothing of the run is left running or half-written."""
    import os
    import signal
    out = _copy(done, tmp_path)
    (out / "a_discovery" / "models.parquet").unlink()
    marker = f"OPAL_TEST_RUN_{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "opal_cli.main", "run", str(logs / "a_discovery.mcap"),
                             "--out", str(out), "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, cwd=Path(__file__).resolve().parents[2], env={**os.environ, marker: "1"})

    def ours(what: bytes = b"") -> list[int]:
        found = []
        for env in Path("/proc").glob("[0-9]*/environ"):
            try:
                if f"{marker}=1".encode() in env.read_bytes().split(b"\0") and \
                        what in (env.parent / "cmdline").read_bytes():
                    found.append(int(env.parent.name))
            except OSError:
                pass
        return found

    _wait_for_the_models_stage(proc, out)
    deadline = time.monotonic() + 60            # into the stage's work: its pool's processes have started
    while proc.poll() is None and not ours(b"multiprocessing.spawn") and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)

    deadline = time.monotonic() + 30
    while ours() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (proc.returncode, err) == (143, "opal: error: terminated; no file was left half-written\n"), err
    assert not ours()
    assert not (out / "a_discovery" / "models.parquet").exists()
    assert not list(out.rglob("*.tmp"))



def test_the_last_class_set_link_has_the_idle_pool(done: Path, logs: Path, tmp_path: Path, monkeypatch):
    """Once every log is done, the chain's remaining links spread their distances over the pool,
    which has nothing else to do; a link before that (a log still running) keeps to this process."""
    from concurrent.futures import ProcessPoolExecutor

    seen: list[tuple[str, object]] = []
    step = pl.run_classify_step

    def recorded(folder, *a, map_fn=None, **k):
        seen.append((Path(folder).name, map_fn))
        return step(folder, *a, map_fn=map_fn, **k)

    monkeypatch.setattr(pl, "run_classify_step", recorded)
    # a shapes parameter changed: both logs have work (their shapes), so the pool starts
    rep = pl.run_pipeline([logs], _copy(done, tmp_path), pl.load_run_params(overrides={"shapes": {"delta_M": 0.45}}),
                          workers=2)
    assert not rep.failed and [n for n, _ in seen] == ["a_discovery", "b_babbling"]
    assert {n for r in rep.logs for n, _ in r.ran} == {"shapes"}
    last = seen[-1][1]
    assert isinstance(getattr(last, "__self__", None), ProcessPoolExecutor)
    seen.clear()
    pl.run_pipeline([logs], _copy(done, tmp_path / "serial"))
    assert [m for _, m in seen] == [None, None]


def test_a_pool_starts_only_for_two_logs_with_work(done: Path, logs: Path, tmp_path: Path, monkeypatch):
    """A cached re-run with --workers 2 took 2.3-3.0 s, starting two processes for nothing (1.2-1.3 s
    without them); one changed log runs here, its stages given the processes instead."""
    def no_pool(*a, **k):
        raise AssertionError("a pool was started")

    out = _copy(done, tmp_path)
    monkeypatch.setattr(pl, "log_pool", no_pool)
    rep = pl.run_pipeline([logs], out, workers=2)
    assert not rep.failed and rep.work_done == 0
    given: list[int] = []
    spare = pl.spare_workers

    def counted(workers):
        given.append(workers)
        return spare(workers)

    monkeypatch.setattr(pl, "spare_workers", counted)
    (out / "a_discovery" / "models.parquet").unlink()        # one log has work: the models stage
    rep = pl.run_pipeline([logs], out, workers=2)
    assert not rep.failed and [n for r in rep.logs for n, _ in r.ran] == ["models"] and given == [2]

def test_process_pool_and_local_cluster_give_identical_artifacts(done: Path, logs: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch):
    import distributed  # a dependency of opal (pyproject): missing, this fails rather than skips
    ref = pl.folder_digests(done)
    pool = pl.run_pipeline([logs], tmp_path / "pool", workers=2, distances=True)
    assert not pool.failed and pl.folder_digests(tmp_path / "pool") == ref
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "junk.mcap").write_bytes(b"not a log")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
        with distributed.Client(cluster) as client:
            # a nanny's MALLOC_TRIM_THRESHOLD_ fixes glibc's thresholds there: the stages lift them (stages.heap)
            assert set(client.run(lifts_here).values()) == {True}
        rep = pl.run_pipeline([logs], tmp_path / "dask", scheduler=cluster.scheduler_address, distances=True)
        # relative paths, from a directory the workers were not started in: they get absolute ones (they
        # read "no such file" before); every log failing leaves no class set (it was a TypeError traceback)
        monkeypatch.chdir(tmp_path)
        bad = pl.run_pipeline([Path("bad")], Path("dask_bad"), scheduler=cluster.scheduler_address)
    assert not rep.failed and pl.folder_digests(tmp_path / "dask") == ref
    assert [Path(r.log).name for r in bad.failed] == ["junk.mcap"] and "no such file" not in bad.failed[0].error
    assert not (tmp_path / "dask_bad" / "classes.parquet").exists()


def test_outputs_not_made_by_the_pipeline_are_not_overwritten(logs: Path, tmp_path: Path):
    out = tmp_path / "out"
    (out / "a_discovery").mkdir(parents=True)
    (out / "a_discovery" / "scans.parquet").write_text("mine")
    rep = pl.run_pipeline([logs / "a_discovery.mcap"], out)
    assert "not made by opal's stage runner" in rep.failed[0].error
    assert (out / "a_discovery" / "scans.parquet").read_text() == "mine"


def test_prepare_discovery_reuses_a_work_folder_only_for_the_same_log_and_parameters(
        discovery_log: Path, tmp_path: Path):
    """A work folder shared by two logs (``opal learn-actions A --work W``, then ``B --work W``) once
    kept A's scan table and trackers for B; now B is refused without --force (W holds A's results),
    and a stage is reused only when its key matches."""
    from simulator.scenario import simulate
    from stages.artifacts import read_metadata
    from stages.discovery_params import DiscoveryParams

    other = tmp_path / "other.mcap"
    simulate("discovery", 5, other, duration=10.0)
    work = tmp_path / "w"

    def source() -> str:
        return read_metadata(work / "scans.parquet")["source"]["path"]

    def stamps() -> dict[str, int]:
        return {n: (work / n).stat().st_mtime_ns for n in ("scans.parquet", "snapshots.parquet", "tracks.parquet")}

    assert pl.prepare_discovery(discovery_log, work) == (work, discovery_log)
    assert source() == str(discovery_log)
    with pytest.raises(OutputError, match=f"{work}: holds the artifacts of another log \\({discovery_log}\\), "
                                          f"not of {other}: give another work folder, or --force"):
        pl.prepare_discovery(other, work)
    assert source() == str(discovery_log)
    copy = tmp_path / "copy.mcap"
    shutil.copy(discovery_log, copy)
    assert pl.prepare_discovery(copy, work) == (work, copy)         # the same content: this log's artifacts
    pl.prepare_discovery(other, work, force=True)
    assert source() == str(other)                                   # B's own artifacts, not A's
    before = stamps()
    pl.prepare_discovery(other, work)
    assert stamps() == before                                       # same log, same parameters: cached
    pl.prepare_discovery(other, work, DiscoveryParams(delta_T=0.3))  # a tracking parameter only
    after = stamps()
    assert after["scans.parquet"] == before["scans.parquet"]
    assert after["snapshots.parquet"] == before["snapshots.parquet"]
    assert after["tracks.parquet"] != before["tracks.parquet"]
    assert read_metadata(work / "tracks.parquet")["params"]["delta_T"] == 0.3
    pl.prepare_discovery(other, work, force=True)
    assert all(stamps()[n] != after[n] for n in after)              # --force re-runs every stage


def test_prepare_discovery_never_replaces_a_folders_own_artifacts(tmp_path: Path, discovery_log: Path):
    """Given a folder of artifacts beside its log, only the missing stages run into it."""
    folder = tmp_path / "f"
    folder.mkdir()
    log = folder / "d.mcap"
    shutil.copy(discovery_log, log)
    assert pl.prepare_discovery(folder) == (folder, log)
    made = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.parquet")}
    assert {"scans.parquet", "snapshots.parquet", "tracks.parquet", "track_relations.parquet"} <= set(made)
    (folder / "tracks.parquet").unlink()
    pl.prepare_discovery(folder, force=True)
    again = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.parquet")}
    assert again["scans.parquet"] == made["scans.parquet"] and again["snapshots.parquet"] == made["snapshots.parquet"]
    assert "tracks.parquet" in again
    assert not (folder / ".opal").exists()
    with pytest.raises(ParameterError, match="work folder"):
        pl.prepare_discovery(log)


def test_cli_run_dry_run_and_failed_logs(done: Path, logs: Path, tmp_path: Path):
    out = _copy(done, tmp_path)
    r = runner.invoke(app, ["run", str(logs), "--out", str(out), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "0 to run" in r.output and "skip" in r.output
    (tmp_path / "a.json").write_text("{}")             # an out the run could not make: refused by the plan too
    r = runner.invoke(app, ["run", str(logs), "--out", str(tmp_path / "a.json"), "--dry-run"])
    assert r.exit_code == 2 and "a.json: cannot create folder (a file is there)" in r.output
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(logs / "a_discovery.mcap", mixed / "good.mcap")
    (mixed / "empty.mcap").write_bytes(b"")
    (mixed / "junk.bag").write_bytes(b"not a bag at all")
    r = runner.invoke(app, ["run", str(mixed), "--out", str(tmp_path / "m")])
    assert r.exit_code == 1, r.output
    assert "1 of 3 logs done" in r.output
    assert "2 of 3 logs failed" in r.output and "empty.mcap" in r.output and "junk.bag" in r.output
    # each failure's reason twice, as it happens and in the list at the end, the log's path once in each
    # (it was thrice, the path twice in each: "junk.bag: FAILED: ingest: junk.bag: ...")
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("opal: error: 2 of 3 logs failed (each above): ") and last.endswith("junk.bag"), last
    reason = next(ln for ln in r.output.splitlines() if "junk.bag: FAILED: ingest: " in ln).split("FAILED: ")[1]
    assert r.output.count(reason) == 2 and str(mixed / "junk.bag") not in reason, r.output
    assert "Traceback" not in r.output
    assert (tmp_path / "m" / "good" / "models.parquet").exists()
    assert not (tmp_path / "m" / "empty" / "scans.parquet").exists()
    # each log done says what it holds, from its artifacts' counts (a run said only its stages' times)
    from stages.artifacts import read_metadata

    n = read_metadata(tmp_path / "m" / "good" / "tracks.parquet")["counts"]["trackers"]
    summary = pl.log_summary(tmp_path / "m" / "good")
    assert f"{n:,} trackers, " in summary and "structural model" in summary and f"      {summary}" in r.output
    # the noun agrees with its count ("1 structural models", "0 of 1 logs done" before)
    import re as _re

    agree = r"1 [a-z ]*[^s]|(0|[2-9]|\d[\d,]+) [a-z ]+s"
    assert all(_re.fullmatch(agree, part) for part in summary.split(", ")), summary
    # a stage that raised is recorded as failed, with its error (not left 'running', which reads as cut short)
    m = pl.read_manifest(tmp_path / "m" / "junk", "ingest")
    assert m is not None and m["state"] == "failed" and "junk.bag" in m["error"]
    r = runner.invoke(app, ["run", str(mixed), "--out", str(tmp_path / "m"), "--dry-run"])
    states = {ln.split()[2]: ln.split()[3] for ln in r.output.splitlines() if " junk.bag " in ln}
    assert states["ingest"] == "failed" and states["individuate"] == "new", r.output
    # the same folder again: the good log is cached, the bad ones fail again, nothing else runs
    r = runner.invoke(app, ["run", str(mixed), "--out", str(tmp_path / "m")])
    assert r.exit_code == 1 and "0 stages run" in r.output, r.output
    # the failed log mended (a log in its place; another than good.mcap, which a copy would repeat)
    shutil.copy(logs / "b_babbling.mcap", mixed / "junk.bag")
    r = runner.invoke(app, ["run", str(mixed), "--out", str(tmp_path / "m"), "--dry-run"])
    states = {ln.split()[2]: ln.split()[3] for ln in r.output.splitlines() if " junk.bag " in ln}
    assert states["ingest"] == "changed", r.output


def test_unreachable_scheduler_is_a_clear_error_after_the_ten_second_timeout(logs: Path, tmp_path: Path):
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        pl.run_pipeline([logs / "a_discovery.mcap"], tmp_path / "o", scheduler="tcp://127.0.0.1:9")
    assert time.perf_counter() - t0 < 15.0      # the connect timeout, 10 s, and a margin for a loaded machine


@pytest.mark.parametrize("mode, said, within", [
    ("http", "{a} does not answer as a Dask scheduler (its reply is not Dask's protocol: another service, perhaps "
             "an HTTP server or proxy, answers there)", 15.0),
    ("close", "{a} closed the connection without answering as a Dask scheduler (a tls:// scheduler, or "
              "another service?)", 15.0),
    ("silent", "cannot reach the Dask scheduler at {a} within 10 s (no answer)", 25.0)])
def test_a_server_that_is_no_dask_scheduler_is_one_line(logs: Path, tmp_path: Path, mode: str, said: str,
                                                        within: float):
    """Where the scheduler should be: an HTTP server (a Client made to it raised MemoryError, its frames
    read as exabytes, then waited 20 s at exit to close), one that hangs up (as a tls:// scheduler does
    to tcp://), one that accepts and never answers (the Client waited forever). One line naming the
    address, exit 2, no traceback, within the probe's 10 s."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    held = []

    def answer() -> None:
        with contextlib.suppress(OSError):
            while True:
                c, _ = srv.accept()
                if mode == "silent":
                    held.append(c)
                    continue
                with c:
                    c.recv(65536)
                    if mode == "http":
                        c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")

    threading.Thread(target=answer, daemon=True).start()
    address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "opal_cli.main", "run", str(logs / "a_discovery.mcap"), "--out",
                          str(tmp_path / "o"), "--scheduler", address], capture_output=True, text=True, timeout=120)
    srv.close()
    for c in held:
        c.close()
    assert out.returncode == 2 and out.stdout == "", out
    assert out.stderr.startswith(f"opal: error: {said.format(a=address)}") and out.stderr.count("\n") == 1, \
        out.stderr
    assert time.perf_counter() - t0 < within


class _Cluster:
    """What :func:`stages.pipeline.check_workers` asks of a Dask client: workers joining, and
    ``Client.run``'s answers (worker address -> value or the exception it raised)."""

    def __init__(self, answers: dict[str, object], joins: bool = True, code: dict[str, str] | None = None) -> None:
        self.answers, self.joins = answers, joins
        self.code = code if code is not None else {w: pl.code_digest() for w in answers}

    def wait_for_workers(self, n: int, timeout: float) -> None:
        if not self.joins:
            raise TimeoutError

    def run(self, fn, on_error: str):
        assert fn in (pl._WORKER_OPAL_VERSION, pl._WORKER_OPAL_CODE) and on_error == "return"
        return self.answers if fn is pl._WORKER_OPAL_VERSION else self.code


def test_a_cluster_without_workers_or_without_this_opal_is_a_clear_error():
    from stages.artifacts import OPAL_VERSION

    pl.check_workers(_Cluster({"tcp://a:1": OPAL_VERSION, "tcp://b:1": OPAL_VERSION}), "tcp://s:8786")
    with pytest.raises(InputError, match=r"^the Dask scheduler at tcp://s:8786 has no workers \(none joined within "
                                         r"10 s\)$"):
        pl.check_workers(_Cluster({}, joins=False), "tcp://s:8786")
    with pytest.raises(InputError, match=r"^the Dask worker tcp://b:1 cannot import opal \(ModuleNotFoundError: No "
                                         r"module named 'stages'\); install opal .* where the workers run$"):
        pl.check_workers(_Cluster({"tcp://a:1": OPAL_VERSION, "tcp://b:1": ModuleNotFoundError(
            "No module named 'stages'")}), "tcp://s:8786")
    with pytest.raises(InputError, match=r"^the Dask worker tcp://a:1 runs opal 0.0.1, not .* as here"):
        pl.check_workers(_Cluster({"tcp://a:1": "0.0.1"}), "tcp://s:8786")
    with pytest.raises(InputError, match=r"^the Dask worker tcp://b:1 runs opal .* from other code than here"):
        pl.check_workers(_Cluster({"tcp://a:1": OPAL_VERSION, "tcp://b:1": OPAL_VERSION},
                                  code={"tcp://a:1": pl.code_digest(), "tcp://b:1": ""}), "tcp://s:8786")


def test_the_worker_check_loads_where_opal_does_not(tmp_path: Path):
    # Dask pickles it with cloudpickle: by value, so a worker without opal can run it and say so (a
    # function of opal's pickled by reference would fail to load there, and the run would hang)
    import site

    import cloudpickle

    blob = tmp_path / "fn.pkl"
    blob.write_bytes(cloudpickle.dumps(pl._WORKER_OPAL_VERSION))
    code = ("import pickle, sys\nfn = pickle.loads(open(sys.argv[1], 'rb').read())\n"
            "try:\n    fn()\nexcept ModuleNotFoundError as e:\n    print('no', e.name)")
    # no site processing: the site-packages on the path, but not the .pth that makes opal importable
    env = {"PYTHONPATH": ":".join(site.getsitepackages()), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-S", "-c", code, str(blob)], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["no", "stages"]


@pytest.mark.parametrize("address, said", [
    ("notanaddress", "not a scheduler address"), ("tcp://host", "not a scheduler address"),
    ("tcp://host:port", "not a scheduler address"), ("tls://127.0.0.1:1", "opal connects over tcp:// only, not tls://"),
    ("udp://127.0.0.1:8786", "opal connects over tcp:// only, not udp://"), ("", "needs an address"),
    ("tcp://127.0.0.1:99999", "not a scheduler address (port 99999 is not 1..65535)"),
    ("tcp://:8786", "not a scheduler address (no host)")])
def test_malformed_scheduler_address_is_one_line_before_any_client(logs: Path, tmp_path: Path, address: str,
                                                                    said: str):
    # in a process of its own: a dask Client made from a bad address closes itself at interpreter exit,
    # which printed "Exception ignored ... TimeoutError" after the error and took 20 s
    proc = subprocess.run([sys.executable, "-m", "opal_cli.main", "run", str(logs / "a_discovery.mcap"), "--out",
                           str(tmp_path / "o"), "--scheduler", address], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    out = (proc.stdout + proc.stderr).strip()
    assert out.count("\n") == 0 and said in out and (not address or f"--scheduler {address}: " in out), out
    assert not (tmp_path / "o").exists()


def test_bad_parameters_and_paths(tmp_path: Path):
    bad = tmp_path / "p.toml"
    bad.write_text("[discovry]\ndelta_I = 0.4\n")
    with pytest.raises(ParameterError, match="unknown table"):
        pl.load_run_params(bad)
    bad.write_text("[discovery]\ndelta_J = 0.4\n")
    with pytest.raises(ParameterError, match="delta_J"):
        pl.load_run_params(bad)
    # a flat file, the stage commands' --params (data/params/stationary.toml), is the [discovery] table
    from stages.data_files import DATA_DIR
    flat = pl.load_run_params(DATA_DIR / "params" / "stationary.toml")
    assert (flat["discovery"].rim_width, flat["discovery"].l_free) == (1, -0.75)
    bad.write_text("rim_width = 1\n[shapes]\nepsilon = 0.06\n")
    with pytest.raises(ParameterError, match=r"p.toml: rim_width is a key beside the tables; each belongs in a table"):
        pl.load_run_params(bad)
    bad.write_text("[discovery]\ndelta_I = -4\n")       # the file and the table are named
    with pytest.raises(ParameterError, match=r"p.toml \[discovery\]: DiscoveryParams.delta_I = -4.0 is below"):
        pl.load_run_params(bad)
    bad.write_text('[discovery]\ndelta_I = "abc"\n')
    with pytest.raises(ParameterError, match=r'p.toml \[discovery\]: DiscoveryParams.delta_I must be a number .*"abc"'):
        pl.load_run_params(bad)
    with pytest.raises(InputError, match="no such file"):
        pl.find_logs([tmp_path / "nope.mcap"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no logs in this folder"):
        pl.find_logs([tmp_path / "empty"])
    (tmp_path / "empty" / "sub").mkdir()
    (tmp_path / "empty" / "sub" / "x.mcap").write_bytes(b"")
    with pytest.raises(InputError, match=r"no logs in this folder .*its subfolders hold some .*: sub/ \(1\)"):
        pl.find_logs([tmp_path / "empty"])
    sub = tmp_path / "empty" / "sub"
    with pytest.raises(InputError, match=f"{sub / '..' / 'sub' / 'x.mcap'}: the same log as {sub / 'x.mcap'}, "
                                         "given twice"):
        pl.find_logs([sub, sub / ".." / "sub" / "x.mcap"])
    (tmp_path / "copy.mcap").write_bytes(b"")          # the same (empty) content under another name
    with pytest.raises(InputError, match=f"{tmp_path / 'copy.mcap'}: the same content as {sub / 'x.mcap'}"):
        pl.find_logs([sub, tmp_path / "copy.mcap"])
    (tmp_path / "copy.mcap").write_bytes(b"x")         # the same size, another content
    assert pl.find_logs([sub, tmp_path / "copy.mcap"]) == [sub / "x.mcap", tmp_path / "copy.mcap"]
    # a rosbag2 folder and its own storage file: one log (their file lists differ, so the content
    # comparison had let both through, and the classes counted its scans twice)
    bag2 = tmp_path / "bag2"
    bag2.mkdir()
    (bag2 / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    (bag2 / "bag2_0.mcap").write_bytes(b"y")
    with pytest.raises(InputError, match=f"^{bag2 / 'bag2_0.mcap'}: part of the rosbag2 folder {bag2}, given too"):
        pl.find_logs([bag2, bag2 / "bag2_0.mcap"])
    with pytest.raises(ParameterError, match="workers"):
        pl.run_pipeline([tmp_path], tmp_path / "o", workers=0)
    assert OutputError  # imported for the error-path tests above


def test_a_cut_off_log_is_said_by_run_and_by_the_sections(discovery_log: Path, tmp_path: Path):
    """`opal ingest` warns of a log cut off mid-write; `opal run` and the sections, which ingest it
    through the stage cache, now say the same (they said nothing). `opal run` also says that it cannot
    tell whether such a log is a babbling log, so learns no actions from it."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(discovery_log.read_bytes()[:200_000])
    with pytest.warns(UserWarning, match=f"{cut}: its MCAP summary is unreadable .* whether it is a babbling log "
                                         "cannot be told: no percepts or actions are learned from it") as said:
        rep = pl.run_pipeline([cut], tmp_path / "o")
    assert sum("summary is unreadable" in str(w.message) for w in said) == 1     # said once (plan and run both ask)
    with pytest.warns(UserWarning, match="summary is unreadable") as again:   # and again by the next run
        pl.run_pipeline([cut], tmp_path / "o")
    assert sum("summary is unreadable" in str(w.message) for w in again) == 1
    assert any(f"ingest: {cut}: log is cut off or damaged" in w for w in rep.logs[0].warnings), rep.logs[0].warnings
    with pytest.warns(UserWarning, match=f"ingest: {cut}: log is cut off or damaged"):
        pl.prepare_discovery(cut, tmp_path / "w")


def test_a_cut_off_ros2_mcap_is_not_warned_of_as_a_babbling_log(tmp_path: Path):
    """The warning that a cut-off log cannot be told for a babbling log is for simulated logs: a ROS 2
    MCAP is a babbling log only when --command-topic names one, cut off or not."""
    import warnings

    from tests.conftest import REAL

    src = REAL / "ros2" / "freiburg-079" / "freiburg-079.mcap"
    if not src.exists():
        pytest.skip(f"{src}: real data not present")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:1_500_000])      # cut halfway, past its first chunk
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not pl.is_babbling_log(cut, pl.load_run_params())


def test_a_carmen_log_given_a_command_topic_is_warned_of_once(tmp_path: Path):
    """--command-topic was passed over in silence for a CARMEN log (it has no topics)."""
    import warnings

    from stages.filters import forget_warnings

    log = tmp_path / "a.log"
    log.write_text("ROBOTLASER1 0 -1.5708 3.1416 0.0175 81.9 0.01 0 3 1.0 1.0 1.0 0 0 0 0 0 0 0 0 0 0 0 0 0 "
                   "1.0 nohost 1.0\n")
    forget_warnings()
    rp = pl.load_run_params(overrides={"filters": {"command_topic": "/cmd_vel"}})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert not pl.is_babbling_log(log, rp) and not pl.is_babbling_log(log, rp)
        assert not pl.is_babbling_log(log, pl.load_run_params())
    said = [str(w.message) for w in caught]
    assert said == [f"{log}: no command topic /cmd_vel: a CARMEN log has no topics (--command-topic, [filters] "
                    "command_topic, names a ROS one), so no percepts or actions are made from it"], said


def test_log_folders_never_take_a_fleet_outputs_name(tmp_path: Path):
    logs = [Path("a/classes.parquet.mcap"), Path("b/.opal.mcap"), Path("c/x.mcap"), Path("d/x.mcap"),
            Path("e/actions.json.mcap")]
    assert [f.name for f in pl.log_folders(logs, tmp_path)] == ["classes.parquet-2", ".opal-2", "x", "x-2",
                                                              "actions.json-2"]


def test_log_folders_are_all_different_and_never_inside_a_log(tmp_path: Path):
    """x.mcap, x.mcap and x-2.mcap went to x, x-2 and x-2: the third log's stages overwrote the second's
    artifacts, and each run after re-ran both. And a rosbag2 folder given with --out its own parent got
    the artifacts (and .opal/) written into it, which changed its content, so every run re-ran it all."""
    names = [f.name for f in pl.log_folders([Path("A/x.mcap"), Path("B/x.mcap"), Path("C/x-2.mcap")], tmp_path)]
    assert names == ["x", "x-2", "x-2-2"]
    names = [f.name for f in pl.log_folders([Path("C/x-2.mcap"), Path("A/x.mcap"), Path("B/x.mcap")], tmp_path)]
    assert names == ["x-2", "x", "x-3"]
    bag = tmp_path / "logs" / "bag"
    bag.mkdir(parents=True)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    for out in (bag.parent, bag, bag / "out"):
        with pytest.raises(OutputError, match=f"^{bag}: --out {out} would write into this log itself"):
            pl.log_folders([bag], out)
    assert [f.name for f in pl.log_folders([bag], tmp_path / "out")] == ["bag"]
    r = runner.invoke(app, ["run", str(bag), "--out", str(bag / "out")])
    assert r.exit_code != 0 and "would write into this log itself" in r.output
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml"]      # nothing made in it


def test_a_new_opal_version_changes_every_stage_key(monkeypatch):
    before = {n: pl.stage_key(n, {"a": 1}, {"i": "k"}) for n in ("ingest", "track")}
    monkeypatch.setattr(pl, "OPAL_VERSION", "0.0.0+other")
    assert all(pl.stage_key(n, {"a": 1}, {"i": "k"}) != k for n, k in before.items())


def test_the_log_hash_is_remembered_only_while_the_logs_stamp_holds(tmp_path: Path):
    import os

    log, folder = tmp_path / "x.mcap", tmp_path / "f"
    log.write_bytes(b"abcd")
    h = pl.log_hash(log, folder)
    assert (folder / pl.MANIFEST_DIR / pl.SOURCE_FILE).exists() and pl.log_hash(log, folder) == h
    st = log.stat()
    log.write_bytes(b"wxyz")                          # rewritten, the same size: only its mtime tells
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    now = pl.log_hash(log, folder)
    assert now != h and now == pl.log_hash(log, tmp_path / "g", remember=False)
    st = log.stat()
    log.write_bytes(b"1234")                          # rewritten with its size and its mtime put back
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert log.stat().st_mtime_ns == st.st_mtime_ns and log.stat().st_size == st.st_size
    assert pl.log_hash(log, folder) == pl.log_hash(log, tmp_path / "g", remember=False) != now   # the ctime tells


def test_cache_state_checks_every_output_by_size_and_mtime(tmp_path: Path):
    import os

    outs = [tmp_path / "grid.parquet", tmp_path / "snapshots.parquet", tmp_path / "labels.parquet"]
    for p in outs:
        p.write_bytes(b"1234")
    assert pl.cache_state(tmp_path, "individuate", "k", outs) == "new"
    pl._done(tmp_path, "individuate", "k", outs, 0.5)
    assert pl.cache_state(tmp_path, "individuate", "k", outs) == "cached"
    assert pl.cache_state(tmp_path, "individuate", "k2", outs) == "changed"
    st = outs[1].stat()                               # the second output replaced by one of the same size
    os.utime(outs[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert pl.cache_state(tmp_path, "individuate", "k", outs) == "outputs changed"


def test_no_output_the_pipeline_did_not_make_is_overwritten_without_force(tmp_path: Path):
    outs = [tmp_path / "grid.parquet", tmp_path / "snapshots.parquet", tmp_path / "labels.parquet"]
    outs[1].write_text("mine")                        # not the stage's first output
    with pytest.raises(OutputError, match=f"{outs[1]}: already exists and was not made by opal's stage runner"):
        pl._claim(tmp_path, "individuate", "k", outs, force=False)
    assert pl.read_manifest(tmp_path, "individuate") is None and outs[1].read_text() == "mine"
    pl._claim(tmp_path, "individuate", "k", outs, force=True)
    assert pl.read_manifest(tmp_path, "individuate")["state"] == "running"


def test_a_damaged_stage_record_is_named_not_said_missing(tmp_path: Path):
    """An output beside a stage record that cannot be used is still refused without --force, and the
    error names the record and what is wrong with it, not 'no .opal/NAME.json'."""
    outs = [tmp_path / "tracks.parquet"]
    outs[0].write_text("an earlier result")
    record = tmp_path / pl.MANIFEST_DIR / "track.json"
    record.parent.mkdir()
    for content, why in ((b'{"key": "k", "sta', "is not valid JSON"), (b"\xff\xfe", "is not valid JSON"),
                         (b"[1, 2]", "is not a JSON object"), (None, "cannot be read (Is a directory)")):
        if content is None:
            record.unlink()
            record.mkdir()
        else:
            record.write_bytes(content)
        with pytest.raises(OutputError) as err:
            pl._claim(tmp_path, "track", "k", outs, force=False)
        assert str(err.value) == (f"{outs[0]}: already exists, and whether opal's stage runner made it cannot be "
                                  f"told: its record {record} {why} (use --force to overwrite)")
        assert outs[0].read_text() == "an earlier result" and pl.cache_state(tmp_path, "track", "k", outs) == "new"
    record.rmdir()
    record.write_text("not json")
    pl._claim(tmp_path, "track", "k", outs, force=True)
    assert pl.read_manifest(tmp_path, "track")["state"] == "running"


def test_a_stage_that_raises_an_os_error_is_recorded_failed(tmp_path: Path):
    """Not left 'running' (which a later plan reads as a run cut short): a full disk is the stage's failure."""
    outs = [tmp_path / "scans.parquet"]
    with pytest.raises(OSError, match="No space left"):
        with pl._claimed(tmp_path, "ingest", "k", outs, False):
            raise OSError(28, "No space left on device")
    m = pl.read_manifest(tmp_path, "ingest")
    assert m["state"] == "failed" and m["key"] == "k" and "No space left on device" in m["error"]
    assert pl.cache_state(tmp_path, "ingest", "k", outs) == "failed"


def test_a_stage_that_raises_a_bug_is_recorded_failed_not_interrupted(tmp_path: Path):
    outs = [tmp_path / "scans.parquet"]
    with pytest.raises(ValueError, match="a bug"):
        with pl._claimed(tmp_path, "ingest", "k", outs, False):
            raise ValueError("a bug")
    assert pl.read_manifest(tmp_path, "ingest")["state"] == "failed"
    assert pl.cache_state(tmp_path, "ingest", "k", outs) == "failed"


def test_a_plan_for_some_stages_holds_them_and_what_they_read_only(tmp_path: Path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"no log: planning only hashes it")
    params = pl.load_run_params()

    def planned(only):
        plan = pl.plan_log(log, tmp_path / "f", params, only=only)
        assert plan.error is None
        return [st.stage for st in plan.steps]

    assert planned(pl.DISCOVERY_STAGES) == ["ingest", "individuate", "track"]
    assert planned(["track"]) == ["ingest", "individuate", "track"]
    assert planned(["shapes"]) == ["ingest", "individuate", "track", "shapes"]
    assert planned(None) == ["ingest", "individuate", "track", "shapes", "models"]     # no babbling log


def test_every_stage_downstream_of_one_that_runs_runs_however_far():
    """'outputs changed' keeps a stage's key, so only the plan can make what reads it, directly or
    not, run again."""
    names = ("ingest", "individuate", "track", "shapes", "models", "percepts")
    steps = [pl.StepPlan("ingest", "k", "outputs changed")] + [pl.StepPlan(n, "k", "cached") for n in names[1:]]
    pl._upstream_ran(steps)
    assert [st.state for st in steps] == ["outputs changed"] + ["upstream re-ran"] * 5
    steps = [pl.StepPlan(n, "k", "outputs changed" if n == "shapes" else "cached") for n in names]
    pl._upstream_ran(steps)
    assert [st.state for st in steps] == ["cached"] * 3 + ["outputs changed", "cached", "cached"]  # none reads shapes


def test_fleet_keys_chain_the_class_set_in_log_order_and_read_their_own_parameters(tmp_path: Path):
    a = pl.LogPlan(Path("a.mcap"), tmp_path / "a", [], {"shapes": "sa", "percepts": "pa", "models": "ma"})
    b = pl.LogPlan(Path("b.mcap"), tmp_path / "b", [], {"shapes": "sb", "models": "mb"})

    def keys(plans, params=pl.load_run_params()):
        return {(st.stage, st.log): st.key for st in pl.plan_fleet(plans, tmp_path, params, distances=True)}

    ab, ba = keys([a, b]), keys([b, a])
    # b classified against a's classes, or first against none: another class set
    assert ab[("classify", "b.mcap")] != ba[("classify", "b.mcap")]
    assert ab[("classes", None)] == ab[("classify", "b.mcap")] and ba[("classes", None)] == ba[("classify", "a.mcap")]
    other = keys([a, b], pl.load_run_params(overrides={"actions": {"parzen_bandwidth_scale": 2.0},
                                                       "recognize": {"refine": 4}}))
    assert other[("learn-actions", None)] != ab[("learn-actions", None)]
    assert other[("distances", None)] != ab[("distances", None)]
    assert other[("classify", "a.mcap")] == ab[("classify", "a.mcap")]


def _cached_fleet(tmp_path: Path) -> tuple[list[pl.LogPlan], Path]:
    """Two logs' plans (hand-made keys) whose class-set steps are all recorded done, into ``tmp_path/out``."""
    out = tmp_path / "out"
    plans = [pl.LogPlan(Path(f"{n}.mcap"), out / n, [], {"shapes": f"s{n}"}) for n in ("a", "b")]
    for st in pl.plan_fleet(plans, out, pl.load_run_params()):
        folder = out / Path(st.log).stem if st.log else out
        outs = [folder / pl.FILES["classes"]] + ([folder / pl.FILES["assignments"]] if st.log else [])
        for p in outs:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"made")
        pl._done(folder, st.stage, st.key, outs, 0.1)
    return plans, out


def test_a_class_set_link_after_one_that_re_runs_re_runs_too(tmp_path: Path):
    import os

    plans, out = _cached_fleet(tmp_path)
    assert [st.state for st in pl.plan_fleet(plans, out, pl.load_run_params())] == ["cached"] * 3
    p = out / "a" / pl.FILES["classes"]                  # a's classes touched: its key is the same
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))
    assert [st.state for st in pl.plan_fleet(plans, out, pl.load_run_params())] == \
        ["outputs changed", "upstream re-ran", "upstream re-ran"]


def test_a_cached_fleet_step_does_no_work_and_a_re_run_link_classifies_again(tmp_path: Path, monkeypatch):
    import stages.classify
    import stages.filters

    plans, out = _cached_fleet(tmp_path)
    steps = pl.plan_fleet(plans, out, pl.load_run_params())
    classified: list[str] = []
    monkeypatch.setattr(stages.classify, "classify", lambda folder, *a, **k: classified.append(Path(folder).name))
    params = pl.load_run_params()
    assert pl.run_classify_step(out / "a", None, steps[0].key, params) == str(out / "a" / pl.FILES["classes"])
    assert classified == []
    pl.run_classify_step(out / "a", None, steps[0].key, params, rerun=True)      # the plan said: upstream re-ran
    assert classified == ["a"]

    def no_work(*a, **k):
        raise AssertionError("a cached step ran")

    monkeypatch.setattr(pl.shutil, "copyfile", no_work)
    assert pl.publish_classes(out / "b" / pl.FILES["classes"], out, steps[-1].key) == str(out / pl.FILES["classes"])
    monkeypatch.setattr(stages.filters, "learn_from_percepts", no_work)
    (out / pl.FILES["actions"]).write_text("{}")
    pl._done(out, "learn-actions", "ka", [out / pl.FILES["actions"]], 0.1)
    assert pl.run_learn_actions([out / "a"], [Path("a.mcap")], out, "ka", params) == str(out / pl.FILES["actions"])


def test_a_dry_run_writes_nothing_and_says_what_runs_downstream(tmp_path: Path):
    import os

    log = tmp_path / "x.mcap"
    log.write_bytes(b"no log: planning only hashes it")
    out = tmp_path / "out"
    params = pl.load_run_params()

    def planned() -> list[tuple[str, str]]:     # the log's stages (the class set's follow them)
        return [(st.stage, st.state) for st in pl.dry_run([log], out, params)
                if st.stage not in ("classify", "classes")]

    assert {st.state for st in pl.dry_run([log], out, params)} == {"new"}
    assert not out.exists()                              # not even the log's remembered hash
    folder = out / "x"
    for st in pl.plan_log(log, folder, params).steps:    # every stage recorded done
        outs = [folder / pl.FILES[o] for o in pl.stage(st.stage).outputs]
        for p in outs:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"made")
        pl._done(folder, st.stage, st.key, outs, 0.1)
    assert [state for _, state in planned()] == ["cached"] * 5
    # a changed key says what changed, from the parts each manifest records beside its key
    dt = params["discovery"].delta_T
    moved = pl.load_run_params(overrides={"discovery": {"delta_T": 0.9}})
    states = dict((st.stage, st.state) for st in pl.dry_run([log], out, moved))
    assert states["track"] == f"changed (delta_T {json.dumps(dt)} → 0.9)", states
    assert states["shapes"] == "changed (input tracks)", states
    assert states["ingest"] == states["individuate"] == "cached", states
    text = log.read_bytes()
    log.write_bytes(b"another log, the same length" + text[28:])
    assert dict(planned())["ingest"] == "changed (the log)"
    log.write_bytes(text)
    p = folder / pl.FILES["snapshots"]
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))
    assert planned() == [
        ("ingest", "cached"), ("individuate", "outputs changed"), ("track", "upstream re-ran"),
        ("shapes", "upstream re-ran"), ("models", "upstream re-ran")]


def test_changed_why_names_an_input_before_the_parameters_it_counts():
    """With four parameters and an input changed, the input is named and the rest counted as
    parameters (the input came last and was hidden in "2 more" before); more inputs than fit are
    counted as reasons; the code comes first."""
    old = {"version": "0.1.0", "code": "a", "revision": 0, "params": {"a": 1, "b": 1, "c": 1, "d": 1},
           "inputs": {"tracks": "x"}}
    new = {**old, "params": {"a": 2, "b": 2, "c": 2, "d": 2}, "inputs": {"tracks": "y"}}
    assert pl.changed_why(old, new) == "changed (input tracks; a 1 → 2; b 1 → 2; 2 more parameters)"
    assert pl.changed_why(old, {**new, "params": old["params"]}) == "changed (input tracks)"
    many = {**old, "inputs": {"s": "1", "t": "1", "u": "1", "v": "1"}}
    assert pl.changed_why(many, {**many, "code": "b", "inputs": {"s": "2", "t": "2", "u": "2", "v": "2"}}) == \
        "changed (opal's code; input s; input t; 2 more reasons)"
    assert pl.changed_why(None, new) == "changed"


def test_find_logs_leaves_out_hidden_files(tmp_path: Path):
    (tmp_path / "a.mcap").write_bytes(b"a log")
    (tmp_path / "._a.mcap").write_bytes(b"a copier's resource fork")
    assert pl.find_logs([tmp_path]) == [tmp_path / "a.mcap"]


def test_ros_only_filter_fields_count_in_a_ros_logs_percepts_key(tmp_path: Path):
    from mcap.writer import Writer

    ros = tmp_path / "r.mcap"
    with ros.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="opal tests")
        ch = w.register_channel("/cmd_vel", "cdr", w.register_schema("geometry_msgs/msg/Twist", "ros2msg", b""))
        w.add_message(ch, 10**9, b"\x00\x01\x00\x00" + bytes(48), 10**9)
        w.finish()
    other = pl.load_run_params(overrides={"filters": {"command_topic": "/cmd_vel", "trial_gap_s": 9.0}})
    perc = pl.stage("percepts")
    assert perc.params_used(other, ros) != perc.params_used(pl.load_run_params(), ros)


def test_artifact_digests_count_content_and_parameters_not_sources(tmp_path: Path):
    import json

    import pyarrow as pa

    def table(name: str, params: dict, seconds: float) -> Path:
        t = pa.table({"x": [1, 2], "fit_seconds": [seconds, seconds]})
        t = t.replace_schema_metadata({b"opal:params": json.dumps(params).encode()})
        pq.write_table(t, tmp_path / name)
        return tmp_path / name

    a = pl.artifact_digest(table("a.parquet", {"k": 1}, 0.5))
    assert pl.artifact_digest(table("b.parquet", {"k": 1}, 0.7)) == a        # wall-clock columns do not count
    assert pl.artifact_digest(table("c.parquet", {"k": 2}, 0.5)) != a        # the parameters do
    for name, source, rules in (("a.json", "/x/a.mcap", 1), ("b.json", "/y/a.mcap", 1), ("c.json", "/x/a.mcap", 2)):
        (tmp_path / name).write_text(json.dumps({"source": {"logs": [source]}, "rules": rules}))
    da, db, dc = (pl.artifact_digest(tmp_path / n) for n in ("a.json", "b.json", "c.json"))
    assert da == db != dc
    rows = pa.table({"x": list(range(1000)), "y": [0.5] * 1000})
    pq.write_table(rows, tmp_path / "one.parquet", row_group_size=1000)
    pq.write_table(rows, tmp_path / "ten.parquet", row_group_size=100)      # the same rows in ten groups
    assert pl.artifact_digest(tmp_path / "one.parquet") == pl.artifact_digest(tmp_path / "ten.parquet")


def test_folder_digests_take_the_artifacts_only(tmp_path: Path):
    (tmp_path / "x" / pl.MANIFEST_DIR).mkdir(parents=True)
    (tmp_path / "actions.json").write_text('{"rules": 1}')
    (tmp_path / "x" / pl.MANIFEST_DIR / "actions.json").write_text('{"state": "done"}')
    (tmp_path / "x" / "notes.txt").write_text("the user's notes")
    assert pl.folder_digests(tmp_path) == {"actions.json": pl.artifact_digest(tmp_path / "actions.json")}


def test_prepare_discovery_runs_tracking_when_any_of_its_outputs_is_missing(tmp_path: Path, discovery_log: Path):
    folder = tmp_path / "f"
    folder.mkdir()
    shutil.copy(discovery_log, folder / "d.mcap")
    pl.prepare_discovery(folder)
    (folder / "track_relations.parquet").unlink()
    made = (folder / "tracks.parquet").stat().st_mtime_ns
    pl.prepare_discovery(folder)
    assert (folder / "track_relations.parquet").exists() and (folder / "tracks.parquet").stat().st_mtime_ns != made


def test_a_log_mended_after_it_failed_is_classified_and_the_chain_after_it_re_runs(discovery_log: Path,
                                                                                   tmp_path: Path):
    """Log x fails (a scan table not made by opal blocks its ingest); y is classified without it. Once
    x is mended (the table removed; no key changes), x is classified, y again against x's classes, and
    the published class set is the new one. Before, x's classify step was recorded done with no output:
    it read as cached, and every later run failed on x's missing classes.parquet."""
    from simulator.scenario import simulate

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(discovery_log, logs / "x.mcap")
    simulate("discovery", 2, logs / "y.mcap", duration=30.0)
    out = tmp_path / "out"
    (out / "x").mkdir(parents=True)
    (out / "x" / "scans.parquet").write_bytes(b"someone else's")
    first = pl.run_pipeline([logs], out)
    assert [Path(r.log).name for r in first.failed] == ["x.mcap"]
    m = pl.read_manifest(out / "x", "classify")
    assert m is not None and m["state"] == "log failed" and "not made by opal" in m["error"]
    y_before = pl.read_manifest(out / "y", "classify")
    plan = runner.invoke(app, ["run", str(logs), "--out", str(out), "--dry-run"])
    assert re.search(r"run +x\.mcap +classify +log failed", plan.output), plan.output
    # (the plan said y's link and the class set were cached: if x now succeeds they run)
    assert re.search(r"run +y\.mcap +classify +runs if x\.mcap now succeeds", plan.output), plan.output
    assert re.search(r"run +\S+ +classes +runs if x\.mcap now succeeds", plan.output), plan.output
    (out / "x" / "scans.parquet").unlink()
    second = pl.run_pipeline([logs], out)
    assert not second.failed, [r.error for r in second.failed]
    assert dict(second.fleet) == {"classify x": "ran", "classify y": "ran", "classes": "ran"}
    assert pl.read_manifest(out / "x", "classify")["state"] == "done"
    assert pl.read_manifest(out / "y", "classify")["key"] == y_before["key"]     # the keys could not tell
    assert (out / "classes.parquet").read_bytes() == (out / "y" / "classes.parquet").read_bytes()
    assert (out / "x" / "assignments.parquet").exists()   # (30 s of discovery found no class yet)
    third = pl.run_pipeline([logs], out)
    assert dict(third.fleet) == {"classify x": "cached", "classify y": "cached", "classes": "cached"}


def test_a_log_that_fails_after_it_was_classified_takes_its_classes_out_of_the_chain(discovery_log: Path,
                                                                                    tmp_path: Path):
    """x and y classified; then x fails (its tracks made, by the look of it, by someone else) with no
    key changed. y's link and the class set read as cached, so they kept x's classes: the class set
    depended on the runs before. Now they run again, without x, and stay cached while x fails."""
    from simulator.scenario import simulate

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(discovery_log, logs / "x.mcap")
    simulate("discovery", 2, logs / "y.mcap", duration=30.0)
    out = tmp_path / "out"
    first = pl.run_pipeline([logs], out)
    assert not first.failed and dict(first.fleet) == {"classify x": "ran", "classify y": "ran", "classes": "ran"}
    (out / "x" / pl.MANIFEST_DIR / "track.json").unlink()
    second = pl.run_pipeline([logs], out)
    assert [Path(r.log).name for r in second.failed] == ["x.mcap"]
    assert dict(second.fleet) == {"classify x": "skipped (log failed)", "classify y": "ran", "classes": "ran"}
    third = pl.run_pipeline([logs], out)
    assert [Path(r.log).name for r in third.failed] == ["x.mcap"]
    assert dict(third.fleet) == {"classify x": "skipped (log failed)", "classify y": "cached", "classes": "cached"}


def test_a_fleet_output_not_made_by_opal_is_refused_by_the_plan(logs: Path, tmp_path: Path):
    """OUT/classes.parquet that opal run did not make: refused before any log's stage runs (it was refused
    only after all of them), and by --dry-run too; the file is kept."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "classes.parquet").write_bytes(b"mine")
    why = (f"{out / 'classes.parquet'}: already exists and was not made by opal's stage runner: no .opal/classes.json "
           "beside it (use --force to overwrite)")
    for extra in ([], ["--dry-run"]):
        r = runner.invoke(app, ["run", str(logs / "a_discovery.mcap"), "--out", str(out), *extra])
        assert r.exit_code == 2 and r.output == f"opal: error: {why}\n", r.output
    # nothing ran and nothing was written: not even the memo of the log's hash (R19: a refused run
    # left a_discovery/.opal/source.json)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == ["classes.parquet"]
    assert (out / "classes.parquet").read_bytes() == b"mine"


def test_the_dry_run_tells_apart_two_logs_of_one_name(discovery_log: Path, tmp_path: Path):
    """Two logs named x.mcap in two folders go to DIR/x and DIR/x-2; the plan's lines say which, with
    each log's path as given (the name alone was the same on both)."""
    from simulator.scenario import simulate

    for d in ("a", "b"):
        (tmp_path / d).mkdir()
    shutil.copy(discovery_log, tmp_path / "a" / "x.mcap")
    simulate("discovery", 3, tmp_path / "b" / "x.mcap", duration=5.0)
    r = runner.invoke(app, ["run", str(tmp_path / "a" / "x.mcap"), str(tmp_path / "b" / "x.mcap"),
                            "--out", str(tmp_path / "out"), "--dry-run"])
    assert r.exit_code == 0, r.output
    ingest = [ln.split()[1:4] for ln in r.output.splitlines() if " ingest " in ln]
    assert ingest == [[str(tmp_path / "a" / "x.mcap"), "->", "x/"], [str(tmp_path / "b" / "x.mcap"), "->", "x-2/"]], \
        r.output


def test_a_moved_run_folder_rebuilds_its_models_from_its_own_scan_table(discovery_log: Path, tmp_path: Path):
    """The snapshots record the scan table's path when they were made. After the run folder moved and a
    new run with another scan table took its old place, a models re-run of the moved folder was refused
    (its snapshots 'made from another scans table' than the new one at the recorded path)."""
    old, moved = tmp_path / "run1", tmp_path / "run1_old"
    pl.run_pipeline([discovery_log], old)
    old.rename(moved)
    (tmp_path / "ing.toml").write_text("[ingest]\npose_tolerance = 0.3\n")
    (tmp_path / "st.toml").write_text("[structural]\nporous_share = 0.3\n")
    pl.run_pipeline([discovery_log], old, pl.load_run_params(tmp_path / "ing.toml"))
    rep = pl.run_pipeline([discovery_log], moved, pl.load_run_params(tmp_path / "st.toml"))
    assert not rep.failed, [r.error for r in rep.failed]
    assert [s for s, _ in rep.logs[0].ran] == ["models"]
    from stages.artifacts import read_metadata

    assert read_metadata(moved / "discovery" / "models.parquet")["source"]["scans"] == str(
        moved / "discovery" / "scans.parquet")


def test_cli_run_refuses_a_named_file_that_is_no_log(tmp_path: Path, discovery_scans: Path):
    """A Parquet table named as a log: refused up front, one line, exit 2, no folder made for it (it
    used to fail at ingest and leave OUT/scans.parquet/.opal behind)."""
    out = tmp_path / "o"
    r = runner.invoke(app, ["run", str(discovery_scans), "--out", str(out)])
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert f"{discovery_scans}: not a log opal reads (expected MCAP" in r.output and not out.exists()
    (tmp_path / "e.mcap").write_bytes(b"")
    r = runner.invoke(app, ["run", str(tmp_path / "e.mcap"), "--out", str(out)])
    assert r.exit_code == 2 and "e.mcap: empty file (0 bytes), not a log" in r.output and not out.exists()


def test_two_runs_into_one_folder_are_refused_and_a_killed_one_leaves_no_lock(tmp_path: Path, discovery_log: Path):
    """Two opal runs into one DIR both claimed its stages and wrote the same artifacts. The second is
    refused in one line; a holder killed outright leaves nothing to clear."""
    import os
    import signal

    out = tmp_path / "out"
    out.mkdir()
    with pl.run_lock(out):
        with pytest.raises(OutputError, match=rf"^{out}: another opal run is writing into this folder"):
            with pl.run_lock(out):
                pass
        with pytest.raises(OutputError, match="another opal run"):
            pl.run_pipeline([discovery_log], out)
    assert list(out.iterdir()) == []                                             # nothing run, no lock file
    root = Path(__file__).resolve().parents[2]
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom pathlib import Path\n"
                               "import stages.pipeline as pl\nwith pl.run_lock(Path(sys.argv[1])):\n"
                               "    print('held', flush=True)\n    time.sleep(60)\n", str(out)],
                              stdout=subprocess.PIPE, text=True, cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)})
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(OutputError, match="another opal run is writing"):
            with pl.run_lock(out):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with pl.run_lock(out):
        pass


def test_the_dry_run_says_which_stages_a_run_would_refuse(discovery_log: Path, tmp_path: Path):
    """The plan said 'run … new' where the run then failed: an output there that opal run did not
    make, a file in the place of a log's folder."""
    out = tmp_path / "out"
    (out / "x").mkdir(parents=True)
    (out / "x" / "tracks.parquet").write_bytes(b"mine")
    shutil.copy(discovery_log, tmp_path / "x.mcap")
    r = runner.invoke(app, ["run", str(tmp_path / "x.mcap"), "--out", str(out), "--dry-run"])
    assert r.exit_code == 0, r.output
    # the plan's words are the run's refusal (one text for both), with the file's name for its path
    assert re.search(r"^fail +x\.mcap +track +refused: tracks\.parquet: already exists and was not made by opal's "
                     r"stage runner: no \.opal/track\.json beside it \(use --force to overwrite\)", r.output,
                     re.M), r.output
    assert re.search(r"^run +x\.mcap +ingest +new", r.output, re.M) and "1 will fail" in r.output
    (out / "x" / ".opal").mkdir()
    (out / "x" / ".opal" / "track.json").write_text("{")             # a damaged record is named as such
    r = runner.invoke(app, ["run", str(tmp_path / "x.mcap"), "--out", str(out), "--dry-run"])
    assert re.search(r"^fail +x\.mcap +track +refused: tracks\.parquet: already exists, and whether opal's stage "
                     r"runner made it cannot be told: its record \.opal/track\.json is not valid JSON \(use --force "
                     r"to overwrite\)", r.output, re.M), r.output
    shutil.rmtree(out / "x" / ".opal")
    run = runner.invoke(app, ["run", str(tmp_path / "x.mcap"), "--out", str(out)])
    assert run.exit_code == 1 and "tracks.parquet: already exists and was not made by opal" in run.output
    shutil.rmtree(out / "x")
    (out / "x").write_text("a file")
    r = runner.invoke(app, ["run", str(tmp_path / "x.mcap"), "--out", str(out), "--dry-run"])
    assert re.search(rf"^fail +x\.mcap +\(log\) +error: {out / 'x'}: cannot create folder \(a file is there\)",
                     r.output, re.M), r.output


def test_a_fleet_output_of_an_earlier_run_is_said_to_be_earlier(done: Path, logs: Path, tmp_path: Path):
    """A run over the discovery log alone into the folder of a run with a babbling log and
    --distances left DIR/actions.json and DIR/shape_distances.parquet as they were (never replaced
    without --force), with nothing to tell that they were not this run's."""
    out = _copy(done, tmp_path)
    before = (out / "actions.json").read_bytes()
    with pytest.warns(UserWarning) as said:
        rep = pl.run_pipeline([logs / "a_discovery.mcap"], out)
    assert not rep.failed and (out / "actions.json").read_bytes() == before
    lines = sorted(str(w.message) for w in said if "from an earlier run" in str(w.message))
    assert lines == [f"{out / 'actions.json'}: from an earlier run; this run made no actions.json, so it is left "
                     "as it was",
                     f"{out / 'shape_distances.parquet'}: from an earlier run; this run made no "
                     "shape_distances.parquet, so it is left as it was"]


def test_a_folder_logs_hash_frames_each_file_by_its_path_and_size(tmp_path: Path):
    """A rosbag2 folder's hash ran its files' names and contents together: a file 'ab' holding 'c'
    and a file 'a' holding 'bc' hashed alike, and so did a file moved into a subfolder."""
    def bag(name: str, files: dict[str, str]) -> Path:
        d = tmp_path / name
        for rel, text in files.items():
            (d / rel).parent.mkdir(parents=True, exist_ok=True)
            (d / rel).write_text(text)
        return d

    hashes = [pl.log_hash(bag(n, f), tmp_path / "f", remember=False) for n, f in (
        ("one", {"ab": "c"}), ("two", {"a": "bc"}), ("three", {"x/ab": "c"}), ("four", {"ab": "c"}))]
    assert len(set(hashes[:3])) == 3 and hashes[3] == hashes[0]


def test_a_cached_stage_says_its_warnings_again(discovery_log: Path, tmp_path: Path):
    """A cached re-run printed none of the stages' warnings, though the artifacts they describe are the
    same: each manifest keeps what its stage said, and a cached step says it again."""
    import warnings

    rp = pl.load_run_params(overrides={"discovery": {"delta_T": 0.01}})    # nothing tracks: models warn
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = pl.run_log(discovery_log, tmp_path / "d", rp)
        again = pl.run_log(discovery_log, tmp_path / "d", rp)
    assert first.error is None and again.error is None and not again.ran
    assert first.warnings and again.warnings == first.warnings, (first.warnings, again.warnings)
    assert pl.read_manifest(tmp_path / "d", "models")["warnings"] == [w for w in first.warnings
                                                                     if w.startswith("models: ")]


def test_log_entries_set_a_logs_own_parameters(tmp_path: Path):
    """`[[log]]` entries: a fixed laser's profile for the logs they match, the run's tables for the
    rest (parameters were per run: a fixed-laser and a moving-robot log needed two runs, and two class
    sets). Checked when read; tables the fleet's steps read cannot be set per log."""
    f = tmp_path / "p.toml"
    f.write_text('[discovery]\ndelta_T = 0.9\n\n[[log]]\nmatch = "*leg_tracker/*"\n[log.ingest]\n'
                 'pose = "static:0,0,0"\n[log.discovery]\nrim_width = 1\n\n[[log]]\nmatch = "p1.bag"\n'
                 '[log.discovery]\nrim_width = 2\n')
    rp = pl.load_run_params(f)
    assert rp["discovery"].delta_T == 0.9 and rp["discovery"].rim_width == 3
    fixed = rp.for_log(Path("data/leg_tracker/p1.bag"))          # both entries, in file order
    assert (fixed["discovery"].rim_width, fixed["discovery"].delta_T, fixed["ingest"].pose) == (2, 0.9,
                                                                                               "static:0,0,0")
    other = rp.for_log(tmp_path / "intel.log.gz")
    assert other.tables == rp.tables and other.for_log("x") is other
    assert rp.for_log(Path("elsewhere/leg_tracker/a.bag"))["discovery"].rim_width == 1
    for body, said in (('[[log]]\n[log.discovery]\nrim_width = 1\n', r"\[\[log\]\] 1: needs match"),
                       ('[[log]]\nmatch = "*"\n[log.shapes]\nepsilon = 0.1\n', r"shapes cannot be set per log"),
                       ('[[log]]\nmatch = "*"\n[log.discovery]\nrim_widht = 1\n', r"\[\[log\]\] 1 \(match '\*'\) "
                                                                                  r"\[discovery\].*rim_widht")):
        f.write_text(body)
        with pytest.raises(ParameterError, match=said):
            pl.load_run_params(f)


def test_a_log_entry_changes_only_its_logs_keys(logs: Path, tmp_path: Path):
    base = pl.load_run_params()
    f = tmp_path / "p.toml"
    f.write_text('[[log]]\nmatch = "a_*"\n[log.discovery]\nrim_width = 1\n')
    rp = pl.load_run_params(f)
    a, b = logs / "a_discovery.mcap", logs / "b_babbling.mcap"
    for log, changed in ((a, True), (b, False)):
        before = {st.stage: st.key for st in pl.plan_log(log, tmp_path / "w" / log.stem, base, remember=False).steps}
        after = {st.stage: st.key for st in pl.plan_log(log, tmp_path / "w" / log.stem, rp, remember=False).steps}
        assert before["ingest"] == after["ingest"]
        assert (before["individuate"] != after["individuate"]) == changed, log


def test_log_entries_hold_for_a_logs_resolved_path_once_pinned(tmp_path: Path, monkeypatch):
    """With --scheduler the logs go to the workers as resolved paths: a relative match ("logs/fixed_*")
    matched none of them, and the cluster ran those logs with the run's tables (R21)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "logs").mkdir()
    f = tmp_path / "p.toml"
    f.write_text('[[log]]\nmatch = "logs/fixed_*"\n[log.discovery]\nrim_width = 1\n')
    rp = pl.load_run_params(f)
    given = Path("logs/fixed_a.mcap")
    assert rp.for_log(given)["discovery"].rim_width == 1
    assert rp.for_log(given.resolve())["discovery"].rim_width == 3          # the match is on the path given
    pinned = rp.pinned([given, Path("logs/other.mcap")])
    assert pinned.for_log(given.resolve())["discovery"].rim_width == 1
    assert pinned.for_log(given)["discovery"].rim_width == 1
    assert pinned.for_log(Path("logs/other.mcap").resolve())["discovery"].rim_width == 3
    assert pinned.tables == rp.tables


def test_the_command_line_beats_a_log_entry(tmp_path: Path):
    """--command-topic (an override) was silently overridden by a [[log]] entry's [log.filters] (R21)."""
    f = tmp_path / "p.toml"
    f.write_text('[[log]]\nmatch = "*.bag"\n[log.filters]\ncommand_topic = "/teleop"\n[log.discovery]\n'
                 'rim_width = 1\n')
    rp = pl.load_run_params(f, {"filters": {"command_topic": "/cmd_vel"}})
    mine = rp.for_log("a.bag")
    assert mine["filters"].command_topic == "/cmd_vel" and mine["discovery"].rim_width == 1
    assert rp.for_log("a.mcap")["filters"].command_topic == "/cmd_vel"
    assert rp.pinned(["a.bag"]).for_log(Path("a.bag").resolve())["filters"].command_topic == "/cmd_vel"
    # two entries valid alone but not together: refused at the log, naming the file
    f.write_text('[[log]]\nmatch = "*a*"\n[log.structural]\nmin_scans = 20\n[[log]]\nmatch = "*b*"\n'
                 '[log.structural]\nmax_scans = 10\n')
    with pytest.raises(ParameterError, match=rf"{f}: the \[\[log\]\] entries for ab.mcap \[structural\]"):
        pl.load_run_params(f).for_log("ab.mcap")


def test_the_mixed_fleet_file_gives_the_fixed_lasers_the_stationary_profile():
    """data/params/mixed_fleet.toml's fixed-laser entry holds stationary.toml's values, for the
    leg_tracker bags only."""
    from stages.discovery_params import load_params

    root = Path(__file__).resolve().parents[2]
    rp = pl.load_run_params(root / "data" / "params" / "mixed_fleet.toml")
    fixed = rp.for_log("../shared/data/real/leg_tracker/positive_1_sequence.bag")
    profile = load_params(root / "data" / "params" / "stationary.toml")
    assert fixed["discovery"] == profile and fixed["ingest"].pose == "static:0,0,0"
    moving = rp.for_log("../shared/data/real/carmen/intel-corrected.log.gz")
    assert moving.tables == pl.load_run_params().tables
