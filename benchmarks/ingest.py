"""Scans per second of `opal ingest` on a simulated MCAP log (target >= 20,000 scans/s).

    .venv/bin/python benchmarks/ingest.py [--duration S] [--repeats 5]

Simulates one log (discovery, seed 1), then ingests it several times and prints each run's rate
and the median. With --log PATH it ingests that log instead.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from simulator.scenario import simulate
from stages.ingest import ingest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds of the log (default: the whole discovery programme, about 257 s and "
                         "3,079 scans; a longer one ends there too)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--log", type=Path, default=None, help="ingest this log instead of simulating one")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        log = a.log
        if log is None:
            log = Path(d) / "discovery.mcap"
            simulate("discovery", 1, log, duration=a.duration)
        size_mb = log.stat().st_size / 1e6
        rates, cpu_rates = [], []
        for k in range(a.repeats):
            out = Path(d) / f"scans{k}.parquet"
            t0, c0 = time.perf_counter(), time.process_time()
            rep = ingest(log, out)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            rates.append(rep.scans / wall)
            cpu_rates.append(rep.scans / cpu)
            print(f"run {k + 1}: {rep.scans} scans ({size_mb:.1f} MB) in {wall:.3f} s = {rates[-1]:,.0f} scans/s "
                  f"({cpu_rates[-1]:,.0f} per CPU-second)")
    # on a shared machine wall time includes other processes' turns; CPU time does not
    print(f"ingest: median {statistics.median(rates):,.0f} scans/s wall, "
          f"{statistics.median(cpu_rates):,.0f} per CPU-second over {a.repeats} runs (target >= 20,000)")


if __name__ == "__main__":
    main()
