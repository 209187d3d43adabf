"""Artifact identities: a folder whose artifacts come from different runs is refused, not joined."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.artifacts import artifact_id, check_made_from, input_id, read_metadata
from stages.discovery_params import DiscoveryParams
from stages.errors import InputError
from stages.individuate import individuate
from stages.perceive_shapes import learn_shapes
from stages.structural import StructuralWarning, build_models, load_models
from stages.track import track

runner = CliRunner()


def _discover(scans: Path, out: Path, **params: float) -> Path:
    p = DiscoveryParams(**params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        individuate(scans, out, p, force=True)
        track(out, p, force=True)
    return out


@pytest.fixture(scope="module")
def folder(discovery_scans: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 30 s discovery log's snapshots and tracks, the scan table outside the folder (the README's
    ``out/scans.parquet`` beside ``out/disc``)."""
    return _discover(discovery_scans, tmp_path_factory.mktemp("prov") / "disc")


def test_artifact_id_is_a_hash_of_name_version_params_and_source():
    a = artifact_id("tracks", {"delta_T": 1.0}, {"snapshots_id": "x"})
    assert a == artifact_id("tracks", {"delta_T": 1.0}, {"snapshots_id": "x"}) and len(a) == 32
    assert len({a, artifact_id("track_relations", {"delta_T": 1.0}, {"snapshots_id": "x"}),
                artifact_id("tracks", {"delta_T": 2.0}, {"snapshots_id": "x"}),
                artifact_id("tracks", {"delta_T": 1.0}, {"snapshots_id": "y"})}) == 4


def test_each_stage_records_the_ids_of_the_artifacts_it_read(folder: Path, discovery_scans: Path):
    scans_id = input_id(discovery_scans)
    assert scans_id and read_metadata(discovery_scans)["source"]["sha256_first_mib"]
    snap = read_metadata(folder / "snapshots.parquet")
    assert snap["source"]["scans_id"] == scans_id and snap["source"]["scans"] == str(discovery_scans)
    assert read_metadata(folder / "labels.parquet")["source"]["scans_id"] == scans_id
    tr = read_metadata(folder / "tracks.parquet")
    assert tr["source"]["snapshots_id"] == snap["id"] == input_id(folder / "snapshots.parquet")
    assert tr["id"] != read_metadata(folder / "track_relations.parquet")["id"]


def test_the_same_run_again_gives_the_same_ids(folder: Path, discovery_scans: Path, tmp_path: Path):
    again = _discover(discovery_scans, tmp_path / "again")
    for name in ("snapshots", "labels", "grid", "tracks", "track_relations"):
        assert input_id(again / f"{name}.parquet") == input_id(folder / f"{name}.parquet"), name
    other = _discover(discovery_scans, tmp_path / "other", delta_I=0.2)
    assert input_id(other / "snapshots.parquet") != input_id(folder / "snapshots.parquet")
    assert input_id(other / "tracks.parquet") != input_id(folder / "tracks.parquet")


def test_a_copied_folder_is_still_consistent(folder: Path, tmp_path: Path):
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    res = learn_shapes(copy)
    assert res.models and read_metadata(copy / "shapes.parquet")["source"]["tracks_id"] == \
        input_id(folder / "tracks.parquet")


def test_snapshots_re_made_under_old_tracks_are_refused(folder: Path, discovery_scans: Path, tmp_path: Path):
    """individuate re-run with other parameters and track not: the old tracks name snapshot ids of
    the old table. learn-shapes and build-models refuse the folder, write nothing and say what to re-run."""
    stale = tmp_path / "stale"
    shutil.copytree(folder, stale)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        individuate(discovery_scans, stale, DiscoveryParams(delta_I=0.2), force=True)
    why = (f"{stale / 'tracks.parquet'}: made from another snapshots table than {stale / 'snapshots.parquet'} "
           f"(run `opal track {stale} --force` after individuate)")
    with pytest.raises(InputError) as err:
        learn_shapes(stale)
    assert str(err.value) == why
    with pytest.raises(InputError) as err:
        build_models(stale)
    assert str(err.value) == why
    for command in (["learn-shapes", str(stale)], ["build-models", str(stale)]):
        r = runner.invoke(app, command)
        assert r.exit_code == 2 and r.output == f"opal: error: {why}\n", r.output
    assert not (stale / "shapes.parquet").exists() and not (stale / "models.parquet").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        track(stale, DiscoveryParams(delta_I=0.2), force=True)
    assert learn_shapes(stale).models


def test_another_logs_scan_table_is_refused(folder: Path, tmp_path: Path):
    from simulator.scenario import simulate
    from stages.ingest import ingest

    log = tmp_path / "seed2.mcap"
    simulate("discovery", 2, log, duration=5.0)
    other = ingest(log, tmp_path / "scans2.parquet") and tmp_path / "scans2.parquet"
    with pytest.raises(InputError, match=r"snapshots.parquet: made from another scans table than .*scans2.parquet "
                                         r"\(give the scan table they were made from with --scans"):
        learn_shapes(folder, scans=other)
    r = runner.invoke(app, ["build-models", str(folder), "--scans", str(other)])
    assert r.exit_code == 2 and "made from another scans table" in r.output and r.output.count("\n") == 1


def test_build_models_finds_the_scan_table_the_snapshots_were_made_from(folder: Path, tmp_path: Path):
    """The README's layout: the scan table beside the folder, not in it. build-models finds it through
    the snapshots' source, and the models load from the one they record."""
    work = tmp_path / "disc"
    shutil.copytree(folder, work)
    assert not (work / "scans.parquet").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StructuralWarning)
        rep = build_models(work)
    md = read_metadata(work / "models.parquet")
    assert md["source"]["scans"] == read_metadata(work / "snapshots.parquet")["source"]["scans"]
    assert md["source"]["snapshots_id"] == input_id(work / "snapshots.parquet")
    table, models = load_models(work)
    assert table.num_rows == len(models) == len(rep.models)


def test_a_models_table_over_another_scan_table_is_refused(discovery_scans: Path, tmp_path: Path):
    """The folder's own scan table (the one its models record) replaced by another: refused."""
    work = tmp_path / "disc"
    work.mkdir()
    shutil.copy(discovery_scans, work / "scans.parquet")
    _discover(work / "scans.parquet", work)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StructuralWarning)
        build_models(work)
    (work / "scans.parquet").write_bytes((work / "labels.parquet").read_bytes())   # another table in its place
    with pytest.raises(InputError, match="models.parquet: made from another scans table than"):
        load_models(work)


def test_artifacts_without_ids_pass_the_check(tmp_path: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    for name in ("a", "b"):
        pq.write_table(pa.table({"x": [1]}), tmp_path / f"{name}.parquet")
    check_made_from(tmp_path / "a.parquet", "b", tmp_path / "b.parquet", "nothing")
    assert input_id(tmp_path / "a.parquet") is None


def test_the_scan_table_is_the_one_whose_id_the_snapshots_record(folder: Path, discovery_scans: Path,
                                                                tmp_path: Path):
    """Of the folder's own scans.parquet and the table the snapshots record, the one with the recorded id:
    a run folder moved away finds its own copy even when a new table lies at the recorded path (the
    models stage of `opal run` was refused so), and a foreign table in the folder does not hide the
    recorded one. build-models and load_models choose alike (load_models refused models built fine)."""
    from stages.ingest import IngestParams, ingest
    from stages.perceive_shapes import scans_path

    other = tmp_path / "other.parquet"
    ingest(_log_of(discovery_scans), other, IngestParams(pose_tolerance=0.3))   # another table of the same log
    assert input_id(other) != input_id(discovery_scans)
    # a foreign table in the folder: the recorded one is chosen, and models load from it too
    work = tmp_path / "asym"
    shutil.copytree(folder, work)
    shutil.copy(other, work / "scans.parquet")
    assert scans_path(work) == discovery_scans
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StructuralWarning)
        build_models(work)
    table, models = load_models(work)
    assert table.num_rows == len(models)
    assert read_metadata(work / "models.parquet")["source"]["scans"] == str(discovery_scans)
    # a folder with its own copy: that copy, also when the recorded path now holds another table
    from stages.perceive_shapes import recorded_input

    moved = tmp_path / "moved"
    shutil.copytree(folder, moved)
    shutil.copy(discovery_scans, moved / "scans.parquet")
    assert scans_path(moved) == moved / "scans.parquet"
    src = dict(read_metadata(moved / "snapshots.parquet")["source"], scans=str(other))
    assert recorded_input(moved / "scans.parquet", src, "scans") == moved / "scans.parquet"
    (moved / "scans.parquet").unlink()          # none of its own: the recorded table, whatever it holds
    assert recorded_input(moved / "scans.parquet", src, "scans") == other


def _log_of(scans: Path) -> Path:
    return Path(read_metadata(scans)["source"]["path"])


def test_the_discovery_evaluation_refuses_a_folder_of_mixed_runs(folder: Path, discovery_scans: Path,
                                                                 tmp_path: Path):
    """opal evaluate discovery joined old tracks to re-made snapshots (MOTA −0.30 on a 30 s log)."""
    from stages.evaluate import load_discovery_inputs

    stale = tmp_path / "stale"
    shutil.copytree(folder, stale)
    shutil.copy(discovery_scans, stale / "scans.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        individuate(stale / "scans.parquet", stale, DiscoveryParams(delta_I=0.2), force=True)
    with pytest.raises(InputError, match="tracks.parquet: made from another snapshots table"):
        load_discovery_inputs(stale, _log_of(discovery_scans))


def test_a_relative_scan_table_is_found_from_another_working_directory(discovery_scans: Path, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch):
    """The README's real-log layout: the scan table beside the folder, named relative to where the stages
    ran. The snapshots record it absolute, so learn-shapes run from elsewhere still finds it."""
    work = tmp_path / "w"
    work.mkdir()
    shutil.copy(discovery_scans, work / "p1.parquet")
    monkeypatch.chdir(work)
    _discover(Path("p1.parquet"), Path("disc"))
    assert read_metadata(work / "disc" / "snapshots.parquet")["source"]["scans"] == str(work / "p1.parquet")
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert learn_shapes(work / "disc", force=True).models
    # gone from both places: the message names both
    (work / "p1.parquet").rename(work / "moved.parquet")
    with pytest.raises(InputError, match=r"disc/scans.parquet: no such file, nor .*w/p1.parquet, \(the scan table"):
        learn_shapes(work / "disc", force=True)
    # the folder's own table, named relative when it was made, is named once when it is gone
    monkeypatch.chdir(work)
    shutil.copy(discovery_scans, work / "own.parquet")
    (work / "own").mkdir()
    shutil.move(str(work / "own.parquet"), str(work / "own" / "scans.parquet"))
    _discover(Path("own/scans.parquet"), Path("own"))
    (work / "own" / "scans.parquet").rename(work / "gone.parquet")
    with pytest.raises(InputError, match=r"own/scans.parquet: no such file \(the scan table the snapshots"):
        learn_shapes(Path("own"), force=True)


def test_tracks_record_the_individuation_parameters_their_snapshots_were_made_with(discovery_scans: Path,
                                                                                   tmp_path: Path):
    """individuate with rim_width 1 and l_free -0.75, then track with the defaults: the tracks record the
    snapshots' individuation parameters (which tracking does not read) and their own tracking ones."""
    out = tmp_path / "d"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        individuate(discovery_scans, out, DiscoveryParams(rim_width=1, l_free=-0.75), force=True)
        track(out, DiscoveryParams(delta_T=0.8), force=True)
    made = read_metadata(out / "tracks.parquet")["params"]
    assert (made["rim_width"], made["l_free"], made["delta_T"]) == (1, -0.75, 0.8)
    assert read_metadata(out / "track_relations.parquet")["params"] == made
