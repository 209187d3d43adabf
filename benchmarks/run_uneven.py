"""`opal run` over logs of uneven size with a process pool: idle processes lent to the logs still running,
against none lent.

    .venv/bin/python benchmarks/run_uneven.py [LOG ...] [--workers 2] [--repeats 3]

With several logs and ``--workers N``, each log's chain runs in one pool process; when one log costs
most of the run (the Freiburg ROS 2 log's shape models), the processes that finished their logs sit
idle while it runs alone, unless they are lent to its models and percepts stages
(:func:`stages.workers.log_pool`, ``run_pipeline(lend_idle=...)``). This runs the whole stage graph
(:func:`stages.pipeline.run_pipeline`) on the logs, by default three real ones of ../shared/data/real
(freiburg-079 ROS 2, intel-corrected CARMEN, positive_1_sequence ROS 1), into a fresh folder each
time, ``--repeats`` times each way, alternated (lent, not lent, lent, ...) so that a change in the
machine's load hits both alike. Prints each run's seconds, the medians and their ratio, and checks
that both ways give identical artifacts (:func:`stages.pipeline.folder_digests`). Prints only.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
REAL = ROOT.parent / "shared" / "data" / "real"
DEFAULT_LOGS = [REAL / "ros2" / "freiburg-079", REAL / "carmen" / "intel-corrected.log.gz",
                REAL / "leg_tracker" / "positive_1_sequence.bag"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="*", type=Path, default=DEFAULT_LOGS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    missing = [str(p) for p in a.logs if not p.exists()]
    if missing:
        raise SystemExit(f"run_uneven: no such log(s): {', '.join(missing)}")
    import warnings

    from stages.pipeline import folder_digests, run_pipeline

    times: dict[bool, list[float]] = {True: [], False: []}
    digests: dict[bool, dict] = {}
    with tempfile.TemporaryDirectory(prefix="opal-uneven-") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in range(a.repeats):
            for lend in (True, False):
                out = Path(tmp) / f"{'lent' if lend else 'alone'}{r}"
                t0 = time.perf_counter()
                rep = run_pipeline(a.logs, out, workers=a.workers, lend_idle=lend)
                dt = time.perf_counter() - t0
                if rep.failed:
                    raise SystemExit(f"run_uneven: {rep.failed[0].log}: {rep.failed[0].error}")
                times[lend].append(dt)
                d = folder_digests(out)
                if digests.setdefault(lend, d) != d:
                    raise SystemExit("run_uneven: two runs of the same way gave different artifacts")
                print(f"run {r + 1}, idle processes {'lent' if lend else 'not lent'}: {dt:.1f} s", flush=True)
    same = digests[True] == digests[False]
    lent, alone = statistics.median(times[True]), statistics.median(times[False])
    print(f"{len(a.logs)} logs, --workers {a.workers}, medians of {a.repeats}: not lent {alone:.1f} s, "
          f"lent {lent:.1f} s, ratio {lent / alone:.2f}; artifacts {'identical' if same else 'DIFFERENT'} "
          f"({len(digests[True])})")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
