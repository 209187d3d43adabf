"""What `opal ingest --refine-poses map` costs and gains, against the plain ingest, on one log.

    .venv/bin/python benchmarks/localise.py [--repeats 5] [--log PATH]

Simulates discovery_pairs seed 1 (437 s, 5,246 scans; the classes section's first pairs log) unless
``--log`` names a log. Then, in every repeat, ingests it once plain and once refined (in that
order, in this process, after one untimed ingest of each so that imports and caches are paid
before), and prints each run's seconds and scans per second, the medians, and the ratio of the
medians. For a simulated log it also prints the laser-pose error against the true pose, rms, before
and after the refinement (from the table's ``report.refined``). No target: the refinement is off
by default (the ingest target, >= 20,000 scans/s, is the plain ingest's, ``benchmarks/ingest.py``).
Peak memory: ``/usr/bin/time -f %M .venv/bin/opal ingest LOG --out T --refine-poses map``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from simulator.scenario import simulate
from stages.ingest import IngestParams, ingest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--log", type=Path, default=None, help="ingest this log instead of simulating one")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        log = a.log
        if log is None:
            log = Path(d) / "discovery_pairs.mcap"
            simulate("discovery_pairs", 1, log)
        kinds = {"plain": IngestParams(), "refined": IngestParams(refine_poses="map")}
        for name, p in kinds.items():       # untimed: imports, caches
            ingest(log, Path(d) / f"warm_{name}.parquet", p)
        secs: dict[str, list[float]] = {k: [] for k in kinds}
        refined: dict = {}
        scans = 0
        for k in range(a.repeats):
            for name, p in kinds.items():
                out = Path(d) / f"{name}{k}.parquet"
                t0 = time.perf_counter()
                rep = ingest(log, out, p)
                secs[name].append(time.perf_counter() - t0)
                scans = rep.scans
                refined = rep.refined or refined
                print(f"run {k + 1} {name}: {rep.scans} scans in {secs[name][-1]:.3f} s = "
                      f"{rep.scans / secs[name][-1]:,.0f} scans/s")
    med = {k: statistics.median(v) for k, v in secs.items()}
    print(f"localise: medians over {a.repeats} runs: plain {med['plain']:.3f} s ({scans / med['plain']:,.0f} scans/s), "
          f"refined {med['refined']:.3f} s ({scans / med['refined']:,.0f} scans/s), "
          f"refined / plain {med['refined'] / med['plain']:.1f}")
    if "true_error_rms_m" in refined:
        print(f"localise: laser-pose error rms {100 * refined['true_error_rms_source_m']:.2f} cm as logged, "
              f"{100 * refined['true_error_rms_m']:.2f} cm refined; median shift "
              f"{100 * refined['shift_median_m']:.1f} cm, {refined['kept']} of {refined['scans']} scans kept")


if __name__ == "__main__":
    main()
