"""The stage graph, declared in one place, and its runner with content-addressed caching.

``opal run LOG... --out DIR`` runs every stage each log needs, in graph order, into
``DIR/<log name>/``, then the cross-log (fleet) stages into ``DIR/``.

Graph
-----
Per log (:data:`LOG_STAGES`, in order; ``inputs`` name artifacts of the same log folder, ``log`` is
the source log itself):

========== ========================================== ===================================== ===========
stage      inputs                                     outputs                               parameters
========== ========================================== ===================================== ===========
ingest     log                                        scans                                 ``[ingest]``
individuate scans                                     grid, snapshots, labels               ``[discovery]``
track      snapshots                                  tracks, track_relations               ``[discovery]``
shapes     scans, snapshots, tracks                   shapes, shape_events                  ``[shapes]``
models     scans, snapshots, tracks                   models                                ``[structural]``
percepts   log, scans, snapshots, tracks              percepts  (babbling logs only)        ``[filters]``
========== ========================================== ===================================== ===========

Across logs (:data:`FLEET_STAGES`): ``classify`` grows one class set over the logs in the order
given (log *i* is classified against the classes after log *i − 1*; its folder keeps
``classes.parquet`` and ``assignments.parquet``, and ``DIR/classes.parquet`` is the final set);
``learn-actions`` learns the object's actions from the percepts of every babbling log
(``DIR/actions.json``). A babbling log is a simulated log with trials, or a ROS log holding the
velocity-command topic ``[filters] command_topic`` names (``opal run --command-topic``;
:func:`is_babbling_log`).

Caching
-------
Every stage run has a *key*: the SHA-256 of the stage's name, opal's version (and the stage's
revision, :data:`STAGE_REVISIONS`, when its output changed within a version), a digest of the
``stages`` package's code (:func:`code_digest`), the parameters the
stage reads, and the keys of its inputs (the key of the stage that made an artifact, or for the
source log the SHA-256 of its content). Keys chain, so they are known before anything runs:
``--dry-run`` prints the plan from them. After a stage succeeds its manifest
``.opal/STAGE.json`` records the key and each output's size and modification time. A stage is
*cached* when its manifest's key equals the key now and its outputs are still as recorded; else it
runs. A changed parameter changes the key of the stages that read it and, through the chain, of
every stage downstream, and of no other. Each artifact is written atomically by its stage and
the manifest is written last, so a run killed mid-stage leaves no half artifact and the next run
redoes only the unfinished stage (a ``running`` claim written before a stage starts marks its
outputs as the pipeline's own, so a rerun may replace them). Outputs the pipeline did not make
(no manifest) are never overwritten without ``--force``. The source log's content hash is
remembered by each file's (absolute path, size, mtime, inode, ctime) (:func:`log_hash`), so re-running
on unchanged inputs reads no log.
:func:`prepare_discovery` runs the first three stages through the same cache for `opal learn-actions`
and the evaluation sections, so their work folders are reused only for the same log and parameters.

Execution
---------
Logs are independent until the fleet stages: with ``workers > 1`` they run in a local process
pool; with ``scheduler=ADDRESS`` on a Dask distributed cluster (per-log chains are
``client.map``-ed over the logs, the classify chain and action learning are Dask tasks that
depend on them). Once every log is done, the chain's remaining links spread each image's
distances to the prototypes over the idle pool or cluster (one job per prototype: the last link
of eight discovery logs, on 2 workers, took 2.1 s instead of 3.6 s). The local pool starts only
when two logs or more have work. The same functions run either way, so the artifacts are
identical. A log that fails (unreadable, no laser topic...) is reported with its error; the
others finish. Every stage runs inside :func:`stages.heap.reusable_heap`: a Dask worker's
environment fixes glibc's malloc thresholds, under which classification took twice as long.
"""

from __future__ import annotations

import contextlib
import filecmp
import functools
import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

from .artifacts import ARTIFACTS as DECLARED_TABLES, OPAL_VERSION, artifact_file, atomic_path, make_folder, read_parquet
from .discovery_params import TRACK_FIELDS
from .errors import InputError, OpalError, OutputError, ParameterError
from .heap import reusable_heap
from .params import from_dict, load_toml, to_dict
from .workers import log_pool, spare_workers, spawn_pool

MANIFEST_DIR = ".opal"
SOURCE_FILE = "source.json"

#: file name of every artifact the graph knows: each declared table (:data:`stages.artifacts.ARTIFACTS`)
#: as ``NAME.parquet``, and the actions document
FILES: dict[str, str] = {**{name: artifact_file(name) for name in DECLARED_TABLES}, "actions": "actions.json"}

#: log suffixes a folder of logs is searched for (besides rosbag2 folders)
LOG_SUFFIXES = (".mcap", ".db3", ".bag", ".log", ".log.gz", ".clf", ".clf.gz")


# ---------------------------------------------------------------------------------------------
# parameters: one TOML file, one table per parameter class

def _param_classes() -> dict[str, type]:
    from .discovery_params import DiscoveryParams
    from .filters import FilterParams
    from .ingest import IngestParams
    from .learn_actions import ActionLearningParams
    from .perceive_shapes import ShapeParams
    from .recognize import RecognizeParams
    from .structural import StructuralParams

    return {"ingest": IngestParams, "discovery": DiscoveryParams, "shapes": ShapeParams,
            "structural": StructuralParams, "filters": FilterParams, "actions": ActionLearningParams,
            "recognize": RecognizeParams}


PER_LOG_TABLES = ("ingest", "discovery", "structural", "filters")
"""The tables a ``[[log]]`` entry of the run's parameters may set: those only a log's own stages read
(``[shapes]`` serves the class set too, ``[actions]`` and ``[recognize]`` only the fleet's steps)."""


@dataclass(frozen=True)
class RunParams:
    """The parameters of every stage: one dataclass per TOML table (``[discovery]``, ...), and the
    ``[[log]]`` entries that override some tables for the logs whose path matches (:meth:`for_log`)."""

    tables: dict[str, Any]
    #: (pattern, {table: {field: value}}) per ``[[log]]`` entry, in file order, and the tables as given
    per_log: tuple[tuple[str, dict[str, dict[str, Any]]], ...] = ()
    given: dict[str, dict[str, Any]] = dc_field(default_factory=dict)
    source: str = "parameters"

    def __getitem__(self, name: str) -> Any:
        return self.tables[name]

    def for_log(self, log: str | Path) -> RunParams:
        """The parameters of ``log``: the run's, then each ``[[log]]`` entry whose ``match`` (a glob,
        ``fnmatch``) matches the log's path as given, its absolute path (with or without its symlinks
        resolved) or its name, in file order."""
        merged = self._merged(log)
        if not merged:
            return self if not self.per_log else RunParams(self.tables)
        doc = {t: {**self.given.get(t, {}), **values} for t, values in merged.items()}
        return _run_params({**self.given, **doc}, f"{self.source}: the [[log]] entries for {log}")

    def _merged(self, log: str | Path) -> dict[str, dict[str, Any]]:
        """The tables of every entry that matches ``log``, merged in file order ({} for none)."""
        import fnmatch

        names = {str(log), os.path.abspath(log), os.path.realpath(log), Path(log).name}
        merged: dict[str, dict[str, Any]] = {}
        for pattern, tables in self.per_log:
            if any(fnmatch.fnmatchcase(n, pattern) for n in names):
                for t, values in tables.items():
                    merged.setdefault(t, {}).update(values)
        return merged

    def pinned(self, logs: Sequence[str | Path]) -> RunParams:
        """The same parameters with each ``[[log]]`` entry tied to the logs it matches now, by their
        absolute paths: a cluster's workers see only those (a relative ``match`` then matched
        nothing, and the run used the run's tables for those logs)."""
        import glob

        if not self.per_log:
            return self
        pins = tuple((glob.escape(os.path.realpath(lg)), m) for lg in logs if (m := self._merged(lg)))
        return RunParams(self.tables, pins, self.given, self.source)


def load_run_params(path: str | Path | None = None, overrides: dict[str, dict[str, Any]] | None = None
                    ) -> RunParams:
    """Defaults, overridden by the tables of a TOML file and then by ``overrides``
    (``{"discovery": {"delta_I": 0.4}}``). A file of keys and no tables is the ``[discovery]`` table
    (the stage commands' ``--params`` files, such as ``data/params/stationary.toml``). An unknown
    table or parameter, or a key beside the tables, is an error. ``[[log]]`` entries (``match =
    "GLOB"`` and tables among :data:`PER_LOG_TABLES`) override the tables for the logs they match
    (:meth:`RunParams.for_log`), each checked here."""
    classes = _param_classes()
    doc: dict[str, Any] = load_toml(path) if path is not None else {}
    source = str(path) if path is not None else "parameters"
    entries = doc.pop("log", None)
    keys = sorted(k for k, v in doc.items() if not isinstance(v, dict))
    if keys and len(keys) == len(doc):
        doc = {"discovery": doc}
    elif keys:
        raise ParameterError(f"{source}: {', '.join(keys)} {'is a key' if len(keys) == 1 else 'are keys'} beside "
                             f"the tables; each belongs in a table (valid: {', '.join(classes)})")
    given = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    for k, v in (overrides or {}).items():
        doc.setdefault(k, {}).update(v)
    base = _run_params(doc, source)
    if entries is None:
        return base
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ParameterError(f"{source}: log must be [[log]] entries (a match = \"GLOB\" and the tables it sets)")
    per_log = []
    for i, e in enumerate(entries, 1):
        where = f"{source}: [[log]] {i}"
        e = dict(e)
        pattern = e.pop("match", None)
        if not isinstance(pattern, str) or not pattern:
            raise ParameterError(f"{where}: needs match = \"GLOB\" (the logs it is for, by path or name)")
        bad = sorted(set(e) - set(PER_LOG_TABLES))
        if bad:
            raise ParameterError(f"{where}: {', '.join(bad)} cannot be set per log; a [[log]] entry sets "
                                 f"{', '.join(PER_LOG_TABLES)} (the others serve every log's steps at once)")
        for t, values in e.items():
            if not isinstance(values, dict):
                raise ParameterError(f"{where}: {t} must be a table of parameters")
            # checked now, on the run's tables: a typo fails the run before any log, not at its log
            _run_params({**{k: dict(v) for k, v in doc.items()}, t: {**doc.get(t, {}), **values}},
                        f"{where} (match {pattern!r})")
        per_log.append((pattern, e))
    if overrides:       # the command line's (--command-topic) over every entry: last, for every log
        per_log.append(("*", {k: dict(v) for k, v in overrides.items()}))
    return RunParams(base.tables, tuple(per_log), given, source)


def _run_params(doc: dict[str, Any], source: str) -> RunParams:
    classes = _param_classes()
    unknown = sorted(set(doc) - set(classes))
    if unknown:
        raise ParameterError(f"{source}: unknown table(s) {', '.join(unknown)}; valid: {', '.join(classes)}")
    tables = {}
    for name, cls in classes.items():
        values = doc.get(name, {})
        if not isinstance(values, dict):
            raise ParameterError(f"{source}: {name} must be a table of parameters")
        tables[name] = from_dict(cls, values, source=f"{source} [{name}]")
    return RunParams(tables)


# ---------------------------------------------------------------------------------------------
# the graph

@dataclass(frozen=True)
class Stage:
    """One transform: what it reads and writes, which parameters it reads, how it runs."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    table: str | None                        # the parameter table it reads, or None
    run: Callable[..., None]   # (log, folder, params, workers=1) for a log stage
    exclude: tuple[str, ...] = ()            # fields of its table it does not read
    applies: Callable[[Path, RunParams], bool] | None = None  # whether a log needs it (None: every log)
    unused: Callable[[Path], tuple[str, ...]] | None = None  # fields of its table a given log does not read
    doc: str = ""

    def params_used(self, params: RunParams, log: Path | None = None) -> dict[str, Any]:
        """The fields of its table that count in its key: all but ``exclude`` and, for ``log``,
        the fields it does not read for that log."""
        if self.table is None:
            return {}
        skip = set(self.exclude) | set(self.unused(log) if self.unused is not None and log is not None else ())
        return {k: v for k, v in to_dict(params[self.table]).items() if k not in skip}


def _run_ingest(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .ingest import ingest

    ingest(log, folder / FILES["scans"], params["ingest"], force=True)     # its warnings go to _run_step's


def _run_individuate(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .individuate import individuate

    from .filters import has_trials

    rep = individuate(folder / FILES["scans"], folder, params["discovery"], force=True)
    # as `opal individuate` prints them (pose jumps, no dynamic readings); but a babbling log's jumps,
    # where each trial's start sets the robot down elsewhere (the percepts stage splits at the trials)
    trials = any("pose jump" in w for w in rep.warnings) and has_trials(log)
    for w in rep.warnings:
        if not (trials and "pose jump" in w):
            warnings.warn(w, stacklevel=2)


def _run_track(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .track import track

    result = track(folder, params["discovery"], force=True)
    # its warnings, as `opal track` prints them, but the pose jumps' (a line per jump) and "no
    # snapshots": individuate has said those, the jumps in one line
    for w in result.warnings:
        if not (w.startswith("scan ") and "pose jump" in w) and not w.startswith("no snapshots"):
            warnings.warn(w, stacklevel=2)


def _run_shapes(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .perceive_shapes import learn_shapes

    learn_shapes(folder, params["shapes"], force=True, scans=folder / FILES["scans"])


def _run_models(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .structural import build_models

    with spare_workers(workers) as w:
        build_models(folder, params["structural"], force=True, workers=w, scans=folder / FILES["scans"])


def _run_percepts(log: Path, folder: Path, params: RunParams, workers: int = 1) -> None:
    from .filters import write_percepts

    with spare_workers(workers) as w:
        write_percepts(folder, log, folder / FILES["percepts"], params["filters"], workers=w)


def is_babbling_log(log: Path, params: RunParams | None = None) -> bool:
    """Whether the percepts stage applies: a simulated log with motor commands and numbered trials,
    or a ROS 1 / ROS 2 log holding the velocity-command topic that ``[filters] command_topic`` names
    (opt-in: most robot logs carry velocity commands without being babbling logs)."""
    from .filters import _first_time, check_ros_babbling_log, has_trials
    from .readers import detect_format

    if has_trials(log, warn_unreadable=True):
        return True
    topic = params["filters"].command_topic if params is not None else ""
    if not topic:
        return False
    try:
        fmt = detect_format(log)
    except InputError:        # not a log we read: ingest says what is wrong
        return False
    if fmt not in ("ros1", "ros2"):
        import multiprocessing as mp

        # a CARMEN log has no topics; its ODOM lines' velocities are odometry, not the commands sent
        if fmt == "carmen" and mp.parent_process() is None and _first_time(Path(log), "command_topic"):
            warnings.warn(f"{log}: no command topic {topic}: a CARMEN log has no topics (--command-topic, "
                          "[filters] command_topic, names a ROS one), so no percepts or actions are made from it",
                          stacklevel=2)
        return False
    try:
        check_ros_babbling_log(log, topic)
    except InputError as err:  # asked for, and not there: said once a run, the other stages still run
        import multiprocessing as mp

        # the plan, in the main process, has said it; a pool's process asks again, with its own memo
        if mp.parent_process() is None and _first_time(Path(log), "command_topic"):
            warnings.warn(f"{err} (so no percepts or actions are made from it)", stacklevel=2)
        return False
    return True


#: [filters] fields that only ROS logs read (a simulated log's commands are ``/cmd``, its trials numbered)
ROS_ONLY_FILTERS = ("command_topic", "trial_gap_s")


def _percepts_unused(log: Path) -> tuple[str, ...]:
    from .filters import has_trials

    return ROS_ONLY_FILTERS if has_trials(log) else ()


#: tracking reads these fields of [discovery]; individuation reads the others
TRACK_ONLY = TRACK_FIELDS

LOG_STAGES: tuple[Stage, ...] = (
    Stage("ingest", ("log",), ("scans",), "ingest", _run_ingest, doc="the scan table"),
    Stage("individuate", ("scans",), ("grid", "snapshots", "labels"), "discovery", _run_individuate,
          exclude=TRACK_ONLY, doc="background model, snapshots (§4.2.1)"),
    Stage("track", ("snapshots",), ("tracks", "track_relations"), "discovery", _run_track,
          doc="trackers, merges and splits (§4.2.2)"),
    Stage("shapes", ("scans", "snapshots", "tracks"), ("shapes", "shape_events"), "shapes", _run_shapes,
          doc="perceptual shape models (§4.2.3)"),
    Stage("models", ("scans", "snapshots", "tracks"), ("models",), "structural", _run_models,
          doc="structural shape models (ch. 5)"),
    Stage("percepts", ("log", "scans", "snapshots", "tracks"), ("percepts",), "filters", _run_percepts,
          applies=is_babbling_log, unused=_percepts_unused, doc="perceptual filters of the object (§6.3)"),
)

#: the cross-log stages, run after every log's chain (see the module docstring); ``distances``
#: only when asked for (``opal run --distances``: its cost grows with the square of the models)
FLEET_STAGES: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("classify", ("shapes",), "shapes"),
    ("learn-actions", ("percepts",), "actions"),
    ("distances", ("models",), "recognize"),
)


def stage(name: str) -> Stage:
    for s in LOG_STAGES:
        if s.name == name:
            return s
    raise ParameterError(f"unknown stage {name!r}; valid: {', '.join(s.name for s in LOG_STAGES)}")


def graph_order() -> list[str]:
    """Every stage name in the order they run (checking that each input is made upstream)."""
    made = {"log"}
    for s in LOG_STAGES:
        missing = [i for i in s.inputs if i not in made]
        if missing:
            raise AssertionError(f"stage {s.name} reads {missing} before any stage makes it")
        made.update(s.outputs)
    for name, inputs, _ in FLEET_STAGES:
        assert all(i in made for i in inputs), name
    return [s.name for s in LOG_STAGES] + [f[0] for f in FLEET_STAGES]


def producers() -> dict[str, str]:
    return {o: s.name for s in LOG_STAGES for o in s.outputs}


# ---------------------------------------------------------------------------------------------
# keys and manifests

def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _log_files(log: Path) -> list[Path]:
    if log.is_dir():
        return sorted(p for p in log.rglob("*") if p.is_file())
    return [log]


def log_hash(log: Path, folder: Path, remember: bool = True) -> str:
    """SHA-256 of the log's content (a folder: of its files), remembered in ``folder/.opal/source.json``
    (unless ``remember`` is false) by each file's absolute path, size, mtime, inode and ctime. The
    ctime is what no one sets: a log rewritten in place with its size kept and its mtime put back
    (``touch -r``) matched a stamp of path, size and mtime, and the run reused the old content's
    artifacts; so did another file reached by the same relative path from another folder."""
    files = _log_files(log)
    if not files:
        raise InputError(f"{log}: empty folder, not a log")
    stamp = [[str(f.resolve()), st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]
             for f in files for st in [f.stat()]]
    memo = folder / MANIFEST_DIR / SOURCE_FILE
    with contextlib.suppress(OSError, ValueError, KeyError):
        d = json.loads(memo.read_text())
        if d["stamp"] == stamp:
            return str(d["sha256"])
    seen = json.dumps(stamp)
    if seen in _HASHED:         # hashed in this process already (a plan that remembered nothing)
        digest = _HASHED[seen]
        if remember:
            _remember_hash(memo, stamp, digest)
        return digest
    h = hashlib.sha256()
    for f, (_, size, *_rest) in zip(files, stamp):
        # each file framed by its path in the log and its size: names and contents run together
        # otherwise ("ab" + "c…" and "a" + "bc…" hashed alike), and files in subfolders lost their place
        rel = f.relative_to(log).as_posix() if log.is_dir() else f.name
        h.update(f"{rel}\0{size}\0".encode())
        with f.open("rb") as fh:
            while chunk := fh.read(1 << 22):
                h.update(chunk)
    digest = h.hexdigest()
    _HASHED[seen] = digest
    if remember:
        _remember_hash(memo, stamp, digest)
    return digest


_HASHED: dict[str, str] = {}
"""Log digests by their files' stamps, in this process: the run's first plan, which writes nothing
(a run refused then leaves no folder behind), does not make the logs' own plans hash them again."""


def _remember_hash(memo: Path, stamp: list[list[Any]], digest: str) -> None:
    with contextlib.suppress(OSError):
        memo.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(memo) as tmp:
            tmp.write_text(json.dumps({"stamp": stamp, "sha256": digest}))


STAGE_REVISIONS: dict[str, int] = {"ingest": 1}
"""Per stage, a number raised whenever the stage's output for the same inputs and parameters changes
within one opal version, so that artifacts cached before are made again. ingest 1: the last scan of a
batch keeps its beam labels and true pose (they were null in simulated logs over 4096 scans)."""


@functools.cache
def code_digest() -> str:
    """SHA-256 of the source of every module of the ``stages`` package (names and contents), which
    every stage key holds: a stage whose code changed within a version (all of opal's history is
    0.1.0) reused the artifacts of the code before unless someone raised its revision by hand, which
    was done once. Any change of the package's code makes every stage again; within one install the
    cache works as before. Read once per process (about 1 MB)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        # the package's modules only: not an editor's lock or backup (".#pipeline.py", a dangling link)
        if any(part.startswith(".") for part in rel.parts) or not f.is_file():
            continue
        h.update(rel.as_posix().encode() + b"\0")
        h.update(f.read_bytes() + b"\0")
    return h.hexdigest()


class StageKey(str):
    """A stage's key, the digest of what makes its output, carrying that by part (``parts``: opal's
    version, a digest of its code, the stage's revision, each parameter's value, each input's key) so
    that a manifest can record it and a changed key can say what changed (:func:`changed_why`). It
    compares, hashes, pickles and serialises to JSON as the digest string."""

    parts: dict[str, Any]


def stage_key(name: str, params_used: dict[str, Any], input_keys: dict[str, str]) -> StageKey:
    key = {"stage": name, "version": OPAL_VERSION, "code": code_digest(), "params": params_used,
           "inputs": input_keys}
    if STAGE_REVISIONS.get(name, 0):
        key["revision"] = STAGE_REVISIONS[name]
    k = StageKey(_digest(key))
    # the values as JSON holds them (a tuple reads back as a list), so a record read back compares equal
    k.parts = json.loads(json.dumps({"version": OPAL_VERSION, "code": code_digest()[:16],
                                     "revision": STAGE_REVISIONS.get(name, 0), "params": params_used,
                                     "inputs": {i: str(v)[:16] for i, v in input_keys.items()}},
                                    default=str))
    return k


def changed_why(old: Any, new: Any, most: int = 3) -> str:
    """What differs between two keys' ``parts`` (a manifest's record and the key now), as the plan
    says it: ``changed (input snapshots; gate_m 0.3 → 0.4)``, at most ``most`` reasons (the code, the
    revision and the inputs first, so that the count of the rest is of parameters, said so, unless
    more than ``most`` of those changed); plain ``changed`` when either record is missing (a manifest
    written before opal kept them) or no part differs that it names."""
    if not isinstance(old, dict) or not isinstance(new, dict):
        return "changed"

    def short(v: Any) -> str:
        t = "(none)" if v is _NONE else json.dumps(v, default=str) if not isinstance(v, str) else v
        return t if len(t) <= 24 else t[:21] + "..."

    why: list[str] = []
    if old.get("version") != new.get("version"):
        why.append(f"opal {old.get('version')} → {new.get('version')}")
    elif old.get("code") != new.get("code"):
        why.append("opal's code")
    if old.get("revision") != new.get("revision"):
        why.append("stage revision")
    # the inputs before the parameters: the count of the rest ("N more") then hides parameters only
    io, inew = old.get("inputs") or {}, new.get("inputs") or {}
    why += ["the log" if k == "log" else f"input {k}" for k in sorted(set(io) | set(inew)) if io.get(k) != inew.get(k)]
    po, pn = old.get("params") or {}, new.get("params") or {}
    params = [f"{k} {short(po.get(k, _NONE))} → {short(pn.get(k, _NONE))}"
              for k in sorted(set(po) | set(pn)) if po.get(k, _NONE) != pn.get(k, _NONE)]
    why += params
    if not why:
        return "changed"
    rest = len(why) - most
    noun = "parameter" if rest <= len(params) else "reason"
    noun += "s" if rest > 1 else ""
    more = f"; {rest} more {noun}" if rest > 0 else ""
    return f"changed ({'; '.join(why[:most])}{more})"


_NONE = object()


def _stat(p: Path) -> list[int] | None:
    try:
        st = p.stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def _manifest_path(folder: Path, name: str) -> Path:
    return folder / MANIFEST_DIR / f"{name}.json"


def _read_manifest(folder: Path, name: str) -> tuple[dict[str, Any] | None, str]:
    """The manifest of stage ``name`` in ``folder`` and, when there is a file that cannot be used, why
    ("" when there is none)."""
    try:
        d = json.loads(_manifest_path(folder, name).read_text())
    except FileNotFoundError:
        return None, ""
    except OSError as err:
        return None, f"cannot be read ({err.strerror or type(err).__name__})"
    except ValueError:  # JSONDecodeError, UnicodeDecodeError
        return None, "is not valid JSON"
    return (d, "") if isinstance(d, dict) else (None, "is not a JSON object")


def read_manifest(folder: Path, name: str) -> dict[str, Any] | None:
    """The manifest of stage ``name`` in ``folder``; None when there is none or it cannot be used (the
    stage then counts as never run)."""
    return _read_manifest(folder, name)[0]


def _write_manifest(folder: Path, name: str, d: dict[str, Any]) -> None:
    p = _manifest_path(folder, name)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(p) as tmp:
        tmp.write_text(json.dumps(d, indent=1, sort_keys=True))


def cache_state(folder: Path, name: str, key: str, outputs: Sequence[Path]) -> str:
    """``cached``, or why the stage must run: ``new``, ``changed`` (key), ``outputs changed``,
    ``failed`` (its last run, with this key, raised), ``interrupted`` (its last run never finished),
    ``log failed`` (a classify step passed over because its log failed: :func:`classify_after`)."""
    m = read_manifest(folder, name)
    if m is None:
        return "new"
    if m.get("state") == "log failed":
        return "log failed"
    if m.get("state") not in ("done", "failed"):
        return "interrupted"
    if m.get("key") != key:
        return changed_why(m.get("parts"), getattr(key, "parts", None))
    if m.get("state") == "failed":
        return "failed"
    recorded = m.get("outputs", {})
    for p in outputs:
        if recorded.get(p.name) != _stat(p):
            return "outputs changed"
    return "cached"


def _foreign(folder: Path, name: str, outputs: Sequence[Path], full: bool = True) -> str:
    """Why the first existing output of ``outputs`` is not the stage runner's to replace (no record
    ``name`` beside it, or a damaged one), or "" when none is in the way. ``full``: the whole path and
    the record's path (an error), else the file name (a plan line)."""
    manifest, why = _read_manifest(folder, name)
    mine = [p for p in outputs if p.exists()] if manifest is None else []
    if not mine:
        return ""
    rec = f"{MANIFEST_DIR}/{name}.json"
    out, rec = (mine[0], folder / rec) if full else (mine[0].name, rec)
    if why:
        return f"{out}: already exists, and whether opal's stage runner made it cannot be told: its record {rec} {why}"
    return f"{out}: already exists and was not made by opal's stage runner: no {MANIFEST_DIR}/{name}.json beside it"


def _refuse_foreign(folder: Path, name: str, outputs: Sequence[Path], force: bool) -> None:
    """Refuse outputs the pipeline did not make (no manifest of ``name`` beside them), unless ``force``."""
    if not force and (why := _foreign(folder, name, outputs)):
        raise OutputError(f"{why} (use --force to overwrite)")


def _claim(folder: Path, name: str, key: str, outputs: Sequence[Path], force: bool) -> None:
    """Refuse outputs the pipeline did not make (unless ``force``); mark the stage as running."""
    _refuse_foreign(folder, name, outputs, force)
    prior = read_manifest(folder, name)
    if prior is not None and prior.get("state") == "running":
        # a run killed outright (SIGKILL, power loss) could not remove its temporary files
        for p in outputs:
            for tmp in p.parent.glob(f".{p.name}.*.tmp"):
                with contextlib.suppress(OSError):
                    tmp.unlink()
    _write_manifest(folder, name, {"key": key, "state": "running", "started": time.time()})


def _done(folder: Path, name: str, key: str, outputs: Sequence[Path], seconds: float,
          said: Sequence[str] = ()) -> None:
    """Record the stage done: its key and what made it, its outputs' sizes and times, and the warnings
    it gave (``said``: a cached run says them again, its outputs being the same)."""
    _write_manifest(folder, name, {"key": key, "state": "done", "seconds": round(seconds, 3),
                                   "outputs": {p.name: _stat(p) for p in outputs},
                                   "parts": getattr(key, "parts", None), "warnings": list(said)})


@dataclass
class _Timing:
    """The seconds a claimed stage took (set when its body ends) and the warnings it gave, as its
    manifest records them."""

    seconds: float = 0.0
    warnings: list[str] = dc_field(default_factory=list)


@contextlib.contextmanager
def _claimed(folder: Path, name: str, key: str, outputs: Sequence[Path], force: bool) -> Iterator[_Timing]:
    """Claim ``name``'s outputs (:func:`_claim`) for the body, then record the stage done or, when the
    body raises (an OpalError, an OSError, or a bug's ValueError), failed with the error: not left
    "running", which a later plan reads as a run cut short (a KeyboardInterrupt or a kill still leaves
    it so). Yields the
    :class:`_Timing` that gets the body's seconds."""
    _claim(folder, name, key, outputs, force)
    timing = _Timing()
    t0 = time.perf_counter()
    try:
        yield timing
    except Exception as err:
        timing.seconds = time.perf_counter() - t0
        with contextlib.suppress(OSError):
            _write_manifest(folder, name, {"key": key, "state": "failed", "error": str(err),
                                           "seconds": round(timing.seconds, 3),
                                           "parts": getattr(key, "parts", None)})
        raise
    timing.seconds = time.perf_counter() - t0
    _done(folder, name, key, outputs, timing.seconds, timing.warnings)


# ---------------------------------------------------------------------------------------------
# planning

@dataclass
class StepPlan:
    """One stage of one log (or a fleet stage): its key and whether it runs."""

    stage: str
    key: str
    state: str                 # "cached" or the reason it runs
    log: str | None = None     # the log (None for fleet stages)


@dataclass
class LogPlan:
    log: Path
    folder: Path
    steps: list[StepPlan]
    keys: dict[str, str]       # artifact name -> key of the stage that makes it
    error: str | None = None


def log_folders(logs: Sequence[Path], out: Path) -> list[Path]:
    """``out/<log name>`` for each log, a suffix ``-2``, ``-3`` for repeated names and for names the
    fleet's own outputs take (a log ``classes.parquet.mcap``, ``.opal.mcap``). Every folder is another:
    a suffixed name skips one a log already has (``x.mcap``, ``x.mcap`` and ``x-2.mcap`` went to ``x``,
    ``x-2`` and ``x-2``, the third log's stages overwriting the second's). Raises :class:`OutputError`
    when a folder would be a log given (a rosbag2 folder) or lie inside one, or ``out`` itself would:
    the artifacts would be written into that log, whose content, and key, they would change."""
    given = [lg.resolve() for lg in logs]
    taken = {FILES["classes"], FILES["shape_distances"], FILES["actions"], MANIFEST_DIR}
    seen: dict[str, int] = {}
    folders = []
    for log in logs:
        name = log.name or log.resolve().name       # ("." names the folder it is)
        for suf in (".gz", ".mcap", ".db3", ".bag", ".log", ".clf"):
            if name.endswith(suf) and name != suf:
                name = name[: -len(suf)]
        k = seen.get(name, 0) + 1
        while (folder := name if k == 1 else f"{name}-{k}") in taken:
            k += 1
        seen[name] = k
        taken.add(folder)
        folders.append(out / folder)
    for where in [out, *folders]:
        w = where.resolve()
        for log, lg in zip(logs, given):
            if w == lg or lg in w.parents:
                raise OutputError(f"{log}: --out {out} would write into this log itself ({where}), "
                                  "changing its content; choose another --out")
    return folders


def plan_log(log: Path, folder: Path, params: RunParams, force: bool = False, remember: bool = True,
             only: Sequence[str] | None = None) -> LogPlan:
    """The keys and states of every stage ``log`` needs (nothing runs; the log is hashed);
    ``only``: just the named stages and, since keys chain, the stages upstream of them."""
    params = params.for_log(log)
    keys: dict[str, str] = {}
    steps: list[StepPlan] = []
    wanted = None if only is None else _with_upstream(only)
    try:
        if not log.exists():
            raise InputError(f"{log}: no such file")
        if folder.exists() and not folder.is_dir():
            raise OutputError(f"{folder}: cannot create folder (a file is there)")
        keys["log"] = log_hash(log, folder, remember)
        for s in LOG_STAGES:
            if wanted is not None and s.name not in wanted:
                continue
            if s.applies is not None and not s.applies(log, params):
                continue
            key = stage_key(s.name, s.params_used(params, log), {i: keys[i] for i in s.inputs})
            outs = [folder / FILES[o] for o in s.outputs]
            state = "forced" if force else cache_state(folder, s.name, key, outs)
            if state == "new" and (why := _foreign(folder, s.name, outs, full=False)):
                # what _claim will refuse, said by the plan too (it planned these as 'new')
                state = f"refused: {why} (use --force to overwrite)"
            steps.append(StepPlan(s.name, key, state, str(log)))
            for o in s.outputs:
                keys[o] = key
    except OpalError as err:
        return LogPlan(log, folder, steps, keys, error=str(err))
    except OSError as err:
        return LogPlan(log, folder, steps, keys, error=f"{log}: cannot read ({err.strerror or err})")
    return LogPlan(log, folder, steps, keys)


def _with_upstream(names: Sequence[str]) -> set[str]:
    """The named log stages and every log stage they read from, directly or not."""
    prod = producers()
    todo, found = list(names), set()
    while todo:
        name = todo.pop()
        if name in found:
            continue
        found.add(name)
        todo.extend(prod[i] for i in stage(name).inputs if i in prod)
    return found


def _upstream_ran(steps: list[StepPlan]) -> None:
    """A stage downstream of one that runs runs too (its key changes with its inputs' anyway;
    this only matters for 'outputs changed' upstream, whose key is the same)."""
    running: set[str] = set()
    prod = producers()
    for st in steps:
        s = stage(st.stage)
        if st.state == "cached" and any(prod.get(i) in running for i in s.inputs):
            st.state = "upstream re-ran"
        if st.state != "cached":
            running.add(st.stage)


def _fleet_state(out: Path, name: str, key: str, file: str, force: bool) -> str:
    """The plan's state of a fleet stage writing ``out/file``; an output there not made by opal run is
    refused now, not after every log's stages (:func:`_refuse_foreign`)."""
    _refuse_foreign(out, name, [out / file], force)
    return "forced" if force else cache_state(out, name, key, [out / file])


def plan_fleet(plans: Sequence[LogPlan], out: Path, params: RunParams, force: bool = False,
               distances: bool = False) -> list[StepPlan]:
    """Keys and states of the cross-log stages, from the per-log keys."""
    steps: list[StepPlan] = []
    ok = [p for p in plans if p.error is None]
    prev = "none"
    for p in ok:
        if "shapes" not in p.keys:
            continue
        key = stage_key("classify", to_dict(params["shapes"]), {"shapes": p.keys["shapes"], "classes": prev})
        outs = [p.folder / FILES["classes"], p.folder / FILES["assignments"]]
        state = "forced" if force else cache_state(p.folder, "classify", key, outs)
        steps.append(StepPlan("classify", key, state, str(p.log)))
        prev = key
    if steps:
        steps.append(StepPlan("classes", prev, _fleet_state(out, "classes", prev, FILES["classes"], force)))
    babbling = [p for p in ok if "percepts" in p.keys]
    if babbling:
        key = stage_key("learn-actions", to_dict(params["actions"]),
                        {str(i): p.keys["percepts"] for i, p in enumerate(babbling)})
        steps.append(StepPlan("learn-actions", key, _fleet_state(out, "learn-actions", key, FILES["actions"], force)))
    with_models = [p for p in ok if "models" in p.keys]
    if distances and with_models:
        key = stage_key("distances", to_dict(params["recognize"]),
                        {p.folder.name: p.keys["models"] for p in with_models})
        steps.append(StepPlan("distances", key, _fleet_state(out, "distances", key, FILES["shape_distances"], force)))
    # a classify step after one that runs runs too; after one passed over because its log failed, only
    # if that log now succeeds (known when it is done: _ready_links)
    running = False
    for st in steps:
        if st.stage in ("classify", "classes"):
            if running and st.state == "cached":
                st.state = "upstream re-ran"
            running = running or st.state not in ("cached", "log failed")
    return steps


# ---------------------------------------------------------------------------------------------
# running

@dataclass
class LogResult:
    log: str
    folder: str
    ran: list[tuple[str, float]] = dc_field(default_factory=list)    # (stage, seconds)
    cached: list[str] = dc_field(default_factory=list)
    warnings: list[str] = dc_field(default_factory=list)
    error: str | None = None


#: (artifact, count in its metadata, what it is called) that a log's summary line gives
SUMMARY_COUNTS = (("snapshots", "snapshots", "snapshot"), ("tracks", "trackers", "tracker"),
                  ("models", "models", "structural model"), ("shapes", "complete", "complete shape model"),
                  ("percepts", "steps", "percept step"))


def log_summary(folder: str | Path) -> str:
    """What a log's folder holds, from its artifacts' recorded counts: ``1,830 trackers, 218 structural
    models, …`` (an artifact not there, or with no such count, is left out)."""
    from .artifacts import count_text, read_metadata

    parts = []
    for name, key, what in SUMMARY_COUNTS:
        f = Path(folder) / FILES[name]
        try:
            md = read_metadata(f) if f.exists() else {}
        except (OpalError, OSError):
            continue
        n = (md.get("counts") or {}).get(key) if name != "percepts" else md.get("steps")
        if isinstance(n, (int, str)) and str(n).isdigit():
            parts.append(count_text(int(n), what))
    return ", ".join(parts)


def run_log(log: str | Path, folder: str | Path, params: RunParams, force: bool = False,
            on_stage: Callable[[str, str], None] | None = None, workers: int = 1) -> LogResult:
    """Run the stages ``log`` needs into ``folder`` (cached ones are skipped). Never raises for
    the log's own problems: the error is in the result. ``on_stage(folder, stage)`` (in-process
    runs only) hears of each stage as it starts. ``workers``: processes the models and percepts
    stages may use within the log (the same artifacts)."""
    log, folder = Path(log), Path(folder)
    params = params.for_log(log)
    res = LogResult(str(log), str(folder))
    try:
        make_folder(folder)
    except OpalError as err:
        res.error = str(err)
        return res
    plan = plan_log(log, folder, params, force)
    if plan.error is not None:
        res.error = plan.error
        return res
    _upstream_ran(plan.steps)
    for st in plan.steps:
        if st.state == "cached":
            res.cached.append(st.stage)
            m = read_manifest(folder, st.stage) or {}
            said = m.get("warnings")       # what it said when it ran holds of the same outputs
            res.warnings.extend(w for w in (said if isinstance(said, list) else []) if isinstance(w, str))
            continue
        try:
            res.ran.append((st.stage, _run_step(st, log, folder, params, force, on_stage, res.warnings,
                                                workers)))
        except OpalError as err:
            res.error = f"{st.stage}: {err}"
            return res
        except OSError as err:
            res.error = f"{st.stage}: {err.filename or log}: {err.strerror or err}"
            return res
    return res


def _run_step(st: StepPlan, log: Path, folder: Path, params: RunParams, force: bool,
              on_stage: Callable[[str, str], None] | None, warned: list[str], workers: int = 1) -> float:
    """Run one planned stage between its claim and its manifest; its warnings go to ``warned``.
    Returns its seconds (those its manifest records); raises what the stage raises."""
    s = stage(st.stage)
    outs = [folder / FILES[o] for o in s.outputs]
    with _claimed(folder, s.name, st.key, outs, force) as timing, reusable_heap():
        if on_stage is not None:
            on_stage(str(folder), s.name)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s.run(log, folder, params, workers=workers)
        # the log's folder is said before them ("FOLDER: models: ..."): not again after the stage
        timing.warnings = [f"{s.name}: {str(w.message).removeprefix(f'{folder}: ')}" for w in caught]
        warned.extend(timing.warnings)
    return timing.seconds


#: the stages every later one reads: the scan table, the snapshots and the trackers (§4.2)
DISCOVERY_STAGES = ("ingest", "individuate", "track")


def log_of_folder(folder: Path) -> Path:
    """The log a folder's artifacts were made from: the scan table's recorded source, else the one
    ``*.mcap`` in the folder."""
    from .artifacts import read_metadata

    scans = folder / FILES["scans"]
    if scans.exists():
        src = read_metadata(scans).get("source", {})
        p = Path(src.get("path", "")) if isinstance(src, dict) else None
        if p is not None and p.is_file():
            return p
    logs = sorted(folder.glob("*.mcap"))
    if len(logs) == 1:
        return logs[0]
    raise InputError(f"{folder}: cannot find the log: the scan table names none that exists and the folder "
                     f"holds {len(logs)} .mcap files" + (f" ({', '.join(p.name for p in logs)})" if logs else ""))


def prepare_discovery(log_or_dir: str | Path, work: str | Path | None = None, params: Any = None,
                      force: bool = False, *, ingest: Any = None) -> tuple[Path, Path]:
    """A folder holding the scan table, the individuation artifacts and the trackers, and its log.

    Given a log: ingest → individuate → track into ``work`` (made if needed) through the stage
    cache, so a work folder's artifacts are reused only when they were made from this log's
    content with these parameters (``params``: the ``[discovery]`` parameters, default
    :class:`DiscoveryParams`); ``force`` re-runs every stage. Given a folder of artifacts beside its
    log: the stages whose outputs are missing run into it; its artifacts are never replaced.
    ``ingest``: the ``[ingest]`` parameters (default :class:`IngestParams`).
    Raises :class:`OpalError` (nothing half-written) for a log a stage cannot read.
    """
    from .readers import is_log

    p = Path(log_or_dir)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if not is_log(p):
        return _complete_folder(p, params), log_of_folder(p)
    if work is None:
        raise ParameterError(f"{p}: a work folder is needed for the artifacts of a log")
    folder = Path(work)
    if not force:
        _check_same_log(folder, p)
    make_folder(folder)
    rp = load_run_params()
    if params is not None:
        rp = RunParams({**rp.tables, "discovery": params})
    if ingest is not None:
        rp = RunParams({**rp.tables, "ingest": ingest})
    plan = plan_log(p, folder, rp, force, only=DISCOVERY_STAGES)
    if plan.error is not None:
        raise InputError(plan.error)
    _upstream_ran(plan.steps)
    warned: list[str] = []
    for st in plan.steps:
        if st.state != "cached":
            _run_step(st, p, folder, rp, force, None, warned)
    for w in warned:
        warnings.warn(w, stacklevel=2)
    return folder, p


def _check_same_log(folder: Path, log: Path) -> None:
    """Raise :class:`OutputError` when ``folder`` holds a scan table made from another log (another
    size, or another first MiB: :func:`stages.ingest.source_identity`): its artifacts are another
    run's results, replaced only with ``force``. A table of the same content (a copy, a log
    simulated again the same) is this log's, and the stage cache decides what to re-run."""
    from .artifacts import read_metadata

    scans = folder / FILES["scans"]
    if not scans.is_file():
        return
    try:
        made = read_metadata(scans).get("source", {})
    except OpalError:
        return                   # not a readable table: the stages replace it as a failed result
    if not isinstance(made, dict) or "sha256_first_mib" not in made:
        return
    now = _log_identity(log)
    if now is not None and (made.get("size"), made.get("sha256_first_mib")) != now:
        raise OutputError(f"{folder}: holds the artifacts of another log ({made.get('path', '?')}), not of {log}: "
                          "give another work folder, or --force to replace them")


def _complete_folder(folder: Path, params: Any) -> Path:
    """Run into a folder of artifacts the discovery stages whose outputs are missing (and every
    one after the first that runs)."""
    from .discovery_params import DiscoveryParams
    from .individuate import individuate
    from .ingest import ingest
    from .track import track

    dp = params if params is not None else DiscoveryParams()
    scans = folder / FILES["scans"]
    redo = not scans.exists()
    if redo:
        ingest(log_of_folder(folder), scans, force=True)
    if redo or not (folder / FILES["snapshots"]).exists():
        individuate(scans, folder, dp, force=True)
        redo = True
    if redo or not all((folder / FILES[a]).exists() for a in stage("track").outputs):
        track(folder, dp, force=True)
    return folder


def run_classify_step(folder: str | Path, prev_classes: str | Path | None, key: str, params: RunParams,
                      force: bool = False, rerun: bool = False, map_fn: Any = None) -> str:
    """Classify one log's shapes against the classes after the previous log (unless cached and not
    ``rerun``: the plan says a step re-runs after one upstream of it did); returns the class file.
    ``map_fn``: how the distances to the prototypes are spread (:func:`stages.classify.classify_images`)."""
    from .classify import classify

    folder = Path(folder)
    outs = [folder / FILES["classes"], folder / FILES["assignments"]]
    if force or rerun or cache_state(folder, "classify", key, outs) != "cached":
        with _claimed(folder, "classify", key, outs, force), reusable_heap():
            # a class founded here names the log's folder, not its path: the same wherever DIR is
            classify(folder, params["shapes"], classes_file=prev_classes, force=True, origin=folder.name,
                     map_fn=map_fn)
    return str(outs[0])


def publish_classes(src: str | Path | None, out: str | Path, key: str, force: bool = False, rerun: bool = False
                    ) -> str | None:
    """Copy the class-set chain's last classes ``src`` to ``out``'s class set; None (nothing written)
    when ``src`` is None: no log was classified (every log failed)."""
    if src is None:
        return None
    out = Path(out)
    dest = out / FILES["classes"]
    if not (force or rerun) and cache_state(out, "classes", key, [dest]) == "cached":
        return str(dest)
    with _claimed(out, "classes", key, [dest], force), atomic_path(dest) as tmp:
        shutil.copyfile(src, tmp)
    return str(dest)


def run_learn_actions(folders: Sequence[str | Path], logs: Sequence[str | Path], out: str | Path, key: str,
                      params: RunParams, force: bool = False) -> str:
    from .filters import learn_from_percepts

    out = Path(out)
    dest = out / FILES["actions"]
    if not force and cache_state(out, "learn-actions", key, [dest]) == "cached":
        return str(dest)
    with _claimed(out, "learn-actions", key, [dest], force), reusable_heap():
        learn_from_percepts([Path(f) / FILES["percepts"] for f in folders], [Path(g) for g in logs], dest,
                            params["actions"], force=True)
    return str(dest)


@dataclass
class RunReport:
    """What ``opal run`` did."""

    logs: list[LogResult]
    fleet: list[tuple[str, str]]          # (stage, "ran" | "cached" | error)
    seconds: float

    @property
    def failed(self) -> list[LogResult]:
        return [r for r in self.logs if r.error is not None]

    @property
    def work_done(self) -> int:
        return sum(len(r.ran) for r in self.logs) + sum(1 for _, s in self.fleet if s == "ran")


def find_logs(paths: Iterable[str | Path], named: bool = False) -> list[Path]:
    """The logs named: files as they are; a rosbag2 folder (``metadata.yaml``) as one log; any other
    folder searched (not recursively) for logs, in name order. ``named`` (the paths a user gave): a
    file named that is no log at all, such as a Parquet table, is refused (a folder's damaged file
    fails at its ingest, and the other logs run)."""
    from .readers import is_rosbag2_folder, not_a_log

    def logs_in(folder: Path) -> list[Path]:
        return sorted(q for q in folder.iterdir()
                      if (q.is_file() and q.name.endswith(LOG_SUFFIXES) and not q.name.startswith("."))
                      or is_rosbag2_folder(q))

    out: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise InputError(f"{p}: no such file or folder")
        if p.is_dir() and not is_rosbag2_folder(p):
            found = logs_in(p)
            if not found:
                below = {q.name: len(logs_in(q)) for q in sorted(p.iterdir())
                         if q.is_dir() and not q.name.startswith(".") and not is_rosbag2_folder(q)}
                below = {k: n for k, n in below.items() if n}
                hint = ("; its subfolders hold some (not searched: name them): "
                        + ", ".join(f"{k}/ ({n})" for k, n in below.items())) if below else ""
                raise InputError(f"{p}: no logs in this folder (looked for {', '.join(LOG_SUFFIXES)} and "
                                 f"rosbag2 folders){hint}")
            out.extend(found)
        else:
            why = not_a_log(p) if named and p.is_file() else None
            if why:     # refused before any folder is made for it
                raise InputError(why)
            out.append(p)
    if not out:
        raise ParameterError("no logs given")
    check_distinct_logs(out)
    return out


def _log_identity(log: Path) -> tuple[int, str] | None:
    """The (size, SHA-256 of the first MiB) a scan table records of its log
    (:func:`stages.ingest.source_identity` of :func:`stages.readers.source_file`); None when the log
    cannot be read."""
    from .ingest import source_identity
    from .readers import source_file

    data = source_file(log)
    if data is None:
        return None
    try:
        ident = source_identity(data)
    except OSError:
        return None
    return ident["size"], ident["sha256_first_mib"]


def check_distinct_logs(logs: Sequence[Path], given: Sequence[Path] | None = None) -> None:
    """Raise :class:`InputError` when two of ``logs`` are the same log: the same file once resolved (a
    log named twice, or in a folder named too), or the same content (a copy under another name); its
    scans would count twice. ``given``: how each was named (a folder of its artifacts, say), for the
    message. Cheap for distinct logs (size and first MiB, :func:`stages.ingest.source_identity`); only
    logs that agree there are compared whole."""
    names = list(given) if given is not None else list(logs)
    seen: dict[Path, Path] = {}
    for q, name in zip(logs, names):
        key = q.resolve()
        if key in seen:
            raise InputError(f"{name}: the same log as {seen[key]}, given twice (its scans would count twice)")
        seen[key] = name
    # a file inside a rosbag2 folder given too (its storage file, the same messages)
    inside = {f.resolve(): name for q, name in zip(logs, names) if q.is_dir() for f in _log_files(q)}
    for q, name in zip(logs, names):
        if not q.is_dir() and q.resolve() in inside:
            raise InputError(f"{name}: part of the rosbag2 folder {inside[q.resolve()]}, given too (its scans "
                             "would count twice)")
    groups: dict[tuple[int, str], list[Path]] = {}
    for q in logs:
        ident = _log_identity(q)
        if ident is None:
            continue                     # missing or unreadable: its own stage says so
        same = groups.setdefault(ident, [])
        for other in same:
            a, b = _log_files(q), _log_files(other)
            if len(a) == len(b) and all(filecmp.cmp(x, y, shallow=False) for x, y in zip(a, b)):
                raise InputError(f"{q}: the same content as {other}, given twice (its scans would count twice)")
        same.append(q)


def dry_run(logs: Sequence[Path], out: Path, params: RunParams, force: bool = False,
            distances: bool = False) -> list[StepPlan]:
    """The plan: every stage of every log and every fleet stage, with ``cached`` or why it runs (an
    ``out`` the run could not make its folder refused, as the run refuses it)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: cannot create folder (a file is there)")
    plans = [plan_log(log, f, params, force, remember=False) for log, f in zip(logs, log_folders(logs, out))]
    steps: list[StepPlan] = []
    for p in plans:
        _upstream_ran(p.steps)
        steps.extend(p.steps)
        if p.error is not None:
            steps.append(StepPlan("(log)", "", f"error: {p.error}", str(p.log)))
    fleet = plan_fleet(plans, out, params, force, distances)
    # a class-set link passed over because its log failed: the run tries the log again, and if it now
    # succeeds the links after it run too (_ready_links), which no key can tell beforehand
    failed = next((st.log for st in fleet if st.stage == "classify" and st.state == "log failed"), None)
    if failed is not None:
        after = False
        for st in fleet:
            after = after or st.log == failed
            if after and st.stage in ("classify", "classes") and st.state == "cached":
                st.state = f"runs if {Path(failed).name} now succeeds"
    return steps + fleet


def _connect(address: str) -> Any:
    try:
        from distributed import Client
    except ImportError as err:  # pragma: no cover - a dependency
        raise ParameterError("--scheduler needs dask.distributed (pip install 'dask[distributed]')") from err
    from distributed.comm.addressing import parse_address, parse_host_port

    try:   # before the Client: one made from a bad address still closes itself at exit, 20 s and a traceback
        scheme, location = parse_address(address)
        if scheme in ("tcp", "tls"):
            host, port = parse_host_port(location)
            if not host or not 0 < int(port) < 65536:
                raise ValueError(f"{'no host' if not host else f'port {port} is not 1..65535'}")
    except ValueError as err:
        raise ParameterError(f"--scheduler {address}: not a scheduler address ({err}); e.g. tcp://HOST:8786") from None
    if scheme != "tcp":     # tls needs certificates opal does not configure; udp, http, inproc are no scheduler's
        raise ParameterError(f"--scheduler {address}: opal connects over tcp:// only, not {scheme}:// "
                             "(e.g. tcp://HOST:8786)")
    _probe_scheduler(address)
    try:
        return Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as err:
        raise InputError(f"cannot reach the Dask scheduler at {address} within 10 s ({err})") from None


def _probe_scheduler(address: str, timeout_s: float = 10.0) -> None:
    """Ask ``address`` for its identity over Dask's own protocol before a Client is made: a Client made
    to an address nothing answers on, or where another server answers (an HTTP server's reply read as
    Dask's frames asks for exabytes), fails with a traceback and then waits 20 s at exit to close."""
    import asyncio

    from distributed.comm import CommClosedError, connect

    async def identity() -> Any:
        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    try:
        asyncio.get_running_loop()
        return                  # inside a running event loop (a notebook): the Client's own checks only
    except RuntimeError:
        pass
    try:   # the whole exchange is timed: connect's own timeout covers the TCP connect, not the handshake
        reply = asyncio.run(asyncio.wait_for(identity(), timeout_s))
    except CommClosedError:    # an OSError too, but no timeout: the peer hung up (a tls:// scheduler does)
        raise InputError(f"{address} closed the connection without answering as a Dask scheduler (a tls:// "
                         "scheduler, or another service?)") from None
    except (OSError, TimeoutError) as err:
        raise InputError(f"cannot reach the Dask scheduler at {address} within {timeout_s:g} s "
                         f"({str(err) or 'no answer'})") from None
    except Exception:  # noqa: BLE001 - what a server that is no Dask scheduler makes the reader raise
        # (an HTTP server's or proxy's reply, read as Dask's frame lengths, asks for exabytes: the
        # reader's MemoryError says nothing to the user, so it is not named)
        raise InputError(f"{address} does not answer as a Dask scheduler (its reply is not Dask's protocol: "
                         "another service, perhaps an HTTP server or proxy, answers there)") from None
    if not (isinstance(reply, dict) and reply.get("type") == "Scheduler"):
        raise InputError(f"{address} does not answer as a Dask scheduler (its identity: {str(reply)[:120]})")


#: (run on each Dask worker) the opal version it imports. A lambda, so that Dask pickles it by value:
#: a worker that cannot import opal must still load the function to say so (a task of opal's own
#: functions would fail to load there, and the run would wait for it forever)
_WORKER_OPAL_VERSION = lambda: __import__("stages.artifacts", fromlist=["OPAL_VERSION"]).OPAL_VERSION  # noqa: E731
#: (run on each Dask worker) its :func:`code_digest` ("" from an opal without one)
_WORKER_OPAL_CODE = lambda: getattr(__import__("stages.pipeline", fromlist=["code_digest"]),  # noqa: E731
                                    "code_digest", lambda: "")()


def check_workers(client: Any, address: str, wait_s: float = 10.0) -> None:
    """That the cluster at ``address`` has workers (one joins within ``wait_s``) and that each imports
    this opal (:data:`~stages.artifacts.OPAL_VERSION` and :func:`code_digest`), else an
    :class:`InputError` naming the first worker that does not: the same artifacts need the same code."""
    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        raise InputError(f"the Dask scheduler at {address} has no workers (none joined within {wait_s:g} s)") from None
    found = client.run(_WORKER_OPAL_VERSION, on_error="return")
    for worker, version in sorted(found.items()):
        if isinstance(version, BaseException):
            raise InputError(f"the Dask worker {worker} cannot import opal ({type(version).__name__}: {version}); "
                             f"install opal {OPAL_VERSION} where the workers run")
        if version != OPAL_VERSION:
            raise InputError(f"the Dask worker {worker} runs opal {version}, not {OPAL_VERSION} as here: "
                             "its artifacts would differ")
    for worker, code in sorted(client.run(_WORKER_OPAL_CODE, on_error="return").items()):
        if code != code_digest():
            raise InputError(f"the Dask worker {worker} runs opal {OPAL_VERSION} from other code than here "
                             "(its stages package differs): its artifacts could differ")


def run_pipeline(paths: Sequence[str | Path], out: str | Path, params: RunParams | None = None, *,
                 workers: int = 1, scheduler: str | None = None, force: bool = False, distances: bool = False,
                 on_log: Callable[[LogResult], None] | None = None,
                 on_fleet: Callable[[str, str], None] | None = None,
                 on_stage: Callable[[str, str], None] | None = None, lend_idle: bool = True) -> RunReport:
    """Run the graph over the logs ``paths`` name into ``out`` (see the module docstring). ``lend_idle``:
    with ``workers > 1`` and several logs, lend the pool's idle processes to the models and percepts
    stages of the logs still running (:func:`stages.workers.log_pool`; the artifacts are the same either
    way, ``benchmarks/run_uneven.py`` measures what it saves)."""
    t0 = time.perf_counter()
    params = params or load_run_params()
    if workers < 1:
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    from .filters import forget_warnings

    forget_warnings()       # each run says its warnings once (the plan and the run both ask)
    logs = find_logs(paths)
    if scheduler is not None:
        scheduler = scheduler.strip()
        if not scheduler:
            raise ParameterError("--scheduler needs an address (e.g. tcp://HOST:8786)")
    out = Path(out)
    params = params.pinned(logs)          # (the [[log]] entries matched on the paths as given)
    folders = log_folders(logs, out)      # (refuses an out in a log before making anything there)
    make_folder(out)
    with run_lock(out):
        client = _connect(scheduler) if scheduler else None
        try:
            if client is not None:
                check_workers(client, str(scheduler))
                # a worker resolves a relative path against its own working directory, not ours
                logs, folders = [p.resolve() for p in logs], [f.resolve() for f in folders]
            results, fleet = _execute(logs, folders, out.resolve() if client is not None else out, params, force,
                                      workers, client, distances,
                                      on_log or (lambda r: None), on_fleet or (lambda s, m: None), on_stage,
                                      lend_idle)
        finally:
            if client is not None:
                client.close()
    _say_earlier_fleet_outputs(out, fleet)
    return RunReport(results, fleet, time.perf_counter() - t0)


#: the fleet stages and what each writes into DIR
FLEET_OUTPUTS = (("classes", "classes"), ("learn-actions", "actions"), ("distances", "shape_distances"))


def _say_earlier_fleet_outputs(out: Path, fleet: Sequence[tuple[str, str]]) -> None:
    """Warn of a DIR-level output this run did not make but an earlier one did (``DIR/actions.json``
    after a run whose logs were all babbling logs, then one with none): it is left as it was, as
    every earlier result is, but it is not this run's, which a reader of DIR could not tell."""
    made = {name for name, _ in fleet}
    for stage_name, artifact in FLEET_OUTPUTS:
        dest = out / FILES[artifact]
        if stage_name not in made and dest.exists():     # (not planned, or its logs all failed)
            warnings.warn(f"{dest}: from an earlier run; this run made no {dest.name}, so it is left as it was",
                          stacklevel=3)


@contextlib.contextmanager
def run_lock(out: Path) -> Iterator[None]:
    """``out`` held by this run: an exclusive ``flock`` on the folder itself for the duration, or an
    :class:`OutputError`. Two runs into one folder both claimed its stages and wrote the same
    artifacts. The lock is on the folder, so it adds no file (a run that fails leaves a folder it
    made empty, to be removed); the kernel drops it when the process ends, however it ends (a
    SIGKILL too), so no stale lock is left to clear."""
    import fcntl

    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputError(f"{out}: another opal run is writing into this folder; wait for it to finish "
                              "or choose another --out") from None
        except OSError as err:
            # NFS emulates flock with byte-range locks, which need a file open for writing (EBADF on a
            # folder); some FUSE or SMB mounts have no locks (ENOLCK, EOPNOTSUPP): run unlocked, said
            warnings.warn(f"{out}: cannot lock the folder ({err.strerror}); a second opal run into it would "
                          "not be refused", stacklevel=3)
        yield
    finally:
        os.close(fd)


def classify_after(result: LogResult, folder: str, prev: str | None, key: str, rerun: bool, params: RunParams,
                   force: bool = False, map_fn: Any = None, spread: bool = False) -> str | None:
    """One link of the class-set chain: classify ``folder`` against ``prev`` once its log is done;
    a log that failed passes the previous classes on unchanged. ``map_fn``: see
    :func:`run_classify_step`; ``spread`` (in a Dask task): spread the distances over the cluster."""
    if result.error is not None:
        # recorded as passed over, never as done: once the log is mended its classification must run
        # (a "done" with no outputs read as cached, and the next run failed on the missing classes)
        with contextlib.suppress(OSError):
            _write_manifest(Path(folder), "classify", {"key": key, "state": "log failed", "error": result.error})
        return prev
    if spread:
        from distributed import worker_client

        # the task leaves its thread while it waits, so this worker runs distances too
        with worker_client() as c:
            def on_cluster(f: Callable[[Any], float], xs: Iterable[Any]) -> Iterator[float]:
                return iter(c.gather(c.map(f, list(xs), pure=False, priority=20)))

            return run_classify_step(folder, prev, key, params, force, rerun=rerun, map_fn=on_cluster)
    return run_classify_step(folder, prev, key, params, force, rerun=rerun, map_fn=map_fn)


def _ready_links(pending: list[StepPlan], results: Sequence[LogResult | None], index: dict[str, int],
                 stop: Callable[[], bool] = lambda: False, final: Sequence[StepPlan] = ()
                 ) -> Iterator[tuple[StepPlan, int]]:
    """Pop the class-set steps whose turn has come (their log is done, in log order) with their
    log's number, until one is not ready or ``stop()``. A step passed over last time because its log
    failed, whose log now succeeded, adds that log's classes; one whose log added them last time and
    now fails takes them away: the steps after it, and the published class set (``final``), then run
    too (their keys cannot tell)."""
    while pending and not stop() and results[index[pending[0].log]] is not None:  # type: ignore[index]
        st = pending.pop(0)
        i = index[st.log]  # type: ignore[index]
        failed = results[i].error is not None  # type: ignore[union-attr]
        # the plan's keys chain through this link as it was last time: when the log then failed and
        # now succeeds, or then added its classes and now fails (its classes would have stayed in
        # the later links and the class set, cached), the later ones must run
        if (st.state == "log failed") != failed:
            for later in [*pending, *final]:
                if later.state == "cached":
                    later.state = "upstream re-ran"
        yield st, i


def _execute(logs: Sequence[Path], folders: Sequence[Path], out: Path, params: RunParams, force: bool,
             workers: int, client: Any, distances: bool, on_log: Callable[[LogResult], None],
             on_fleet: Callable[[str, str], None], on_stage: Callable[[str, str], None] | None,
             lend_idle: bool = True) -> tuple[list[LogResult], list[tuple[str, str]]]:
    """Run every log's chain and the fleet stages. The class-set chain is pipelined: log *i* is
    classified as soon as its chain and log *i − 1*'s classification are done, while other logs
    are still running (a chain of tasks on a cluster; the parent process with a local pool)."""
    # nothing written yet: a fleet output in the way (not the runner's, no --force) is refused with
    # no log folder made
    plans = [plan_log(lg, f, params, remember=False) for lg, f in zip(logs, folders)]
    steps = plan_fleet([p for p in plans if p.error is None], out, params, force, distances)
    # not refused: each log's digest is remembered now (from this process's memo, no second read), for
    # the pool's processes and the cluster's workers, which do not share that memo
    for lg, f, pl_ in zip(logs, folders, plans):
        if pl_.error is None:
            with contextlib.suppress(OpalError, OSError):
                log_hash(lg, f, remember=True)
    cls_steps = [st for st in steps if st.stage == "classify"]
    index = {str(lg): i for i, lg in enumerate(logs)}
    done: list[tuple[str, str]] = []

    def note(name: str, state: str) -> None:
        done.append((name, state))
        on_fleet(name, state)

    def ran(st: StepPlan) -> str:
        return "cached" if st.state == "cached" else "ran"

    results: list[LogResult | None] = [None] * len(logs)

    def every_log_done() -> bool:
        """The cluster or pool then has nothing left but the chain: its links spread their distances."""
        return all(r is not None for r in results)
    args = [(str(lg), str(f)) for lg, f in zip(logs, folders)]
    prev: Any = None
    final = [st for st in steps if st.stage == "classes"]
    tasks: list[tuple[str, Any, StepPlan]] = []
    if client is not None:
        from distributed import as_completed

        # Logs go in no faster than the cluster has threads: a log queued on a busy worker would
        # start before the chain's next link (ready only when the log before it is done), and the
        # chain would trail to the end, each link then waiting for the last (measured: 6 of 8
        # links run one after another after the last log). Each link is submitted as soon as
        # its log is done, before the next log, and has priority over logs.
        slots = max(1, sum(client.nthreads().values()))
        pending_dask = list(cls_steps)
        at: dict[str, int] = {}
        ac = as_completed(loop=client.loop)

        def submit_log(i: int) -> None:
            fut = client.submit(run_log, args[i][0], args[i][1], params=params, force=force, pure=False)
            at[fut.key] = i
            ac.add(fut)

        def link() -> None:
            nonlocal prev
            for st, i in _ready_links(pending_dask, results, index, final=final):
                prev = client.submit(classify_after, results[i], args[i][1], prev, st.key, st.state != "cached",
                                     params, force, spread=every_log_done(), pure=False, priority=10)

        for i in range(min(slots, len(args))):
            submit_log(i)
        nxt = min(slots, len(args))
        for fut in ac:
            r = fut.result()
            results[at.pop(fut.key)] = r
            on_log(r)
            link()
            if nxt < len(args):
                submit_log(nxt)
                nxt += 1
        if final and prev is not None:
            tasks.append(("classes", client.submit(publish_classes, prev, str(out), final[0].key, force,
                                                   final[0].state != "cached", pure=False, priority=10), final[0]))
    else:
        pending = list(cls_steps)
        failed_chain = False

        def advance(pool: Any = None) -> None:
            """Classify every log whose turn has come (its chain is done); ``pool``: an executor with
            nothing else to do, over which the distances to the prototypes are spread."""
            nonlocal prev, failed_chain
            # B023 false positive: the lambda must read failed_chain late (it is nonlocal, set in the loop body),
            # so _ready_links stops as soon as a classification fails; binding it early would be the bug.
            for st, i in _ready_links(pending, results, index, lambda: failed_chain, final):  # noqa: B023
                try:
                    prev = classify_after(results[i], args[i][1], prev, st.key, st.state != "cached", params,
                                          force, map_fn=pool.map if pool is not None else None)  # type: ignore[arg-type]
                    note(f"classify {folders[i].name}", ran(st) if results[i].error is None else "skipped (log failed)")
                except OpalError as err:
                    note("classify", f"error: {logs[i]}: {err}")
                    failed_chain, prev = True, None

        # a pool only for two logs or more with work to do: a re-run with nothing to do starts no
        # processes, and a single changed log has the processes for its stages instead
        busy = sum(1 for p in plans if p.error is None and (force or any(st.state != "cached" for st in p.steps)))
        if workers > 1 and busy > 1:
            from concurrent.futures import as_completed as completed

            with log_pool(workers, len(args), lend=lend_idle) as (pool, finished):
                pf = {pool.submit(run_log, a[0], a[1], params, force): i for i, a in enumerate(args)}
                for fut in completed(pf):
                    finished()
                    results[pf[fut]] = fut.result()
                    on_log(results[pf[fut]])  # type: ignore[arg-type]
                    advance(pool if every_log_done() else None)
        else:
            for i, a in enumerate(args):
                # one log at a time: the pool's processes serve its stages instead
                results[i] = run_log(a[0], a[1], params, force, on_stage=on_stage, workers=workers)
                on_log(results[i])  # type: ignore[arg-type]
                advance()
        advance()
        if final and prev is not None:
            publish_classes(prev, out, final[0].key, force, final[0].state != "cached")
            note("classes", ran(final[0]))
    res = [r for r in results if r is not None]
    if client is not None:
        for st in cls_steps:
            i = index[st.log]  # type: ignore[index]
            note(f"classify {folders[i].name}", ran(st) if res[i].error is None else "skipped (log failed)")
    ok_folders = {r.folder for r in res if r.error is None}
    la = [st for st in steps if st.stage == "learn-actions"]
    if la:
        bab = [p for p in plans if "percepts" in p.keys and str(p.folder) in ok_folders]
        largs = ([str(p.folder) for p in bab], [str(p.log) for p in bab], str(out), la[0].key, params, force)
        if client is not None:
            tasks.append(("learn-actions", client.submit(run_learn_actions, *largs, pure=False), la[0]))
        elif bab:
            try:
                run_learn_actions(*largs)
                note("learn-actions", ran(la[0]))
            except OpalError as err:
                note("learn-actions", f"error: {err}")
    for name, fut, st in tasks:
        try:
            if fut.result() is None:       # no log classified: no class set, as with a local run
                continue
            note(name, ran(st))
        except OpalError as err:
            note(name, f"error: {err}")
    dist = [st for st in steps if st.stage == "distances"]
    if dist:
        folders_m = [str(p.folder) for p in plans if "models" in p.keys and str(p.folder) in ok_folders]
        try:
            run_distances(folders_m, out, dist[0].key, params, force, client=client, workers=workers)
            note("distances", ran(dist[0]))
        except OpalError as err:
            note("distances", f"error: {err}")
    return res, done


#: f_C pairs per task of the distance matrix (a task is then some seconds of work)
DISTANCE_BLOCK = 32


def distance_block(folders: Sequence[str], index: Sequence[tuple[int, int]], pairs: Sequence[tuple[int, int]],
                   params: RunParams) -> list[float]:
    """f_C (eq. 5.5) of ``pairs`` of the models ``index`` names ((folder number, model row)): one task."""
    from .recognize import distance_matrix
    from .structural import load_models

    need = sorted({index[i][0] for pr in pairs for i in pr})
    loaded = {f: load_models(folders[f])[1] for f in need}
    local = sorted({i for pr in pairs for i in pr})
    pos = {g: k for k, g in enumerate(local)}
    models = [loaded[index[g][0]][index[g][1]] for g in local]
    with reusable_heap():
        D = distance_matrix(models, params["recognize"], pairs=[(pos[a], pos[b]) for a, b in pairs])
    return [float(D[pos[a], pos[b]]) for a, b in pairs]


def run_distances(folders: Sequence[str], out: str | Path, key: str, params: RunParams, force: bool = False, *,
                  client: Any = None, workers: int = 1) -> str:
    """The pairwise f_C matrix of every structural model of every log (the cross-log shape
    hierarchy's input), in blocks of :data:`DISTANCE_BLOCK` pairs: Dask tasks on a cluster, a
    process pool with ``workers > 1``. Writes ``out/shape_distances.parquet`` (one row per pair)."""
    from .artifacts import write_table

    out = Path(out)
    dest = out / FILES["shape_distances"]
    if not force and cache_state(out, "distances", key, [dest]) == "cached":
        return str(dest)
    with _claimed(out, "distances", key, [dest], force):
        table, models = _distance_table(folders, params, client, workers)
        write_table(table, dest, distances_schema(), "shape_distances", params=to_dict(params["recognize"]),
                    source={"logs": [Path(f).name for f in folders]},
                    extra={"models": models, "pairs": table.num_rows}, force=True)
    return str(dest)


def distances_schema() -> Any:
    """The declared schema of ``shape_distances.parquet`` (one row per pair of models; made on demand, so
    that importing this module does not import pyarrow)."""
    import pyarrow as pa

    return pa.schema([pa.field("log_a", pa.string(), nullable=False), pa.field("model_a", pa.int64(), nullable=False),
                      pa.field("log_b", pa.string(), nullable=False), pa.field("model_b", pa.int64(), nullable=False),
                      pa.field("f_c", pa.float64(), nullable=False)])


def _distance_table(folders: Sequence[str | Path], params: RunParams, client: Any, workers: int) -> tuple[Any, int]:
    """(the table of f_C for every pair of the logs' models, how many models) for :func:`run_distances`."""
    import pyarrow as pa

    index = [(f, int(m)) for f, folder in enumerate(folders)
             for m in read_parquet(Path(folder) / FILES["models"], columns=["model_id"])["model_id"].to_pylist()]
    rows = list(range(len(index)))
    pairs = [(i, j) for i in rows for j in rows if i < j]
    blocks = [pairs[k:k + DISTANCE_BLOCK] for k in range(0, len(pairs), DISTANCE_BLOCK)]
    if client is not None:
        futs = [client.submit(distance_block, list(folders), index, b, params, pure=False) for b in blocks]
        vals = [v for f in futs for v in f.result()]
    elif workers > 1 and len(blocks) > 1:
        with spawn_pool(workers) as pool:
            vals = [v for r in pool.map(distance_block, [list(folders)] * len(blocks), [index] * len(blocks), blocks,
                                        [params] * len(blocks)) for v in r]
    else:
        vals = [v for b in blocks for v in distance_block(list(folders), index, b, params)]
    names = [Path(f).name for f in folders]
    table = pa.table({"log_a": [names[index[a][0]] for a, _ in pairs], "model_a": [index[a][1] for a, _ in pairs],
                      "log_b": [names[index[b][0]] for _, b in pairs], "model_b": [index[b][1] for _, b in pairs],
                      "f_c": vals}, schema=distances_schema())
    return table, len(index)


def artifact_digest(path: str | Path) -> str:
    """SHA-256 of an artifact's content: a Parquet table's columns and its parameters (not the
    paths it records, nor wall-clock columns ``*_seconds``, nor how its rows fall into row groups),
    a JSON file's content less its ``source``. Equal digests = the same result."""
    import pyarrow as pa

    p = Path(path)
    if p.suffix == ".json":
        d = json.loads(p.read_text())
        if isinstance(d, dict):
            d.pop("source", None)
        return _digest(d)
    t = read_parquet(p)
    md = t.schema.metadata or {}
    # one chunk per column: the same rows written in other row groups (``[ingest] batch_scans``) are the
    # same content, but an IPC stream writes one record batch per chunk
    t = t.drop_columns([c for c in t.column_names if c.endswith("_seconds")]).combine_chunks()
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, t.schema.remove_metadata()) as w:
        w.write_table(t.replace_schema_metadata(None))
    h = hashlib.sha256(sink.getvalue().to_pybytes())
    h.update(md.get(b"opal:params", b""))
    return h.hexdigest()


def folder_digests(out: str | Path) -> dict[str, str]:
    """``artifact_digest`` of every artifact under ``out`` (relative path → digest)."""
    out = Path(out)
    names = set(FILES.values())
    return {str(p.relative_to(out)): artifact_digest(p) for p in sorted(out.rglob("*"))
            if p.is_file() and p.name in names and MANIFEST_DIR not in p.parts}


def params_fingerprint(params: RunParams) -> dict[str, Any]:
    """The parameters as plain tables (for reports)."""
    return {k: to_dict(v) for k, v in params.tables.items()}


__all__ = ["LOG_STAGES", "FLEET_STAGES", "Stage", "RunParams", "load_run_params", "run_pipeline", "dry_run",
           "find_logs", "graph_order", "run_log", "prepare_discovery", "log_of_folder", "DISCOVERY_STAGES",
           "RunReport", "LogResult", "artifact_digest", "folder_digests"]
