"""`opal build-models` in one process and in N (``--workers``), runs alternated, on a discovery folder.

    .venv/bin/python benchmarks/build_models.py [--log LOG] [--workers 2] [--repeats 2]

``--log`` (default: the ROS 2 Freiburg log under ../shared/data/real/ros2/) is run through ingest →
individuate → track once into a temporary folder, untimed. Then, ``--repeats`` times, the models are
built in one process and in ``--workers`` processes, alternately, each run timed by the wall clock
(reading the tables and writing models.parquet included, as the command does). Prints each run, the
medians and their ratio, and whether every run's table equals the first's (every column but
``align_seconds``).
Prints only.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
FREIBURG = ROOT.parent / "shared" / "data" / "real" / "ros2" / "freiburg-079"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, default=FREIBURG)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    if a.workers < 2:
        raise SystemExit("--workers must be at least 2: the benchmark compares one process with that many")

    from stages.pipeline import prepare_discovery
    from stages.structural import StructuralWarning, build_models

    with tempfile.TemporaryDirectory() as d:
        folder, _ = prepare_discovery(a.log, Path(d) / "work", force=True)
        times: dict[int, list[float]] = {1: [], a.workers: []}
        first = None          # the first run's table: every later run of either kind is compared with it
        differing: list[str] = []
        for k in range(a.repeats):
            for w in (1, a.workers):
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", StructuralWarning)
                    rep = build_models(folder, force=True, workers=w)
                times[w].append(time.perf_counter() - t0)
                table = pq.read_table(folder / "models.parquet").drop_columns(["align_seconds"])
                first = table if first is None else first
                if not table.equals(first):
                    differing.append(f"run {k + 1} in {w}")
                print(f"run {k + 1}, {w} process{'es' if w > 1 else ''}: {times[w][-1]:.1f} s "
                      f"({len(rep.models)} models of {rep.groups} groups)")
        n_scans = pq.read_metadata(folder / "scans.parquet").num_rows
        m1, mw = statistics.median(times[1]), statistics.median(times[a.workers])
        print(f"build-models on {a.log.name} ({n_scans} scans): median {m1:.1f} s in one process, {mw:.1f} s in "
              f"{a.workers} (ratio {mw / m1:.2f}, {a.repeats} runs each, alternated); tables of every run "
              + ("equal" if not differing else f"DIFFERENT ({', '.join(differing)})"))


if __name__ == "__main__":
    main()
