"""Shape models and classifications per second (thesis §4.2.3–§4.2.4) on the discovery logs.

    .venv/bin/python benchmarks/shapes.py [--seeds 1 2] [--repeats 5] [--logs DIR]

For each discovery seed the log is simulated (or taken from ``--logs DIR/discovery_seed<N>.mcap``)
and run through ingest → individuate → track once, untimed. Then, ``--repeats`` times, each in a
fresh process (imports done before the clock starts):

* ``learn-shapes`` (:func:`stages.perceive_shapes.learn_shapes`: read the snapshots, tracks and
  scans, build every tracker's models, standard images, write the two artifacts): shape models
  per second, and tracked snapshots observed per second;
* ``classify`` (:func:`stages.classify.classify`: read the models, classify every tracker online,
  write the classes and assignments): classified trackers (assignments) per second, and model
  images compared per second (one d_C or aligned d' per model and prototype).

Medians are printed, by wall clock and by CPU time (one core), with the runs behind them.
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

#: (name, the code a child process runs with ``work`` defined; it sets ``counts``)
STAGES: list[tuple[str, str]] = [
    ("learn-shapes", "from stages.perceive_shapes import learn_shapes\n"
                     "r = learn_shapes(work, force=True)\n"
                     "counts = {'models': len(r.models), 'snapshots': _n_tracked(work)}"),
    ("classify", "from stages.classify import classify\n"
                 "r = classify(work, force=True)\n"
                 "counts = {'assignments': len(r.assignments), "
                 "'comparisons': sum(len(a.distances) for a in r.assignments)}"),
]

_CHILD = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
work = Path({work!r})
import numpy, pandas, pyarrow, pyarrow.parquet as pq, scipy.spatial, scipy.optimize
pyarrow.array(numpy.arange(3))
def _n_tracked(w):
    return pq.ParquetFile(w / "tracks.parquet").metadata.num_rows
{imports}
t0, c0 = time.perf_counter(), time.process_time()
{body}
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({{"counts": counts, "wall": wall, "cpu": cpu}}))
"""


def _run(code: str, work: Path) -> dict:
    imports = "\n".join(ln for ln in code.splitlines() if ln.startswith(("from ", "import ")))
    body = "\n".join(ln for ln in code.splitlines() if not ln.startswith(("from ", "import ")))
    src = _CHILD.format(root=str(ROOT), work=str(work), imports=imports, body=body)
    out = subprocess.run([sys.executable, "-c", src], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise SystemExit(f"{code.splitlines()[0]}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def prepare(seed: int, logs: Path | None, tmp: Path) -> Path:
    sys.path.insert(0, str(ROOT))
    from simulator.scenario import simulate
    from stages.evaluate import prepare_discovery

    log = logs / f"discovery_seed{seed}.mcap" if logs is not None else tmp / f"discovery_seed{seed}.mcap"
    if not log.exists():
        simulate("discovery", seed, log)
    work = tmp / f"seed{seed}"
    prepare_discovery(log, work)
    return work


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--logs", type=Path, default=None, help="a folder holding discovery_seed<N>.mcap")
    a = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as d:
        for seed in a.seeds:
            work = prepare(seed, a.logs, Path(d))
            print(f"\ndiscovery seed {seed}:")
            for name, code in STAGES:
                runs = [_run(code, work) for _ in range(a.repeats)]
                c = runs[0]["counts"]
                wall = statistics.median(r["wall"] for r in runs)
                cpu = statistics.median(r["cpu"] for r in runs)
                figs = {k: (v / wall, v / cpu) for k, v in c.items()}
                print(f"  {name:12s} " + "; ".join(f"{v:6d} {k}: {figs[k][0]:8.1f}/s wall {figs[k][1]:8.1f}/s cpu"
                                                   for k, v in c.items())
                      + f"  (median of {len(runs)}: " + ", ".join(f"{r['wall']:.2f}" for r in runs) + " s)")
                results[f"seed{seed}.{name}"] = {"counts": c, "wall_s": wall, "cpu_s": cpu,
                                                 **{f"{k}_per_s_wall": f[0] for k, f in figs.items()},
                                                 **{f"{k}_per_s_cpu": f[1] for k, f in figs.items()}}
    print("\n" + json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
