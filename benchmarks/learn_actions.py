"""Time of `learn_actions` on ten minutes of synthetic motor babbling (target: under 5 s).

    .venv/bin/python benchmarks/learn_actions.py [--duration 600] [--repeats 5] [--show] [--log BABBLING.mcap]
        [--workers N]

Makes a babbling-like percept sequence at 1 Hz (600 steps, the thesis's §6.5 log) and at 12 Hz
(7200 steps, the laser's rate) with all filters of Fig. 6.1 plus the distractors robot_theta and
object_theta, then learns every action (inc/dec of each scalar filter, dir of each vector filter)
several times and prints each run's time and the median. ``--show`` prints the actions learned for
the object's filters with their §6.7.2 adequacy where Fig. 6.2 has the action.

The world is kinematic, not the simulator: a round robot (laser at its centre, bumper surface 0.22 m
from it) babbles commands from {−0.2, 0, 0.2} m/s × {−0.4, 0, 0.4} rad/s, each held 2 s, near a
round bin of radius 0.18 m; pushing with the bumper moves the bin along the robot's heading when the
bin is nearly ahead, otherwise the bin slides off sideways. Each 1-minute trial is a segment.

``--log`` also times what `opal learn-actions LOG` does from a simulated babbling log, stage by stage:
discovery (ingest → individuate → track, forced), percepts (the filters of Fig. 6.1, the object localised
in every scan) and learning, with the medians over the repeats. The target is on learning; the rest is
reported beside it. ``--workers N`` (N > 1) also times the percepts with the trials localised in N
processes, as ``opal learn-actions LOG --workers N`` does, alternating with one process, and checks
that the two tables are equal.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from stages.learn_actions import (THESIS_ADEQUACY, ActionLearningParams, PerceptSequence, Verdict,
                                  check_adequacy, kept, learn_actions, render_actions)

ROBOT_BUMPER = 0.22   # m, laser to bumper surface
BIN_RADIUS = 0.18     # m
PUSH_CONE = np.radians(20.0)  # rad, off-centre pushes beyond this slide the bin off the bumper
SHOWN = ("angle", "distance", "location", "heading")  # the object's filters, as in Fig. 6.2


def babbling_percepts(seed: int, duration_s: float = 600.0, rate_hz: float = 1.0, hold_s: float = 2.0,
                      trial_s: float = 60.0) -> PerceptSequence:
    """A babbling-like percept sequence (see the module docstring); same seed, same sequence."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    T = int(round(duration_s * rate_hz))
    n_sub = 10  # integration substeps per observation
    vs, ws = np.array([-0.2, 0.0, 0.2]), np.array([-0.4, 0.0, 0.4])
    out = {k: np.full(T, np.nan) for k in ("distance", "angle", "robot_theta", "object_theta", "v", "omega")}
    vec = {k: np.full((T, 2), np.nan) for k in ("location", "robot_location", "robot_heading", "heading")}
    segment = np.zeros(T, dtype=np.int64)
    steps_per_trial = int(round(trial_s * rate_hz))
    steps_per_hold = max(1, int(round(hold_s * rate_hz)))
    for t in range(T):
        if t % steps_per_trial == 0:
            rx, ry, rth = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)
            b = rth + rng.uniform(-0.35, 0.35)
            r0 = rng.uniform(0.25, 1.2)
            ox, oy, oth = rx + r0 * np.cos(b), ry + r0 * np.sin(b), rng.uniform(-np.pi, np.pi)
        if t % steps_per_hold == 0:
            v, w = rng.choice(vs), rng.choice(ws)
        segment[t] = t // steps_per_trial
        # percepts at t (before the command of step t acts)
        dx, dy = ox - rx, oy - ry
        rng_c = np.hypot(dx, dy)
        bearing = np.arctan2(np.sin(np.arctan2(dy, dx) - rth), np.cos(np.arctan2(dy, dx) - rth))
        visible = abs(bearing) < np.radians(88) and rng_c < 8.0
        if visible:
            out["distance"][t] = np.round(rng_c - BIN_RADIUS + rng.normal(0, 0.005), 2)
            out["angle"][t] = 90.0 + np.degrees(bearing) + rng.normal(0, 1.0)
            vec["location"][t] = (ox + rng.normal(0, 0.01), oy + rng.normal(0, 0.01))
            vec["heading"][t] = (np.cos(oth), np.sin(oth))
            out["object_theta"][t] = oth
        vec["robot_location"][t] = (rx + rng.normal(0, 0.01), ry + rng.normal(0, 0.01))
        vec["robot_heading"][t] = (np.cos(rth), np.sin(rth))
        out["robot_theta"][t] = np.arctan2(np.sin(rth), np.cos(rth))
        out["v"][t], out["omega"][t] = v, w
        # integrate the command over one observation period
        h = dt / n_sub
        for _ in range(n_sub):
            rth += w * h
            nx, ny = rx + v * h * np.cos(rth), ry + v * h * np.sin(rth)
            dx, dy = ox - nx, oy - ny
            d = np.hypot(dx, dy)
            contact = ROBOT_BUMPER + BIN_RADIUS
            if d < contact:
                brg = np.arctan2(np.sin(np.arctan2(dy, dx) - rth), np.cos(np.arctan2(dy, dx) - rth))
                if v > 0 and abs(brg) < PUSH_CONE:
                    # carried along the heading, with a little lateral slip and spin
                    step = contact - d + 1e-4
                    ox += step * np.cos(rth) + rng.normal(0, 0.002)
                    oy += step * np.sin(rth) + rng.normal(0, 0.002)
                    oth += 0.5 * brg * step + rng.normal(0, 0.01)
                else:
                    # slides off along the contact normal
                    ox, oy = nx + contact * dx / d, ny + contact * dy / d
            rx, ry = nx, ny
    return PerceptSequence(scalars={k: out[k] for k in ("distance", "angle", "robot_theta", "object_theta")},
                           vectors=vec, motor=np.column_stack([out["v"], out["omega"]]), segment=segment)


def from_log(log: str, repeats: int, workers: int = 1) -> None:
    """Time discovery, percepts and learning from ``log`` (each run in a fresh temporary folder); with
    ``workers`` > 1 the percepts are timed again in that many processes."""
    import tempfile
    from pathlib import Path

    from stages.filters import OBJECT_ACTIONS, percept_sequence, read_percepts, write_percepts
    from stages.pipeline import prepare_discovery

    rows: list[tuple[float, float, float, float]] = []
    par_times: list[float] = []
    for k in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            folder, lp = prepare_discovery(log, Path(d) / "work", force=True)
            t1 = time.perf_counter()
            path = write_percepts(folder, lp, Path(d) / "percepts.parquet")
            t2 = time.perf_counter()
            seq = percept_sequence(read_percepts(path))
            targets = [f for f in dict.fromkeys(f for f, _ in OBJECT_ACTIONS) if f in seq.filters]
            actions = learn_actions(seq, ActionLearningParams(), targets=targets)   # as learn-actions does
            t3 = time.perf_counter()
            if workers > 1:
                par = write_percepts(folder, lp, Path(d) / "percepts_par.parquet", workers=workers)
                t4 = time.perf_counter()
                same = repr(read_percepts(par).to_pydict()) == repr(read_percepts(path).to_pydict())  # NaN = NaN
                print(f"from the log run {k + 1}: percepts in {workers} processes {t4 - t3:.1f} s "
                      f"({'the same table' if same else 'A DIFFERENT TABLE'})")
                par_times.append(t4 - t3)
        rows.append((t1 - t0, t2 - t1, t3 - t2, t3 - t0))
        print(f"from the log run {k + 1}: discovery {rows[-1][0]:.1f} s, percepts {rows[-1][1]:.1f} s, "
              f"learning {rows[-1][2]:.3f} s ({len(seq)} steps, {len(actions)} actions), total {rows[-1][3]:.1f} s")
    med = [statistics.median(r[i] for r in rows) for i in range(4)]
    print(f"learn-actions from {log}: median total {med[3]:.1f} s over {repeats} runs (discovery {med[0]:.1f} s, "
          f"percepts {med[1]:.1f} s, learning {med[2]:.3f} s)")
    if par_times:
        print(f"percepts in {workers} processes: median {statistics.median(par_times):.1f} s, ratio to one process "
              f"{statistics.median(par_times) / med[1]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of babbling")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--show", action="store_true", help="print the actions learned at 1 Hz")
    ap.add_argument("--log", default=None, help="also time learn-actions from this babbling log, stage by stage")
    ap.add_argument("--workers", type=int, default=1, help="with --log: also time the percepts in N processes")
    a = ap.parse_args()
    if a.log:
        from_log(a.log, a.repeats, a.workers)
    params = ActionLearningParams()
    for hz in (1.0, 12.0):
        seq = babbling_percepts(a.seed, a.duration, hz)
        times = []
        for k in range(a.repeats):
            t0 = time.perf_counter()
            actions = learn_actions(seq, params, keep_discarded=True)
            times.append(time.perf_counter() - t0)
            n_kept = sum(kept(x, params) for x in actions)
            print(f"{hz:4.0f} Hz run {k + 1}: {len(seq)} steps, {len(actions)} actions found (discarded ones too), "
                  f"{n_kept} kept, {times[-1]:.3f} s")
        print(f"learn_actions at {hz:.0f} Hz ({len(seq)} steps, {a.duration:.0f} s): median "
              f"{statistics.median(times):.3f} s over {a.repeats} runs (target < 5 s)")
        if a.show:
            shown = [x for x in actions if kept(x, params) and x.filter in SHOWN]
            verdicts = [check_adequacy(x, THESIS_ADEQUACY[(x.filter, x.behaviour)])
                        if (x.filter, x.behaviour) in THESIS_ADEQUACY else Verdict(False, ("not in Fig. 6.2",))
                        for x in shown]
            print(render_actions(shown, verdicts=verdicts, details=True))


if __name__ == "__main__":
    main()
