"""Peak memory of `opal run` on one long log: a one-hour, 12 Hz discovery log by default.

    .venv/bin/python benchmarks/run_memory.py [--minutes 60] [--keep DIR]

The log is the discovery scenario (181 beams, 12 Hz) with a final wait that keeps the robot in the
room up to ``--minutes`` (:func:`discover.scenario_file`). `opal run LOG --out DIR --force` then
runs in a child process (every stage of the graph, serially: ingest → individuate → track →
shapes → models → the class set); its peak RSS is read from ``resource.getrusage`` of the
children, the per-stage times from the stages' manifests. The peak of the discovery stages alone
(ingest → individuate → track) is measured the same way with ``opal ingest/individuate/track``.
Target (issue 9): under 1 GB for a one-hour log through discovery.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _child(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS MB) of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    # ru_maxrss of the children is the largest of any child so far: run the small one first
    return wall, max(after, before) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--keep", type=Path, default=None, help="folder for the log and artifacts (default: temporary)")
    a = ap.parse_args()
    if a.keep is None:
        with tempfile.TemporaryDirectory(prefix="opal-mem-") as tmp:
            measure(Path(tmp), a.minutes)
    else:
        a.keep.mkdir(parents=True, exist_ok=True)
        measure(a.keep, a.minutes)


def measure(work: Path, minutes: float) -> None:
    """Simulate (unless there already) and run the log in ``work``; print the figures."""
    from discover import scenario_file

    from simulator.scenario import simulate

    log = work / f"discovery_{minutes:g}min.mcap"
    if not log.exists():
        sc = scenario_file(work, f"discovery_{minutes:g}min", minutes * 60)
        simulate(str(sc), 1, log, duration=minutes * 60)
    opal = [sys.executable, "-m", "opal_cli.main"]
    disc = work / "discovery"
    w1, _ = _child(opal + ["ingest", str(log), "--out", str(disc / "scans.parquet"), "--force"])
    w2, _ = _child(opal + ["individuate", str(disc / "scans.parquet"), "--out", str(disc), "--force"])
    w3, rss_disc = _child(opal + ["track", str(disc), "--force"])
    w4, rss_run = _child(opal + ["run", str(log), "--out", str(work / "run"), "--force"])
    from stages.artifacts import read_metadata

    n = int(read_metadata(disc / "snapshots.parquet").get("n_scans", 0))
    folder = work / "run" / log.name.removesuffix(".mcap")
    stages = {}
    # the log's stages, then the fleet's (the class set), whose manifests are in the run folder's own .opal/
    for m in [*sorted((folder / ".opal").glob("*.json")), *sorted((work / "run" / ".opal").glob("*.json"))]:
        d = json.loads(m.read_text())
        if "seconds" in d:
            stages[m.stem] = d["seconds"]
    size = log.stat().st_size / 2**20
    print(f"{log.name}: {n} scans ({n / (minutes * 60):.1f} Hz, {minutes:g} min), log {size:.0f} MB")
    print(f"  discovery (ingest {w1:.1f} s, individuate {w2:.1f} s, track {w3:.1f} s): peak RSS {rss_disc:.0f} MB "
          "(target < 1024 MB)")
    print(f"  opal run, every stage ({w4:.1f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items())
          + f"): peak RSS {rss_run:.0f} MB")


if __name__ == "__main__":
    main()
