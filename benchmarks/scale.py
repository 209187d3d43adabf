"""`opal run` over many logs: 1 vs N local workers, and a Dask LocalCluster of N workers.

    .venv/bin/python benchmarks/scale.py [--logs 8] [--workers 2] [--duration 257] [--repeats 3]

Simulates ``--logs`` discovery logs (seeds 1..N, the whole scenario by default), then runs the
whole stage graph (:mod:`stages.pipeline`: ingest → individuate → track → shapes → models and the
class set over all logs) into a fresh folder each time:

* ``serial``: one worker, in this process;
* ``pool``: a local process pool of ``--workers``;
* ``dask``: a ``distributed.LocalCluster`` of ``--workers`` single-threaded worker processes
  (started before the clock; a real cluster is started once and reused too), as Dask starts them;
* ``dask_untrimmed``: the same, its nanny not setting ``MALLOC_TRIM_THRESHOLD_`` in the workers'
  environment (``distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null``). Dask's default,
  65536, fixes glibc's malloc thresholds, so every large numpy temporary is page-faulted in afresh;
  opal's stages lift them while they run (:mod:`stages.heap`), and this configuration is the control
  that shows what remains of the setting's cost (before they did, classify took 2.4 times as long
  there, and the Dask run 1.39-1.49 times the pool's).

Each configuration runs ``--repeats`` times, interleaved (serial, pool, dask, dask_untrimmed, serial, ...) so a
change in the machine's load hits them all alike; the medians are printed with the speed-up
serial / pool and the ratios dask / pool, and the CPU seconds of the serial and pool runs (this
process and the pool's; a Dask worker's are not this process's to count). The artifacts of the
four are checked to be identical (:func:`stages.pipeline.folder_digests`). A final re-run on
the finished folder measures the no-work time of a cached run (and one with ``--workers``, which
starts no pool when no log has work). Targets (issue 9): speed-up
≥ 1.7× on 2 workers, Dask within 15 % of the pool, a cached re-run under 2 s.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.heap import fixed_thresholds, lifts_here  # noqa: E402  (after the path insert)

#: the Dask setting that keeps the nanny from setting MALLOC_TRIM_THRESHOLD_ for its workers
UNTRIMMED = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"


def _simulate(folder: Path, n: int, duration: float | None) -> None:
    from simulator.scenario import simulate

    for seed in range(1, n + 1):
        p = folder / f"discovery_{seed}.mcap"
        if not p.exists():
            simulate("discovery", seed, p, duration=duration)


def _children_cpu() -> float:
    r = os.times()
    return r.user + r.system + r.children_user + r.children_system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=None, help="seconds per log (default: the whole scenario)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, default=None, help="keep the logs here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = ap.parse_args()

    import dask
    from distributed import Client, LocalCluster

    from stages.pipeline import folder_digests, load_run_params, run_pipeline

    tmp = Path(tempfile.mkdtemp(prefix="opal-scale-"))
    logs = a.keep or tmp / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    _simulate(logs, a.logs, a.duration)
    params = load_run_params()
    times: dict[str, list[float]] = {"serial": [], "pool": [], "dask": [], "dask_untrimmed": []}
    cpu: dict[str, list[float]] = {k: [] for k in times}
    digests: dict[str, dict[str, str]] = {}
    differing: list[str] = []          # runs whose artifacts differ from the first serial run's

    def cluster() -> LocalCluster:
        return LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True, dashboard_address=":0")

    # A nanny writes its pre-spawn variables into this process's environment before it spawns a worker,
    # and a later nanny's children, and the pool's, inherit them: so the untrimmed cluster starts first,
    # and this process's environment is put back once both are up (the pool runs as `opal run` would).
    before = dict(os.environ)
    with dask.config.set({UNTRIMMED: None}):
        untrimmed = cluster()
    dflt = cluster()
    os.environ.clear()
    os.environ.update(before)
    with untrimmed, dflt:
        for name, cl in (("dask", dflt), ("dask_untrimmed", untrimmed)):
            with Client(cl) as c:
                seen = sorted({str(v) for v in c.run(fixed_thresholds).values()})
                lifted = sorted({str(v) for v in c.run(lifts_here).values()})
            print(f"  {name}: the workers' fixed malloc thresholds: {', '.join(seen)}; opal's stages lift them: "
                  f"{', '.join(lifted)}", flush=True)
        for rep in range(a.repeats):
            for how in times:
                out = tmp / f"{how}-{rep}"
                kw = {"serial": {}, "pool": {"workers": a.workers}, "dask": {"scheduler": dflt.scheduler_address},
                      "dask_untrimmed": {"scheduler": untrimmed.scheduler_address}}[how]
                c0 = _children_cpu()
                t0 = time.perf_counter()
                res = run_pipeline([logs], out, params, **kw)
                times[how].append(time.perf_counter() - t0)
                cpu[how].append(_children_cpu() - c0)
                if res.failed:
                    raise SystemExit(f"{how}: {[r.error for r in res.failed]}")
                got = folder_digests(out)
                digests.setdefault(how, got)
                if got != digests.setdefault("serial", got):   # every repeat of every configuration
                    differing.append(f"{how} run {rep + 1}")
                print(f"  {how:<14} run {rep + 1}: {times[how][-1]:6.1f} s", flush=True)
                if rep < a.repeats - 1:
                    shutil.rmtree(out)
    # a cached re-run, through the command line as a user runs it, without and with --workers
    last = tmp / f"serial-{a.repeats - 1}"
    rerun, reran = {}, {}
    for extra in ((), ("--workers", str(a.workers))):
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "opal_cli.main", "run", str(logs), "--out", str(last), *extra],
                              check=True, capture_output=True, text=True, cwd=ROOT)
        rerun[bool(extra)] = time.perf_counter() - t0
        # its last line: "OUT: N of N logs done, K stages run, in S s"; a cached re-run runs none
        found = re.search(r"(\d+) stages? run", done.stdout)
        reran[bool(extra)] = int(found.group(1)) if found else -1
    cached = rerun[False]
    med = {k: statistics.median(v) for k, v in times.items()}
    same = not differing and all(digests[k] == digests["serial"] for k in times)
    fig = {"logs": a.logs, "workers": a.workers, "repeats": a.repeats, "cpus": os.cpu_count(),
           "serial_s": med["serial"], "pool_s": med["pool"], "dask_s": med["dask"],
           "dask_untrimmed_s": med["dask_untrimmed"], "speedup_pool": med["serial"] / med["pool"],
           "dask_over_pool": med["dask"] / med["pool"], "dask_untrimmed_over_pool": med["dask_untrimmed"] / med["pool"],
           "identical_artifacts": same, "artifacts": len(digests["serial"]), "cached_rerun_s": cached,
           "cached_rerun_workers_s": rerun[True], "cached_rerun_stages_run": reran[False],
           "cached_rerun_workers_stages_run": reran[True],
           "speedup_pool_per_repeat": [s_ / p_ for s_, p_ in zip(times["serial"], times["pool"])],
           "dask_over_pool_per_repeat": [d_ / p_ for d_, p_ in zip(times["dask"], times["pool"])],
           "serial_cpu_s": statistics.median(cpu["serial"]), "pool_cpu_s": statistics.median(cpu["pool"])}
    print(f"{a.logs} discovery logs, {a.workers} workers, medians of {a.repeats} (interleaved):")
    print(f"  serial (1 worker)        {med['serial']:7.1f} s   CPU {fig['serial_cpu_s']:.1f} s")
    print(f"  process pool ({a.workers})         {med['pool']:7.1f} s   speed-up {fig['speedup_pool']:.2f}x "
          f"(target >= 1.7x); CPU {fig['pool_cpu_s']:.1f} s, {fig['pool_cpu_s'] / med['pool']:.2f} cores busy")
    print(f"  Dask LocalCluster ({a.workers})    {med['dask']:7.1f} s   {fig['dask_over_pool']:.2f} of the pool "
          "(target <= 1.15; as Dask starts it)")
    print(f"  the same, untrimmed      {med['dask_untrimmed']:7.1f} s   {fig['dask_untrimmed_over_pool']:.2f} of the "
          "pool (no MALLOC_TRIM_THRESHOLD_: the control)")
    print("  per repeat: speed-up " + ", ".join(f"{v:.2f}" for v in fig["speedup_pool_per_repeat"])
          + "; Dask / pool " + ", ".join(f"{v:.2f}" for v in fig["dask_over_pool_per_repeat"]))
    print(f"  artifacts identical across the four, every repeat: {same} ({fig['artifacts']} artifacts"
          + (f"; differing: {', '.join(differing)}" if differing else "") + ")")
    print(f"  cached re-run through `opal run`: {cached:.2f} s ({reran[False]} stages run), with --workers "
          f"{a.workers}: {rerun[True]:.2f} s ({reran[True]} stages run) (target < 2 s, none run)")
    if a.json:
        a.json.write_text(json.dumps(fig, indent=1) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
