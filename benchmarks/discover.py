"""Scans per second of the discovery stages, ingest → individuate (→ track), and their peak memory.

    .venv/bin/python benchmarks/discover.py [--minutes 20] [--wide-seconds 120] [--repeats 5]

Two simulated logs (the discovery scenario, seed 1):

* the thesis's laser: 181 beams over 180°, 12 Hz, 8 m, ``--minutes`` long (the scenario's
  programme, people walking through and objects placed and moved, ends after about 260 s; a
  final wait keeps the robot standing in the room for the rest);
* a modern one: 1081 beams over 270°, 40 Hz, 30 m, ``--wide-seconds`` long.

Every stage runs ``--repeats`` times, each in a fresh process (so its peak RSS is its own, from
``resource.getrusage``; the stage's module, numpy, pandas and pyarrow are imported before the clock
starts, but what the stage imports on its first call, as a CLI run does, is timed: for ingest the
log readers, mcap, lz4, sqlite3…, about 0.08 s of a first call against a warm one); the medians are
printed:
scans/s by wall clock and by CPU time (one core: nothing here is multi-threaded), and the peak
RSS. A short 181-beam log is measured too, to
show that memory does not grow with the log's length. Target: ≥ 5,000 scans/s on one core for
the 181-beam log through ingest → tracks.

To add a stage, append it to :data:`STAGES` (a name and the code a child process runs).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (name, the code a child process runs with ``log``, ``work`` defined; it sets ``n`` = scans)
STAGES: list[tuple[str, str]] = [
    ("ingest", "from stages.ingest import ingest\n"
               "n = ingest(log, work / 'scans.parquet', force=True).scans"),
    ("individuate", "from stages.individuate import individuate\n"
                    "n = individuate(work / 'scans.parquet', work, force=True).scans"),
    ("track", "from stages.track import track\n"
              "from stages.artifacts import read_metadata\n"
              "track(work, force=True)\n"
              "n = read_metadata(work / 'snapshots.parquet')['n_scans']"),
]

_CHILD = """
import json, resource, sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
log, work = Path({log!r}), Path({work!r})
# pyarrow imports pandas on its first numpy conversion (~0.5 s): an import, not per-scan work
import numpy, pandas, pyarrow
pyarrow.array(numpy.arange(3))
{imports}
t0, c0 = time.perf_counter(), time.process_time()
{body}
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({{"n": n, "wall": wall, "cpu": cpu,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def _run_stage(code: str, log: Path, work: Path) -> dict[str, float] | str:
    imports = "\n".join(ln for ln in code.splitlines() if ln.startswith(("from ", "import ")))
    body = "\n".join(ln for ln in code.splitlines() if not ln.startswith(("from ", "import ")))
    src = _CHILD.format(root=str(ROOT), log=str(log), work=str(work), imports=imports, body=body)
    out = subprocess.run([sys.executable, "-c", src], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        lines = out.stderr.strip().splitlines()
        return lines[-1] if lines else f"exit code {out.returncode}"
    return json.loads(out.stdout.strip().splitlines()[-1])


def scenario_file(folder: Path, name: str, duration: float, laser: dict[str, float] | None = None) -> Path:
    """The discovery scenario lasting ``duration`` s: its programme, then a wait to the end."""
    text = (ROOT / "data" / "scenarios" / "discovery.toml").read_text()
    lines = []
    for ln in text.splitlines():
        if ln.strip().startswith("duration =") and not lines_have_steps(lines):
            ln = f"duration = {duration:.1f}"
        lines.append(ln)
    text = "\n".join(lines) + f'\n\n[[step]]\ntype = "wait"\nduration = {duration:.1f}\n'
    if laser:
        body = "\n".join(f"{k} = {v}" for k, v in laser.items())
        text = text.replace("\n[[wall]]", f"\n[laser]\n{body}\n\n[[wall]]", 1)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def lines_have_steps(lines: list[str]) -> bool:
    return any(ln.strip() == "[[step]]" for ln in lines)


def measure(label: str, log: Path, work: Path, repeats: int) -> dict[str, dict[str, float]]:
    work.mkdir(parents=True, exist_ok=True)
    res: dict[str, list[dict[str, float]]] = {name: [] for name, _ in STAGES}
    failed: dict[str, str] = {}
    for _ in range(repeats):
        for name, code in STAGES:
            if name in failed:
                continue
            r = _run_stage(code, log, work)
            if isinstance(r, str):
                failed[name] = r
            else:
                res[name].append(r)
    out: dict[str, dict[str, float]] = {}
    print(f"\n{label}: {log.stat().st_size / 1e6:.1f} MB log")
    total_wall = total_cpu = 0.0
    for name, runs in res.items():
        if name in failed:
            print(f"  {name:12s} failed: {failed[name]}")
            continue
        n = runs[0]["n"]
        wall = statistics.median(r["wall"] for r in runs)
        cpu = statistics.median(r["cpu"] for r in runs)
        rss = statistics.median(r["rss_mb"] for r in runs)
        total_wall += wall
        total_cpu += cpu
        out[name] = {"scans": n, "wall_s": wall, "cpu_s": cpu, "rss_mb": rss}
        print(f"  {name:12s} {n:7d} scans  {n / wall:9,.0f} scans/s wall  {n / cpu:9,.0f} scans/s cpu  "
              f"peak RSS {rss:6.0f} MB   (median of {len(runs)}: "
              + ", ".join(f"{r['n'] / r['wall']:,.0f}" for r in runs) + ")")
    n = out[STAGES[0][0]]["scans"]
    print(f"  {' + '.join(out):12s} {n:7d} scans  {n / total_wall:9,.0f} scans/s wall  "
          f"{n / total_cpu:9,.0f} scans/s cpu")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=20.0, help="length of the 181-beam log")
    ap.add_argument("--short-minutes", type=float, default=4.0, help="length of the short 181-beam log")
    ap.add_argument("--wide-seconds", type=float, default=120.0, help="length of the 1081-beam log")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    from simulator.scenario import simulate

    with tempfile.TemporaryDirectory() as d:
        dd = Path(d)
        logs = []
        for label, name, dur, laser in [
            (f"181 beams, 12 Hz, {a.short_minutes:g} min", "short", 60 * a.short_minutes, None),
            (f"181 beams, 12 Hz, {a.minutes:g} min", "long", 60 * a.minutes, None),
            (f"1081 beams over 270°, 40 Hz, 30 m, {a.wide_seconds:g} s", "wide", a.wide_seconds,
             {"n_beams": 1081, "angle_min": -2.356, "angle_increment": 0.004363, "rate_hz": 40, "range_max": 30}),
        ]:
            sc = scenario_file(dd, name, dur, laser)
            log = dd / f"{name}.mcap"
            simulate(str(sc), 1, log, duration=dur)
            logs.append((label, log))
        results = {label: measure(label, log, dd / f"work-{i}", a.repeats) for i, (label, log) in enumerate(logs)}
    print("\n" + json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
