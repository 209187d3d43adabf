"""Does another babbling design let U learn adequate approach (IV) and push (V) actions? (issue 6)

    .venv/bin/python benchmarks/babbling_designs.py [--designs NAME,...] [--seeds 1,2,3,4,5] [--workers 2]
                                                    [--issued] [--motor-lag STEPS]

The `actions` section judges one design, ``data/scenarios/babbling.toml`` (30 trials of 20 s,
alternately the bin free in view within ±0.8 rad and touching the bumper within ±0.5 rad). The
thesis gives neither the number of trials nor where the object was put (§6.5), so this script runs the
same pipeline (simulate → discovery → filters → learn → §6.7.2 adequacy against the simulator's
physics, as in ``stages/evaluate_actions.py``) on other designs built from that file and prints, per
design, the contact data it produced and how many of the five actions each utility learned adequately.

Designs (each about ten minutes of babbling but ``long``):

* ``baseline`` — the scenario file as it is;
* ``contact_wide`` — contact placements within ±0.85 rad (pushes off the bumper's centre);
* ``contact_heavy`` — 60 trials of 10 s, two of every three touching (±0.85 rad);
* ``free_wide`` — free placements within ±1.2 rad (views from the side);
* ``all_wide`` — free within ±1.4 rad, contact within ±0.85 rad;
* ``free_far`` — free placements 1–3 m of free space away (the baseline's 0.3–2 m; fewer near
  objects, whose bearing changes most as the robot drives at them), contact as the baseline;
* ``long`` — the baseline's placements over 90 trials of 20 s (30 minutes): what three times the
  data does;
* ``hold2``, ``hold3`` — each command held 2 s / 3 s instead of 1 s (the thesis's "a fixed duration"
  at about one observation per second does not say how long: with a longer hold a push runs on over
  several steps), the steps still 1 s;
* ``hold2_contact_heavy``, ``hold2_contact_wide`` — the 2 s hold with those designs' placements;
* ``hold2_contact_heavy_far`` — ``hold2_contact_heavy`` with ``free_far``'s free placements;
* ``hold3_contact_heavy`` — ``contact_heavy``'s placements with 3 s holds;
* ``hold2_touch3`` — 60 trials of 10 s, three of every four touching (±0.85 rad), 2 s holds;
* ``no_arcs``, ``hold2_contact_heavy_no_arcs`` — a diagnosis, not the thesis's design: the baseline's
  and ``hold2_contact_heavy``'s placements with commands from {(±0.2, 0), (0, 0), (0, ±0.4)} only (no
  arcs, which approach and push too but turn the view 23° a step; the thesis's set is the full
  {−0.2, 0, 0.2} × {−0.4, 0, 0.4});
* ``lat2_hold1``, ``lat2_hold3``, ``lat2_hold5`` — the robot's 2 s motor latency (§6.7.1; the babbling
  scenario has none) with each command held 1 s, 3 s or 5 s: the learner pairs each step's change with
  the command in effect over it (the simulator logs both); with ``--issued`` it gets the command issued
  at it, as a robot's own log would (eq. 6.7, ``motor_lag`` 0), so the first 2 s of every hold show the
  previous command's effect; ``--issued --motor-lag 2`` pairs each change with the command sent two
  steps before it, the latency the thesis measured (§6.7.1).

A five-seed mean moves by a few tenths between seed sets of one design (``--seeds 6,7,8,9,10``):
compare designs against that spread, not against each other's single figures.

Costs about 2 minutes per ten-minute design on two cores. Prints only; writes under a temporary folder.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "data" / "scenarios" / "babbling.toml"

STEP_S = 1.0
"""The percepts' step (s): ``FilterParams.step_s``'s default, which the jobs use."""

FREE = "[[babbling.placement]]\ngap = [0.3, 2.0]\nbearing = [-{b}, {b}]\n"
TOUCH = "[[babbling.placement]]\ngap = [0.005, 0.05]\nbearing = [-{b}, {b}]\n"
FAR = "[[babbling.placement]]\ngap = [1.0, 3.0]\nbearing = [-{b}, {b}]\n"
PLACEMENTS = {"free": FREE, "touch": TOUCH, "far": FAR}

# name: (trials, trial duration s, placements as (kind, half-bearing rad), in turn, hold s, latency s)
DESIGNS: dict[str, tuple[int | None, float | None, list[tuple[str, float]] | None, float | None, float | None]] = {
    "baseline": (None, None, None, None, None),
    "contact_wide": (None, None, [("free", 0.8), ("touch", 0.85)], None, None),
    "contact_heavy": (60, 10.0, [("free", 0.8), ("touch", 0.85), ("touch", 0.85)], None, None),
    "free_wide": (None, None, [("free", 1.2), ("touch", 0.5)], None, None),
    "all_wide": (None, None, [("free", 1.4), ("touch", 0.85)], None, None),
    "long": (90, 20.0, None, None, None),
    "free_far": (None, None, [("far", 0.8), ("touch", 0.5)], None, None),
    "hold2": (None, None, None, 2.0, None),
    "hold3": (None, None, None, 3.0, None),
    "hold2_contact_heavy": (60, 10.0, [("free", 0.8), ("touch", 0.85), ("touch", 0.85)], 2.0, None),
    "hold2_contact_wide": (None, None, [("free", 0.8), ("touch", 0.85)], 2.0, None),
    "hold2_contact_heavy_far": (60, 10.0, [("far", 0.8), ("touch", 0.85), ("touch", 0.85)], 2.0, None),
    "hold3_contact_heavy": (60, 10.0, [("free", 0.8), ("touch", 0.85), ("touch", 0.85)], 3.0, None),
    "hold2_touch3": (60, 10.0, [("free", 0.8), ("touch", 0.85), ("touch", 0.85), ("touch", 0.85)], 2.0, None),
    "no_arcs": (None, None, None, None, None),
    "hold2_contact_heavy_no_arcs": (60, 10.0, [("free", 0.8), ("touch", 0.85), ("touch", 0.85)], 2.0, None),
    "lat2_hold1": (None, None, None, None, 2.0),
    "lat2_hold3": (None, None, None, 3.0, 2.0),
    "lat2_hold5": (None, None, None, 5.0, 2.0),
}


NO_ARCS = "[[-0.2, 0.0], [0.0, 0.0], [0.2, 0.0], [0.0, -0.4], [0.0, 0.4]]"
COMMANDS = {"no_arcs": NO_ARCS, "hold2_contact_heavy_no_arcs": NO_ARCS}
"""Designs whose babbling draws from an explicit command list (``[babbling] commands``) instead of v × w."""


def design_toml(name: str) -> str:
    """The scenario text of design ``name`` (the baseline file with its trials and placements replaced)."""
    trials, dur, places, hold, latency = DESIGNS[name]
    text = BASE.read_text()
    if latency is not None:
        text = text.replace("\n[babbling]\n", f"\n[robot]\nlatency = {latency}\n\n[babbling]\n", 1)
    if hold is not None:
        text = re.sub(r"^hold = [\d.]+", f"hold = {hold}", text, flags=re.M)
    if trials is not None:
        text = re.sub(r"^trials = \d+", f"trials = {trials}", text, flags=re.M)
        text = re.sub(r"^trial_duration = [\d.]+", f"trial_duration = {dur}", text, flags=re.M)
        text = re.sub(r"^duration = [\d.]+", f"duration = {trials * dur + 40.0}", text, flags=re.M)
    if name in COMMANDS:
        text = text.replace("\n[babbling]\n", f"\n[babbling]\ncommands = {COMMANDS[name]}\n", 1)
    if places is not None:
        text = text.split("[[babbling.placement]]")[0] + "".join(
            PLACEMENTS[kind].format(b=b) for kind, b in places)
    return text


def _percepts(job: tuple[str, int, str]) -> str:
    from stages.workers import simulate_job
    from stages.filters import percepts_job

    toml, seed, work = job
    log = simulate_job((seed, str(Path(work) / f"babbling_seed{seed}.mcap"), None, toml))
    return percepts_job((log, str(Path(work) / f"seed{seed}"), True, None))[0]


def issued_commands(table: pa.Table, lag: int) -> pa.Table:
    """The percepts with each step's command replaced by the one issued at it: the command in effect
    ``lag`` steps later in the same trial (steps without one are dropped). The percepts carry the
    command in effect (the simulator logs it beside the issued one); a robot's own log holds only
    what it sent, and eq. 6.7 pairs δ_t with that."""
    seg, v, w = (table[k].to_numpy() for k in ("segment", "v", "omega"))
    n = len(v)
    ok = np.zeros(n, dtype=bool)
    ok[: max(n - lag, 0)] = seg[: max(n - lag, 0)] == seg[lag:]
    iv, iw = np.full(n, np.nan), np.full(n, np.nan)
    later = np.flatnonzero(ok) + lag
    iv[ok], iw[ok] = v[later], w[later]
    for name, col in (("v", iv), ("omega", iw)):
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(col))
    return table.filter(pa.array(ok))


def judge(job: tuple[str, int, int]) -> dict[str, object]:
    """Contact counts and, per utility, the adequate actions among I–V (the actions section's judge,
    :func:`stages.evaluate_actions.judged_actions`), of ``(percepts, lag, motor_lag)``: with ``lag`` > 0
    learned from the commands issued (:func:`issued_commands`), else from those in effect; δ_t paired
    with the command ``motor_lag`` steps earlier (``ActionLearningParams.motor_lag``)."""
    from stages.evaluate_actions import judged_actions
    from stages.filters import percept_sequence, read_percepts
    from stages.learn_actions import UTILITIES, ActionLearningParams

    percepts, lag, motor_lag = job
    params = ActionLearningParams(motor_lag=motor_lag)
    table = read_percepts(percepts)
    if lag:
        table = issued_commands(table, lag)
    seq = percept_sequence(table)
    dist, v, w = (table[k].to_numpy() for k in ("distance", "v", "omega"))
    out: dict[str, object] = {"contact": int(np.sum(dist <= 0.25)),
                              "forward_contact": int(np.sum((dist <= 0.25) & (v > 0) & (w == 0)))}
    for u in UTILITIES:
        acts, ver, _, _ = judged_actions(seq, u, targets=("angle", "distance", "location"), params=params)
        out[u] = {n: bool(n in ver and ver[n][1].adequate) for n in ("I", "II", "III", "IV", "V")}
        if u == "u":   # U's thresholds (angle inc, distance dec, location) and utilities of I–V
            eps = {(a.filter, a.behaviour[:3]): a.epsilon for a in acts}
            out["eps"] = [eps.get(k, np.nan) for k in (("angle", "inc"), ("distance", "dec"), ("location", "dir"))]
            out["u_of"] = [ver[n][0].utility if n in ver else np.nan for n in ("I", "II", "III", "IV", "V")]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", default=",".join(DESIGNS), help="comma-separated design names")
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--issued", action="store_true",
                    help="learn from the commands issued rather than those in effect (differs with a latency)")
    ap.add_argument("--motor-lag", type=int, default=0,
                    help="pair δ_t with the command this many steps earlier (ActionLearningParams.motor_lag)")
    a = ap.parse_args()
    names = [n for n in a.designs.split(",") if n]
    bad = [n for n in names if n not in DESIGNS]
    if bad:
        raise SystemExit(f"unknown design(s) {', '.join(bad)}; known: {', '.join(DESIGNS)}")
    seeds = [int(s) for s in a.seeds.split(",")]
    from stages.learn_actions import UTILITIES

    print(f"{'design':<20} {'contact':>8} {'fwd':>5}  " + " ".join(f"{u[:10]:>10}" for u in UTILITIES)
          + "   U: IV, V adequate (of seeds)   ε angle°, distance m, location m   U of I–V %   time s")
    with tempfile.TemporaryDirectory(prefix="opal_babbling_") as tmp:
        for name in names:
            t0 = time.perf_counter()
            work = Path(tmp) / name
            work.mkdir()
            toml = work / f"{name}.toml"
            toml.write_text(design_toml(name))
            with ProcessPoolExecutor(max(1, a.workers)) as ex:
                paths = list(ex.map(_percepts, [(str(toml), s, str(work)) for s in seeds]))
                lag = int(round((DESIGNS[name][4] or 0.0) / STEP_S)) if a.issued else 0
                res = list(ex.map(judge, [(p, lag, a.motor_lag) for p in paths]))
            contact = np.median([r["contact"] for r in res])
            fwd = np.median([r["forward_contact"] for r in res])
            means = [np.mean([sum(r[u].values()) for r in res]) for u in UTILITIES]
            iv = sum(r["u"]["IV"] for r in res)
            v5 = sum(r["u"]["V"] for r in res)
            eps = np.nanmedian([r["eps"] for r in res], axis=0)
            uof = np.nanmedian([r["u_of"] for r in res], axis=0) * 100
            print(f"{name:<20} {contact:>8.0f} {fwd:>5.0f}  " + " ".join(f"{m:>10.1f}" for m in means)
                  + f"   {iv}/{len(seeds)}, {v5}/{len(seeds)}{'':>22}"
                  + f"{eps[0]:5.1f} {eps[1]:6.3f} {eps[2]:6.3f}{'':>18}"
                  + " ".join(f"{x:3.0f}" for x in uof) + f"   {time.perf_counter() - t0:6.0f}", flush=True)
    print("contact: steps with distance(τ) ≤ 0.25 m (median over seeds); fwd: of which driving straight forward; "
          "utility columns: adequate actions of I–V, mean over seeds; ε and U of I–V: U's, median over seeds")


if __name__ == "__main__":
    main()
