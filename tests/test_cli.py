"""The CLI through Typer's CliRunner: commands run, errors are one line with a non-zero exit."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from tests.handlers import default_handlers

runner = CliRunner()


def test_simulate_and_ingest(tmp_path: Path):
    log = tmp_path / "t.mcap"
    r = runner.invoke(app, ["simulate", "tasks", "--seed", "2", "--out", str(log), "--duration", "2"])
    assert r.exit_code == 0, r.output
    assert "24 scans" in r.output and log.exists()
    out = tmp_path / "s.parquet"
    r = runner.invoke(app, ["ingest", str(log), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"{out}: 24 scans" in r.output
    # a duration past the end of the scenario's programme (spin, then wait 10 s) is said, not silently cut
    r = runner.invoke(app, ["simulate", "tasks", "--out", str(tmp_path / "long.mcap"), "--duration", "60"])
    assert r.exit_code == 0, r.output
    assert "opal: warning: tasks: its programme ended at" in r.output and "before --duration 60 s" in r.output


def test_simulate_set_overrides_a_parameter_table(tmp_path: Path):
    """--set TABLE.KEY=VALUE: the log is simulated with it and records it; a bad item is one line,
    exit 2, and writes nothing."""
    import json

    from stages.mcap_io import opal_metadata

    log = tmp_path / "t.mcap"
    r = runner.invoke(app, ["simulate", "tasks", "--out", str(log), "--duration", "1", "--set",
                            "localisation.trans_sigma=0", "--set", "localisation.heading_sigma=0.0"])
    assert r.exit_code == 0, r.output
    meta = opal_metadata(log)
    assert json.loads(meta["overrides"]) == {"localisation": {"trans_sigma": 0, "heading_sigma": 0.0}}
    assert json.loads(meta["params"])["localisation"]["trans_sigma"] == 0.0
    for item, why in (("localisation.trans_sigma=abc", "'abc' is not a TOML value"),
                      ("step.duration=1", "expected TABLE.KEY=VALUE with TABLE one of laser, robot, localisation"),
                      ("trans_sigma=0", "expected TABLE.KEY=VALUE"),
                      ("localisation.nosuch=1", "unknown parameter(s) nosuch for LocalisationParams"),
                      ("localisation.trans_sigma=-1", "LocalisationParams.trans_sigma = -1.0 is below its minimum")):
        out = tmp_path / "bad.mcap"
        r = runner.invoke(app, ["simulate", "tasks", "--out", str(out), "--duration", "1", "--set", item])
        assert r.exit_code == 2 and r.output.strip().count("\n") == 0 and why in r.output, (item, r.output)
        assert not out.exists()


def test_errors_are_one_line(tmp_path: Path):
    r = runner.invoke(app, ["ingest", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o.parquet")])
    assert r.exit_code == 2
    assert r.output.strip().count("\n") == 0 and "opal: error:" in r.output and "no such file" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["ingest", str(tmp_path / "a.mcap"), "--out", str(tmp_path / "o.parquet"),
                            "--bad-reading", "drop"])
    assert r.exit_code == 2 and r.output.strip().count("\n") == 0, r.output
    assert r.output == "opal: error: --bad-reading 'drop'; valid: no_return, no_reading\n", r.output
    # a refused option value is said by the option, not by the field behind it (R19)
    r = runner.invoke(app, ["ingest", str(tmp_path / "a.mcap"), "--out", str(tmp_path / "o.parquet"),
                            "--pose-tolerance", "-1"])
    assert r.exit_code == 2 and r.output == "opal: error: --pose-tolerance -1.0 is below its minimum 0.0 s\n"
    r = runner.invoke(app, ["learn-actions", str(tmp_path / "a.mcap"), "--out", str(tmp_path / "a.json"),
                            "--trial-gap", "-1"])
    assert r.exit_code == 2 and r.output == "opal: error: --trial-gap -1.0 is below its minimum 0.01 s\n", r.output
    r = runner.invoke(app, ["simulate", "nowhere", "--out", str(tmp_path / "x.mcap")])
    assert r.exit_code == 2 and "unknown scenario 'nowhere'" in r.output
    assert not (tmp_path / "x.mcap").exists()
    r = runner.invoke(app, ["simulate", "tasks", "--seed", "-1", "--out", str(tmp_path / "x.mcap")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert "seed must be a non-negative integer" in r.output and r.output.strip().count("\n") == 0
    assert not (tmp_path / "x.mcap").exists()


def test_scenarios_listed():
    """One line per scenario, the names padded to the longest, each duration an upper bound."""
    r = runner.invoke(app, ["scenarios"])
    lines = r.output.splitlines()
    assert r.exit_code == 0 and lines[0].startswith("babbling         up to   640 s  thirty 20-second trials")
    assert {ln.split()[0] for ln in lines} >= {"discovery", "discovery_twins", "circling_quick", "tasks"}
    assert len({ln.index(" up to ") for ln in lines}) == 1


def test_simulate_counts_objects_and_their_placements(tmp_path: Path):
    """circling places each of its objects several times (one entity per observation)."""
    sc = tmp_path / "c.toml"
    sc.write_text('[scenario]\nduration = 5\n[[wall]]\npoints = [[-3, -3], [3, -3], [3, 3], [-3, 3]]\nclosed = true\n'
                  '[circling]\nobjects = ["recycle-bin"]\nobservations = 2\n')
    r = runner.invoke(app, ["simulate", str(sc), "--out", str(tmp_path / "c.mcap")])
    assert r.exit_code == 0 and ", 1 object (2 placements), 0 pedestrians, seed 1" in r.output, r.output
    r = runner.invoke(app, ["simulate", "tasks", "--out", str(tmp_path / "t.mcap")])
    assert r.exit_code == 0 and ", 1 object, 0 pedestrians, seed 1" in r.output, r.output


def test_demo_runs(tmp_path: Path):
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--duration", "30"])
    assert r.exit_code == 0, r.output
    assert "scans: 360" in r.output and "beam labels:" in r.output
    assert "trackers over" in r.output and "false dynamic rate" in r.output
    for name in ("discovery/fig_4_1_scan359.png", "discovery/fig_4_6.png", "discovery/overlay.mcap",
                 "report/discovery/results.json"):
        assert (tmp_path / name).exists(), name


def test_a_failed_demo_leaves_none_of_its_steps_outputs(tmp_path: Path):
    """The demo's steps each write their outputs; when a later one fails (a log too short to compare
    with the truth, or for the figures), the earlier ones' outputs go too, and an earlier result is
    refused before any work."""
    for duration, line in (("3", "no object or pedestrian appears"), ("0.1", "too short for the demo's figures")):
        r = runner.invoke(app, ["demo", "--out", str(tmp_path / "d"), "--duration", duration])
        assert r.exit_code == 2 and line in r.output and "Traceback" not in r.output, r.output
        assert not (tmp_path / "d").exists()
    mine = tmp_path / "e" / "scans.parquet"
    mine.parent.mkdir()
    mine.write_text("mine")
    r = runner.invoke(app, ["demo", "--out", str(tmp_path / "e"), "--duration", "30"])
    assert r.exit_code == 2 and f"{mine}: already exists" in r.output
    assert [p.name for p in (tmp_path / "e").iterdir()] == ["scans.parquet"] and mine.read_text() == "mine"


def test_a_failed_command_leaves_no_folder_it_made(tmp_path: Path):
    """The output folders a command makes are removed when it fails while they are still empty;
    those that hold something, and those of a command that succeeds, are kept."""
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a log")
    for args in (["ingest", str(bad), "--out", str(tmp_path / "a" / "b" / "scans.parquet")],
                 ["individuate", str(bad), "--out", str(tmp_path / "a" / "b")],
                 ["learn-actions", str(bad), "--out", str(tmp_path / "a" / "b" / "actions.json")],
                 ["simulate", "tasks", "--seed", "-1", "--out", str(tmp_path / "a" / "b" / "x.mcap")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and "opal: error:" in r.output, (args, r.output)
        assert not (tmp_path / "a").exists(), args
    keep = tmp_path / "a" / "keep"
    keep.mkdir(parents=True)
    (keep / "mine.txt").write_text("mine")
    r = runner.invoke(app, ["ingest", str(bad), "--out", str(keep / "new" / "scans.parquet")])
    assert r.exit_code == 2 and not (keep / "new").exists() and (keep / "mine.txt").read_text() == "mine"
    r = runner.invoke(app, ["simulate", "tasks", "--seed", "2", "--duration", "1", "--out",
                            str(tmp_path / "c" / "d" / "t.mcap")])
    assert r.exit_code == 0 and (tmp_path / "c" / "d" / "t.mcap").is_file()


@pytest.mark.parametrize("command", ["track", "learn-shapes", "build-models", "classify"])
@pytest.mark.parametrize("broken", ["snapshots.parquet", "tracks.parquet", "shapes.parquet"])
def test_folder_stages_refuse_a_broken_artifact_in_one_line(command, broken, tmp_path):
    """A folder stage given an input artifact that is not Parquet: one line naming it, exit 2, no output."""
    for name in ("scans.parquet", "snapshots.parquet", "tracks.parquet", "shapes.parquet"):
        (tmp_path / name).write_bytes(b"PAR1" if name != broken else b"x\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    r = runner.invoke(app, [command, str(tmp_path), "--force"])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and r.output.count("\n") == 1 and "not a Parquet file" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("toml, why", [
    ('[scenario]\nname = "x"\n[[wall]]\npoints = [[0, 0], [1, 0]]\n',
     "the robot programme is empty (no [[step]], [babbling] or [circling])"),
    ('[scenario]\nname = "x"\n[[wall]]\npoints = [[0, 0]]\n[[step]]\ntype = "wait"\nduration = 1\n',
     "a [[wall]] needs at least two points, got 1")])
def test_simulate_refuses_a_scenario_that_records_nothing(toml, why, tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(toml)
    r = runner.invoke(app, ["simulate", str(sc), "--out", str(tmp_path / "x.mcap")])
    assert r.exit_code == 2 and f"{sc}: {why}" in r.output and r.output.count("\n") == 1
    assert not (tmp_path / "x.mcap").exists()


def test_evaluate_refuses_params_a_section_does_not_take(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text("delta_I = 0.4\n")
    log = tmp_path / "b.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")
    r = runner.invoke(app, ["evaluate", "actions", str(log), "--params", str(p), "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "--params overrides the discovery parameters, which the actions section" in r.output
    assert not (tmp_path / "r").exists()



@pytest.mark.parametrize("args, message", [
    (["--params", "p.toml"], "--params applies to one section (`opal evaluate SECTION LOG_OR_DIR --params p.toml`)"),
    (["--work", "w"], "--work applies to one section"),
    (["discovery", "x.mcap", "--quick"], "--quick applies only to the reproduction (`opal evaluate` with no "
                                         "SECTION), not to the discovery section"),
    (["tasks", "--sections", "tasks"], "--sections applies only to the reproduction"),
    (["discovery"], "opal evaluate discovery needs a LOG_OR_DIR"),
    (["--refine-poses", "map"], "--refine-poses applies to one section (`opal evaluate SECTION LOG_OR_DIR "
                                "--refine-poses map`)"),
    (["actions", "x.mcap", "--refine-poses", "map"], "--refine-poses applies to the discovery and classes "
                                                     "sections, not to the actions section"),
    (["discovery", "x.mcap", "--refine-poses", "icp"], "--refine-poses 'icp'; valid: none, map"),
])
def test_evaluate_refuses_an_option_it_would_ignore(args, message, tmp_path, monkeypatch):
    """`opal evaluate --params FILE` ran the whole reproduction with the defaults, saying nothing."""
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["evaluate", *args, "--out", "r"])
    assert r.exit_code == 2 and message in r.output and r.output.count("\n") == 1
    assert not (tmp_path / "r").exists() and not (tmp_path / "report").exists()

def test_an_output_that_cannot_be_written_is_one_line_naming_it(tmp_path):
    log = tmp_path / "t.mcap"
    assert runner.invoke(app, ["simulate", "tasks", "--out", str(log), "--duration", "1"]).exit_code == 0
    dest = Path("/proc") / "opal-scans.parquet"       # a folder no file can be made in (Linux)
    r = runner.invoke(app, ["ingest", str(log), "--out", str(dest)])
    assert r.exit_code == 2 and f"{dest}: cannot write there" in r.output and r.output.count("\n") == 1


def test_progress_line_counts_work_and_shows_speed_only_when_asked(capsys, monkeypatch) -> None:
    from opal_cli.app import Progress

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    groups = Progress("build-models", 0, "snapshot groups", speed=False)
    groups(0, 8)                    # the total, once known
    groups(2)
    sim = Progress("simulate x", 100.0, "s")
    sim(50.0)
    sim.close()
    err = capsys.readouterr().err
    assert f"\rbuild-models [{'#' * 7:<30}] 2/8 snapshot groups\rsimulate" in err
    assert "×" not in err.split("simulate")[0]
    assert f"simulate x [{'#' * 15:<30}]     50.0/100 s (" in err and err.endswith("×)\n")


def test_progress_is_silent_off_a_terminal(capsys, monkeypatch) -> None:
    from opal_cli.app import Progress

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    bar = Progress("build-models", 3, "snapshot groups", speed=False)
    bar(1)
    bar.close()
    assert capsys.readouterr().err == ""


def test_inspect_prints_what_an_artifact_is_and_fails_on_a_schema_mismatch(tmp_path: Path):
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from stages.artifacts import write_table
    from stages.track import TRACKS_SCHEMA

    good = write_table(pa.table({"tracker_id": [1], "snapshot_id": [2], "scan_index": [0], "time_ns": [5]}),
                       tmp_path / "tracks.parquet", TRACKS_SCHEMA, "tracks", params={"delta_T": 1.0})
    r = runner.invoke(app, ["inspect", str(good)])
    assert r.exit_code == 0, r.output
    assert r.output.splitlines()[0].startswith(f"{good}: tracks (opal ") and "schema as declared" in r.output
    assert "  params  delta_T = 1.0" in r.output
    r = runner.invoke(app, ["inspect", "--json", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert [d["artifact"] for d in json.loads(r.output)] == ["tracks"]
    bad = tmp_path / "sub" / "tracks.parquet"
    bad.parent.mkdir()
    pq.write_table(pa.table({"tracker_id": [1]}).replace_schema_metadata({b"opal:artifact": b"tracks"}), bad)
    r = runner.invoke(app, ["inspect", str(bad.parent)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.output.splitlines()[-1] == f"opal: error: {bad}: columns differ from the declared tracks schema"
    r = runner.invoke(app, ["inspect", str(tmp_path / "missing.parquet")])
    assert r.exit_code == 2 and r.output.strip() == f"opal: error: {tmp_path / 'missing.parquet'}: no such file"


def test_output_cut_short_by_its_reader_ends_quietly(tmp_path: Path):
    """``opal inspect DIR | head -1``: the pipe closes under the writer; no error line, no traceback, the
    shell's code for SIGPIPE (141)."""
    import subprocess

    import pyarrow as pa

    from stages.artifacts import write_table
    from stages.track import TRACKS_SCHEMA

    t = pa.table({"tracker_id": [1], "snapshot_id": [2], "scan_index": [0], "time_ns": [5]})
    for k in range(300):            # ~120 kB of --details output: more than a pipe holds
        write_table(t, tmp_path / f"t{k:03d}.parquet", TRACKS_SCHEMA, "tracks", params={"delta_T": 1.0})
    proc = subprocess.Popen([sys.executable, "-m", "opal_cli.main", "inspect", "--details", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=Path(__file__).resolve().parents[1])
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read()
    proc.stderr.close()
    proc.wait(timeout=60)
    assert first.startswith(str(tmp_path / "t000.parquet").encode())
    assert err == b"" and proc.returncode == 141


@pytest.mark.parametrize("args", [["--help"], ["run", "--help"]])
def test_help_cut_short_by_its_reader_ends_quietly(args: list[str]):
    """``opal --help | head -1`` with the pipe closed before the help is written: no error line, 141
    as for a command's output (Typer's own handling of the closed pipe exits 1)."""
    import subprocess

    proc = subprocess.Popen([sys.executable, "-m", "opal_cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=Path(__file__).resolve().parents[1])
    proc.stdout.close()             # before the interpreter has even imported opal
    err = proc.stderr.read()
    proc.stderr.close()
    proc.wait(timeout=60)
    assert err == b"" and proc.returncode == 141


def _help_words(args: list[str]) -> str:
    r = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "300"})
    assert r.exit_code == 0, r.output
    return " ".join(r.output.translate(str.maketrans("│╭╮╰╯─", "      ")).split())


def test_help_shows_every_word_of_each_help_text():
    """Typer renders help as Markdown (ours): brackets such as ``[ingest]`` must not be taken for Rich
    markup, nor ``<log name>`` for HTML, and a docstring's line breaks must not break its sentences."""
    import re

    import typer.main

    group = typer.main.get_command(app)
    for name, cmd in group.commands.items():
        shown = _help_words([name])
        for p in cmd.params:
            for token in re.findall(r"\[[a-z_]+\]|<[^>]+>", getattr(p, "help", None) or ""):
                assert token in shown, (name, p.name, token)
    from stages.pipeline import _param_classes

    tables = " ".join(f"[{t}]" for t in _param_classes())    # every table opal run reads, and no other
    assert f"TOML file: tables {tables}" in _help_words(["run"])
    assert "DIR/<log name>/ per log" in _help_words(["run"])
    # the command list: in panels, in the order of the work, each command's first paragraph as one flowing sentence
    listing = _help_words([])
    at = [listing.index(w) for w in ("Logs simulate Simulate", "ingest Read", "scenarios List", "inspect What",
                                     "Stages, one at a time individuate Classify", "track Follow",
                                     "learn-shapes Build", "classify Classify", "build-models Group",
                                     "learn-actions Run", "The whole pipeline and the reproduction run Run",
                                     "evaluate Run", "demo The")]
    assert at == sorted(at)
    assert ("individuate Classify every reading static or dynamic against the occupancy grid and cluster each "
            "scan's dynamic readings into object snapshots.") in listing


@pytest.mark.parametrize("args, line", [
    (["run", "--bogus"], "opal: error: run: no such option: --bogus"),
    (["run"], "opal: error: run: missing argument 'logs'; see 'opal run --help'"),
    (["simulate", "tasks", "--seed", "x"], "opal: error: simulate: invalid value for '--seed'"),
    # an option's missing value has no parser context: the command is found on the command line
    (["run", "a.mcap", "--workers"],
     "opal: error: run: option '--workers' requires an argument; see 'opal run --help'"),
    (["nonesuch"], "opal: error: no such command 'nonesuch'; see 'opal --help'"),
])
def test_usage_errors_are_one_line(args: list[str], line: str, capsys: pytest.CaptureFixture[str]):
    """The console script's usage errors are one line and exit 2, as opal's own errors are (Typer's
    standalone mode, which CliRunner uses, prints a usage line and a boxed panel)."""
    from opal_cli.app import run
    assert run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(line) and err.count("\n") == 1, err


@pytest.mark.parametrize("args, option", [
    (["simulate", "tasks", "--out", "{d}/"], "'--out' / '-o'"),
    (["ingest", "a.mcap", "--out", "{d}/"], "'--out' / '-o'"),
    (["learn-actions", "a.mcap", "-o", "{d}/"], "'--out' / '-o'"),
    (["individuate", "s.parquet", "--out", "w", "--overlay", "{d}/"], "'--overlay'"),
    (["track", "w", "--overlay", "{d}/"], "'--overlay'"),
    (["track", "w", "--figure", "{d}/", "--from", "0", "--to", "1"], "'--figure'"),
])
def test_a_file_output_ending_in_a_slash_is_refused(args: list[str], option: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]):
    """``-o newdir/`` names a folder: refused in one line before any work, where pathlib would drop the
    slash and the command write a file named ``newdir``."""
    from opal_cli.app import run
    d = tmp_path / "newdir"
    assert run([a.format(d=d) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"invalid value for {option}: {d}/: names a folder; give a file name" in err, err
    assert not d.exists()


@pytest.mark.parametrize("spelled, said", [("newdir/.", "names a folder"), ("newdir/..", "names a folder"),
                                           (".", "names a folder"), ("", "an empty path")])
def test_a_file_output_spelled_as_a_folder_is_refused(spelled: str, said: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]):
    """``-o newdir/.`` wrote a file named ``newdir`` (pathlib drops the ``/.``)."""
    from opal_cli.app import run
    out = f"{tmp_path}/{spelled}" if spelled not in (".", "") else spelled      # not Path: it drops "/."
    assert run(["simulate", "tasks", "--duration", "1", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid value for '--out' / '-o': " in err and said in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_console_script_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """Through :func:`opal_cli.app.run`: help and --version exit 0, `opal` alone shows the help and exits 2 (as
    Typer's standalone mode does), a command's own error keeps its line and code, success is 0."""
    from opal_cli.app import run
    assert run(["--help"]) == 0 and "Usage: opal" in capsys.readouterr().out
    from stages.artifacts import OPAL_VERSION
    assert run(["--version"]) == 0 and capsys.readouterr().out == f"opal {OPAL_VERSION}\n"
    assert run([]) == 2
    out = capsys.readouterr()
    assert "Usage: opal" in out.out + out.err
    assert run(["ingest", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o.parquet")]) == 2
    assert capsys.readouterr().err.startswith("opal: error:")
    log = tmp_path / "t.mcap"
    assert run(["simulate", "tasks", "--out", str(log), "--duration", "1"]) == 0 and log.exists()


def _digest(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_output_is_never_an_input_a_folder_or_another_output(discovery_log: Path, tmp_path: Path):
    """Even with --force an output may not overwrite the command's input, another of its outputs or
    a folder; each is refused in one line before any work, and nothing in the folder changes."""
    log = tmp_path / "d.mcap"
    log.write_bytes(discovery_log.read_bytes())
    w = tmp_path / "w"
    for args in (["ingest", str(log), "--out", str(w / "scans.parquet")], ["individuate", str(w / "scans.parquet"),
                 "--out", str(w)], ["track", str(w)], ["learn-shapes", str(w)]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
    import pyarrow.parquet as pq

    modelless = sorted(set(pq.read_table(w / "tracks.parquet")["tracker_id"].to_pylist())
                       - set(pq.read_table(w / "shapes.parquet")["tracker_id"].to_pylist()))
    assert modelless, "the fixture's log has a tracker without a shape model"
    (tmp_path / "dir").mkdir()
    before = _digest(tmp_path)
    for args, line in (
            (["ingest", str(log), "--out", str(log)],
             f"{log}: is an input of this command; write the output elsewhere (--force overwrites earlier results, "
             "never the inputs)"),
            (["ingest", str(log), "--out", str(tmp_path / "dir")], f"{tmp_path / 'dir'}: is a folder; give a file "
                                                                    "name for this output"),
            (["simulate", "tasks", "--out", str(tmp_path / "dir")], "dir: is a folder"),
            (["individuate", str(w / "scans.parquet"), "--out", str(tmp_path / "w2"), "--overlay",
              str(w / "scans.parquet")], "scans.parquet: is an input of this command"),
            (["individuate", str(w / "scans.parquet"), "--out", str(w), "--overlay", str(tmp_path / "dir")],
             "dir: is a folder"),
            (["track", str(w), "--overlay", str(w / "snapshots.parquet")], "snapshots.parquet: is an input"),
            (["track", str(w), "--overlay", str(w / "tracks.parquet")],
             "tracks.parquet: is given for two of this command's outputs; give each its own path"),
            (["track", str(w), "--overlay", str(tmp_path / "o.mcap"), "--figure", str(tmp_path / "o.mcap"),
              "--from", "0", "--to", "30"], "o.mcap: is given for two of this command's outputs"),
            (["track", str(w), "--overlay", str(tmp_path / "dir")], "dir: is a folder"),
            (["learn-shapes", str(w), "--figure", "--tracker", "99999"],
             f"{w / 'tracks.parquet'}: no tracker 99999; trackers: 1, 2"),
            (["learn-shapes", str(w), "--figure", "--tracker", str(modelless[0])],
             f"{w / 'tracks.parquet'}: tracker {modelless[0]} yields no shape model (trackers with models: ")):
        r = runner.invoke(app, [*args, "--force"])
        assert r.exit_code == 2 and r.output.count("\n") == 1 and "Traceback" not in r.output, (args, r.output)
        assert line in r.output, (args, r.output)
        assert _digest(tmp_path) == before, args
    assert not (tmp_path / "w2").exists()


def test_an_open_figure_window_draws_to_the_last_track(discovery_scans: Path, tmp_path: Path):
    w = tmp_path / "w"
    assert runner.invoke(app, ["individuate", str(discovery_scans), "--out", str(w)]).exit_code == 0
    for t_from, t_to in (("0", "inf"), ("-inf", "1e300")):
        fig = tmp_path / f"f{t_to}.png"
        r = runner.invoke(app, ["track", str(w), "--force", "--figure", str(fig), "--from", t_from, "--to", t_to])
        assert r.exit_code == 0, r.output
        assert f"{fig}: 4 trackers" in r.output and fig.stat().st_size > 10_000


def test_stages_say_when_they_have_nothing_to_work_on(discovery_scans: Path, tmp_path: Path):
    """A folder whose tracks table is empty: each later stage succeeds with an empty artifact and says why."""
    import pyarrow.parquet as pq

    w = tmp_path / "w"
    w.mkdir()
    (w / "scans.parquet").write_bytes(discovery_scans.read_bytes())
    assert runner.invoke(app, ["individuate", str(w / "scans.parquet"), "--out", str(w)]).exit_code == 0
    assert runner.invoke(app, ["track", str(w)]).exit_code == 0
    t = pq.read_table(w / "tracks.parquet")
    pq.write_table(t.slice(0, 0), w / "tracks.parquet")     # the metadata kept
    for args, line in ((["learn-shapes", str(w)], f"{w / 'tracks.parquet'}: no tracks (no tracker followed a "
                                                  "snapshot), so no shape models"),
                       (["classify", str(w)], f"{w / 'shapes.parquet'}: no shape models, so no tracker to classify"),
                       (["build-models", str(w)], f"{w / 'tracks.parquet'}: no snapshot groups")):
        r = runner.invoke(app, args)
        assert r.exit_code == 0 and f"opal: warning: {line}" in r.output, (args, r.output)


def test_os_errors_and_interrupts_are_one_line(tmp_path: Path, monkeypatch):
    """An OSError no stage turned into an opal error (a name longer than the file system takes) is one line
    naming the path; Ctrl-C is one line and the shell's code for SIGINT, 130."""
    long = tmp_path / ("x" * 300 + ".mcap")
    r = runner.invoke(app, ["ingest", str(long), "-o", str(tmp_path / "o.parquet")])
    assert r.exit_code == 2 and r.output == f"opal: error: {long}: File name too long\n", r.output
    import stages.ingest

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(stages.ingest, "ingest", interrupted)
    r = runner.invoke(app, ["ingest", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "o.parquet")])
    said = "opal: error: interrupted; no file was left half-written\n"
    assert r.exit_code == 130 and r.output == said
    from stages.errors import Terminated

    def terminated(*_a, **_k):
        raise Terminated

    monkeypatch.setattr(stages.ingest, "ingest", terminated)
    r = runner.invoke(app, ["ingest", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "o.parquet")])
    assert r.exit_code == 143 and r.output == said.replace("interrupted", "terminated")


@default_handlers
def test_an_interrupt_before_the_command_starts_is_one_line(monkeypatch, capsys):
    """Ctrl-C while the console script imports opal's libraries (about 0.3 s after it starts), or while
    Typer parses the command line, is one line and 130 too, not an import's traceback."""
    import subprocess

    # the interrupt lands while opal_cli.main imports its commands: a finder raises it on one import
    boom = ("import sys\n"
            "class Boom:\n"
            "    def find_spec(self, name, path, target=None):\n"
            "        if name == 'opal_cli.cmd_evaluate':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Boom())\n"
            "from opal_cli.main import main\n"
            "main()\n")
    r = subprocess.run([sys.executable, "-c", boom, "--version"], capture_output=True, text=True, timeout=60)
    said = "opal: error: interrupted before the command started; nothing was written\n"
    assert (r.returncode, r.stderr, r.stdout) == (130, said, ""), r.stderr
    import os
    import signal
    import time

    import opal_cli.interrupts
    import opal_cli.main

    def interrupted(*_a, **_k):             # Ctrl-C while Typer parses: no command has started
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)

    monkeypatch.setattr(opal_cli.main, "run", interrupted)
    # (its exit ignores the signals and starts a watchdog that ends the process: not this one's)
    monkeypatch.setattr(opal_cli.main, "exit_quietly", sys.exit)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with pytest.raises(SystemExit) as ex:
            opal_cli.main.main()
        assert ex.value.code == 130
        assert capsys.readouterr().err == said
        assert signal.getsignal(signal.SIGINT) is opal_cli.interrupts.on_signal    # held to the process's end
    finally:
        for s, h in saved.items():          # (this process goes on)
            signal.signal(s, h)

@pytest.mark.parametrize("args, message", [
    (["track", ".", "--figure", "f.png", "--from", "1"], "--figure needs --from and --to (seconds)"),
    (["track", ".", "--figure", "f.png", "--to", "5"], "--figure needs --from and --to (seconds)"),
    (["track", ".", "--from", "1", "--to", "5"], "--from and --to set Fig. 4.6's window: give --figure PNG too"),
    (["learn-actions", "b.mcap", "-o", "a.json", "--object-model-id", "2"], "--object-model-id needs --object-model"),
])
def test_options_that_need_another_are_refused_in_one_line(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and r.output == f"opal: error: {message}\n", r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_simulate_warns_of_a_pedestrian_walking_into_the_robot(tmp_path: Path):
    """Pedestrians walk their routes whatever is in the way: one whose route crosses the standing robot
    walks through it, and the log holds its legs inside the robot. simulate says so, per pedestrian."""
    room = '[scenario]\nduration = 8\nrobot_start = [0.0, 0.0, 0.0]\n' \
           '[[wall]]\npoints = [[-3, -3], [3, -3], [3, 3], [-3, 3]]\nclosed = true\n' \
           '[[step]]\ntype = "wait"\nduration = 8.0\n'
    through = '[[pedestrian]]\nstart = 1.0\nwaypoints = [[-2.5, 0.1, 1.0, 0.0], [2.5, 0.1, 1.0, 0.0]]\n'
    past = '[[pedestrian]]\nstart = 1.0\nwaypoints = [[-2.5, 0.6, 1.0, 0.0], [2.5, 0.6, 1.0, 0.0]]\n'
    sc = tmp_path / "p.toml"
    sc.write_text(room + past + through)
    r = runner.invoke(app, ["simulate", str(sc), "--out", str(tmp_path / "p.mcap")])
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.output.splitlines() if "walked into the robot" in ln]
    # the second pedestrian (entity 2) walks from x = -2.5 m at 1 m/s from 1 s: its leading leg touches the
    # robot's 0.2 m disc as its body comes within about 0.35 m (at 3.2 s; the first one passes 0.6 m away)
    assert len(warned) == 1 and "pedestrian-2 walked into the robot at 3.2 s (0.3" in warned[0], r.output
    sc.write_text(room + past)
    r = runner.invoke(app, ["simulate", str(sc), "--out", str(tmp_path / "q.mcap")])
    assert r.exit_code == 0 and "walked into" not in r.output, r.output


def test_an_error_with_line_breaks_is_said_on_one_line(capsys):
    """A library's message may hold line breaks (pyarrow's thrift errors): the user gets one line."""
    import typer

    from opal_cli.app import fail
    with pytest.raises(typer.Exit):
        fail("x.parquet: cannot read (Couldn't deserialize thrift: No more data to read.\nDeserializing page "
             "header failed.\n)")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No more data to read.; Deserializing page header failed.; )" in err, err


def test_a_path_that_is_not_utf8_is_refused_before_anything_is_made(tmp_path: Path):
    """pyarrow cannot open a path whose name holds bytes that are not UTF-8 (a UnicodeEncodeError
    traceback, and opal run left its folder behind): such a path is refused up front."""
    import os

    name = os.fsdecode(b"r\xff")
    for args in (["run", "nowhere.mcap", "--out", str(tmp_path / name)],
                 ["ingest", "nowhere.mcap", "--out", str(tmp_path / (name + ".parquet"))]):
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
        assert "r\\xff" in r.output and "not valid UTF-8" in r.output, r.output
    assert not any(tmp_path.iterdir())


def test_options_that_need_another_are_refused_without_it(tmp_path: Path):
    """--grid-period without --overlay, --tracker without --figure, and a Fig. 4.6 not named .png were
    silently ignored (the last written as PNG bytes under its name)."""
    for args, said in ((["individuate", "s.parquet", "--out", str(tmp_path / "o"), "--grid-period", "1"],
                        "--grid-period sets the overlay's grids: give --overlay OUT.mcap too"),
                       (["learn-shapes", str(tmp_path), "--tracker", "3"],
                        "--tracker picks the tracker Fig. 4.3 shows: give --figure too"),
                       (["track", str(tmp_path), "--figure", str(tmp_path / "f.svg"), "--from", "0", "--to", "5"],
                        "Fig. 4.6 is written as a PNG; name it .png")):
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and said in r.output and r.output.count("\n") == 1, r.output
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("value", ["nan", "inf", "0.05", "-1"])
def test_a_grid_period_that_is_no_number_of_seconds_is_said_so(tmp_path: Path, value: str):
    """--grid-period nan was refused as "Input should be greater than or equal to 0.1", and inf was
    taken (one grid at the end at most); each is now said to need a number of seconds, at least 0.1."""
    r = runner.invoke(app, ["individuate", "s.parquet", "--out", str(tmp_path / "o"), "--overlay",
                            str(tmp_path / "o.mcap"), "--grid-period", value])
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert r.output.startswith(f"opal: error: --grid-period {float(value):g}: give a number of seconds, at least 0.1")
    assert not any(tmp_path.iterdir())


def test_running_out_of_memory_is_one_line(capsys):
    import typer

    from opal_cli.app import handled

    @handled
    def hungry() -> None:
        raise MemoryError("Unable to allocate 327. MiB for an array with shape (42860, 1000) and data type float64")

    with pytest.raises(typer.Exit) as ex:
        hungry()
    err = capsys.readouterr().err
    assert ex.value.exit_code == 2 and "Traceback" not in err
    assert err.strip().splitlines() == ["opal: error: out of memory (Unable to allocate 327. MiB for an array with "
                                        "shape (42860, 1000) and data type float64): this machine has not enough "
                                        "for these inputs and parameters"]


def test_a_command_called_as_a_function_gets_its_declared_defaults():
    """opal demo calls commands as functions: an option it leaves out must arrive as its default, not
    as Typer's OptionInfo (which failed the demo twice when a command gained an option)."""
    import typer as _typer

    from opal_cli.cmd_demo import call_command

    def cmd(a: int = _typer.Option(3, "--a"), b: str = _typer.Option("x", "--b"), c: float = 1.5) -> tuple:
        return a, b, c

    assert call_command(cmd, b="y") == (3, "y", 1.5)
    with pytest.raises(TypeError, match=r"cmd\(\) has no parameter zz"):
        call_command(cmd, zz=1)
