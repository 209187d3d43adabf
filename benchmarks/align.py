"""Scan alignment: the thesis's Nelder–Mead against our Levenberg–Marquardt, and ICP as the peer.

    .venv/bin/python benchmarks/align.py [--scans 24] [--objects recycle-bin,dell-box] [--repeats 3]
                                         [--nm-maxfev-per-dim 200] [--skip-nm] [--seed 1]

For every catalogue object: the object at the origin, ``--scans`` laser poses on a circle around it
facing it (radius max(1.2 m, object radius + 0.8 m)), simulated scans (σ 5 mm, 1 cm quantum),
localisation poses = truth + N(0, 4 cm) per axis + N(0, 0.5°) in heading (§5.5.1: "accurate
orientations, but ... visible errors in translation"). Each solver starts from those poses:

  lm        ours, the default: LM on BV with the analytic Jacobian, positions first, then full poses
  lm+prior  the same with a weak pull to the localisation poses (lm_prior_weight 1e-3; not pure BV)
  lm+head   the same with the pull on the headings only (heading_prior 0.01 m, the structural models'
            default: StructuralParams.align; not pure BV)
  nm        the thesis's scipy Nelder–Mead over every pose (adaptive, maxfev = N·dims)
  icp       point-to-point ICP, each scan against the accumulated model, 2 refinement sweeps
  icp-xy    the same fitting translations only (headings trusted)

Printed per object and solver: BV after (m², eq. 5.4), the largest exterior error after (m), the
position error of the laser poses against the truth after removing the common rigid offset (median
and max, m), the median heading error (rad), and the wall time (s; median of ``--repeats`` runs for
the cheap solvers, one run for Nelder–Mead). Then per-solver totals and the Nelder–Mead / LM speed
ratio. BV and exterior error of the starting poses and of the true poses are given for reference.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import dataclass

import numpy as np

from simulator.catalogue import load_catalogue
from simulator.laser import LaserParams
from simulator.views import ring_views
from stages.align import AlignParams, Scan, ShapeModel, align, boundary_violation, max_exterior_error, pose_errors
from stages.icp import IcpParams, icp_align


@dataclass
class Row:
    bv: float
    max_ext: float
    pos_med: float
    pos_max: float
    head_med: float
    seconds: float


def build(name: str, n: int, rng: np.random.Generator) -> tuple[ShapeModel, ShapeModel]:
    """(truth, noisy) models of catalogue object ``name`` seen from ``n`` poses on a circle."""
    heading = float(rng.uniform(-math.pi, math.pi))
    radius = max(1.2, load_catalogue()[name].radius + 0.8)
    T, ranges, labels = ring_views(name, n, radius, heading, rng)
    scans = tuple(Scan.from_labels(r, lab, 1, LaserParams().angles) for r, lab in zip(ranges, labels))
    noisy = T + np.c_[rng.normal(0, 0.04, (n, 2)), rng.normal(0, math.radians(0.5), n)]
    return ShapeModel(scans, T), ShapeModel(scans, noisy)


def measure(model: ShapeModel, truth: ShapeModel, seconds: float) -> Row:
    pe, he = pose_errors(model.poses, truth.poses)
    return Row(boundary_violation(model), max_exterior_error(model), float(np.median(pe)), float(np.max(pe)),
               float(np.median(he)), seconds)


def timed(fn, repeats: int) -> tuple[ShapeModel, float]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    assert out is not None
    return out, statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=24, help="scans per model")
    ap.add_argument("--objects", default="", help="comma-separated catalogue names (default: all ten)")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats of the cheap solvers")
    ap.add_argument("--nm-maxfev-per-dim", type=int, default=200, help="Nelder–Mead budget (scipy's default)")
    ap.add_argument("--skip-nm", action="store_true", help="leave Nelder–Mead out")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    names = [s for s in a.objects.split(",") if s] or list(load_catalogue())
    rng = np.random.default_rng(a.seed)
    solvers = {
        "lm": (lambda M: align(M).model, a.repeats),
        "lm+prior": (lambda M: align(M, AlignParams(lm_prior_weight=1e-3)).model, a.repeats),
        "lm+head": (lambda M: align(M, AlignParams(heading_prior=0.01)).model, a.repeats),
        "nm": (lambda M: align(M, AlignParams(solver="nelder-mead",
                                              nm_maxfev_per_dim=a.nm_maxfev_per_dim)).model, 1),
        "icp": (lambda M: icp_align(M).model, a.repeats),
        "icp-xy": (lambda M: icp_align(M, IcpParams(rotation=False)).model, a.repeats),
    }
    if a.skip_nm:
        del solvers["nm"]
    results: dict[str, list[Row]] = {k: [] for k in solvers}
    cols = f"{'':10s} {'BV m²':>9s} {'max ext m':>9s} {'pos med m':>9s} {'pos max m':>9s} {'head rad':>8s}"
    head = f"{cols} {'time s':>8s}"
    for name in names:
        truth, noisy = build(name, a.scans, rng)
        start, ref = measure(noisy, truth, 0.0), measure(truth, truth, 0.0)
        print(f"\n{name}: {a.scans} scans")
        print(head)
        print(f"{'truth':10s} {ref.bv:9.2e} {ref.max_ext:9.4f}")
        print(f"{'start':10s} {start.bv:9.2e} {start.max_ext:9.4f} {start.pos_med:9.4f} {start.pos_max:9.4f} "
              f"{start.head_med:8.4f}")
        for key, (fn, reps) in solvers.items():
            model, secs = timed(lambda fn=fn, noisy=noisy: fn(noisy), reps)
            row = measure(model, truth, secs)
            results[key].append(row)
            print(f"{key:10s} {row.bv:9.2e} {row.max_ext:9.4f} {row.pos_med:9.4f} {row.pos_max:9.4f} "
                  f"{row.head_med:8.4f} {row.seconds:8.3f}", flush=True)

    print(f"\nall {len(names)} objects ({a.scans} scans each): medians over objects, worst max exterior, "
          f"total time")
    print(f"{cols} {'total s':>8s}")
    for key, rows in results.items():
        print(f"{key:10s} {statistics.median(r.bv for r in rows):9.2e} {max(r.max_ext for r in rows):9.4f} "
              f"{statistics.median(r.pos_med for r in rows):9.4f} {statistics.median(r.pos_max for r in rows):9.4f} "
              f"{statistics.median(r.head_med for r in rows):8.4f} {sum(r.seconds for r in rows):8.2f}")
    if "nm" in results:
        lm, nm = results["lm"], results["nm"]
        ratios = [n.seconds / m.seconds for n, m in zip(nm, lm)]
        # 1e-12 m²: both at zero up to rounding (LM stops once BV < 1e-18) counts as a tie
        wins = sum(m.bv <= n.bv + 1e-12 for n, m in zip(nm, lm))
        print(f"\nspeed Nelder–Mead / LM: total {sum(r.seconds for r in nm) / sum(r.seconds for r in lm):.0f}x, "
              f"median per object {statistics.median(ratios):.0f}x (min {min(ratios):.0f}x); "
              f"LM's BV <= Nelder–Mead's (+1e-12 m²) on {wins}/{len(lm)} objects")


if __name__ == "__main__":
    main()
