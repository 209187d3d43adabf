"""The ``tasks`` section of ``opal evaluate``: the face / approach / move tasks in closed loop,
Tables 6.1 and 6.2 and Fig. 6.3 (thesis §6.6-§6.7).

Registered in :data:`stages.evaluate.SECTIONS` when :mod:`stages.evaluate` is imported.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from .artifacts import atomic_path, check_destination, make_folder, write_results_json
from .errors import InputError, OpalError
from .figures import new_figure, save_png
from .evaluate import section, _mean  # noqa: F401

# ---------------------------------------------------------------------------------------------
# the tasks section (thesis §6.7, Tables 6.1 and 6.2, Fig. 6.3)

TASK_GOALS = {"face": "abs(angle-90)<10", "approach": "distance<1", "move": "norm(location-(3,2))<0.15"}
THESIS_TASKS = {  # Table 6.1 / 6.2: accuracy mean, σ, unit; time mean, σ; lower bound
    "face": (7.4, 3.0, "°", 4.38, 0.51, 4.0), "approach": (0.04, 0.02, "m", 21.1, 5.7, 11.0),
    "move": (0.09, 0.04, "m", 258.0, 138.0, 27.0)}
TASK_TARGETS = {"face": (7.4, 5.0), "approach": (0.04, 15.0), "move": (0.09, 80.0)}
TURN_SPAN = math.pi
RUN_SEED = 1000      # run k's world is seeded RUN_SEED + k
MAP_SEED = 999       # the world the shared belief map is made in
"""The object is turned by ``TURN_SPAN·k/runs`` in run k ("the object was placed at different
orientations", §6.7): a half turn spans every distinct placement of an object with a half-turn
symmetry (the recycle-bin, a rounded rectangle); a quarter turn would cover only half of them."""


def _task_accuracy(task: str, final: dict[str, float]) -> float:
    """Final distance to the target value (Table 6.1): |angle − 90|, |distance − 1|, ‖location − (3, 2)‖
    (NaN for a task outside the three)."""
    if task not in THESIS_TASKS:
        return math.nan
    if task == "face":
        return abs(final.get("angle", math.nan) - 90.0)
    if task == "approach":
        return abs(final.get("distance", math.nan) - 1.0)
    x, y = final.get("location_x", final.get("x", math.nan)), final.get("location_y", final.get("y", math.nan))
    return math.hypot(x - 3.0, y - 2.0)


def _task_run(job: tuple[str, str, int, float, str | None, str | None]) -> dict[str, Any]:
    from .execute import run_task
    from .plan import parse_goal
    from .learn_actions import read_actions

    task, law, k, theta, mcap, actions = job
    acts = read_actions(actions) if actions else None
    t0 = time.perf_counter()
    try:
        goal = parse_goal(TASK_GOALS[task])
        r = run_task(goal, seed=RUN_SEED + k, object_theta=theta, law=law, actions=acts, mcap=mcap, bmap=_shared_map())
    except OpalError as err:
        return {"task": task, "law": law, "run": k, "success": False, "reason": str(err),
                "wall_s": time.perf_counter() - t0}
    truth = r.truth
    acc_true = _task_accuracy(task, truth)
    goal_true = goal.holds(_true_percepts(truth))
    return {"task": task, "law": law, "run": k, "theta": theta, "robot_success": r.success_robot,
            "success": bool(r.success_robot and goal_true),
            "reason": r.reason or ("" if goal_true else "truth: goal not met"),
            "time_s": r.time_s, "time_rest_s": r.time_rest_s, "at_rest": r.at_rest,
            "goal_true_at_done": bool(r.success_robot and r.truth_at_done
                                      and goal.holds(_true_percepts(r.truth_at_done))),
            "search_s": r.search_s, "searches": r.searches, "replans": r.replans,
            "localise_s": r.localise_s, "accuracy_robot": _task_accuracy(task, r.final), "accuracy_true": acc_true,
            "wall_s": time.perf_counter() - t0,
            "trajectory": r.trajectory[::6].tolist() if task == "move" and k == 0 else None}


def _true_percepts(truth: dict[str, float]) -> dict[str, Any]:
    """The goal's percepts from :meth:`stages.execute.TaskWorld.truth` (the object's true centre,
    bearing and nearest range)."""
    return {"distance": truth.get("distance", math.nan), "angle": truth.get("angle", math.nan),
            "location": np.array([truth.get("x", math.nan), truth.get("y", math.nan)])}


def _std(vals: np.ndarray) -> float:
    """The sample standard deviation (ddof 1; NaN below two values)."""
    return float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan


_MAP: Any = None


def _shared_map() -> Any:
    """The background grid from one start-up spin, shared by the runs of a process (same room)."""
    global _MAP
    if _MAP is None:
        from .execute import ExecParams, TaskWorld, spin_map

        _MAP = spin_map(TaskWorld(seed=MAP_SEED), ExecParams())
    return _MAP


@section("tasks")
def evaluate_tasks(log_or_dir: str | Path, out: str | Path | None = None, *, runs: int = 10,
                   laws: tuple[str, ...] = ("constant", "closed"),
                   tasks: tuple[str, ...] = ("face", "approach", "move"),
                   workers: int = 2, force: bool = False, record: bool = True, **_: Any) -> dict[str, Any]:
    """Tables 6.1, 6.2 and Fig. 6.3: ``runs`` runs of each task from the thesis's start state (the
    object turned by a different angle each run) with each control law. ``log_or_dir``: the report
    folder (or an ``actions.json`` of learned actions, the report then goes to ``out``). ``record``:
    save every run as ``TASK_LAW_K.mcap`` beside the report (scans, poses, commands, truth, and the
    plan and its steps on ``/plan``)."""
    from .execute import ExecParams
    from .learn_actions import read_actions
    from .params import to_dict
    from .plan import PlanParams
    from .workers import pool

    src = Path(log_or_dir)          # the report folder (made if need be), or learned actions
    actions = str(src) if src.suffix == ".json" and not src.is_dir() else None
    if actions is not None:
        if not src.is_file():
            raise InputError(f"{src}: no such file (the tasks section takes a report folder, or an actions.json "
                             "of learned actions)")
        acts = read_actions(actions)       # a bad actions file is refused before the report folder is made
        if not acts:
            raise InputError(f"{src}: no actions in it, so no task can be planned (learn-actions learned none)")
        from .filters import FILTER_COLUMNS

        for a in acts:
            if a.filter not in FILTER_COLUMNS or (a.direction is not None and a.direction not in FILTER_COLUMNS):
                raise InputError(f"{src}: action {a.description()} is on a filter the robot does not perceive "
                                 f"(its filters: {', '.join(FILTER_COLUMNS)})")
            if tuple(a.motor_names) != ("v", "omega"):
                raise InputError(f"{src}: action {a.description()} commands {', '.join(a.motor_names)}; the "
                                 "simulated robot takes v and omega")
    elif src.is_file():
        raise InputError(f"{src}: a file, not a report folder or an actions.json: the tasks section reads no log "
                         "(it simulates its own task runs, with Fig. 6.2's actions or those of an actions.json)")
    elif out is not None and not src.exists():
        # with --out the argument can only be an actions.json: a missing path here is a typo, not a folder to make
        raise InputError(f"{src}: no such file or folder (the tasks section takes an actions.json of learned "
                         "actions, or the report folder when no --out is given)")
    out = Path(out) if out is not None else (src.parent if actions is not None else src)
    sec = out / "tasks"
    check_destination(sec / "results.json", force)
    check_destination(sec / "report.md", force)
    make_folder(sec)
    jobs = [(task, law, k, TURN_SPAN * k / runs, str(sec / f"{task}_{law}_{k}.mcap") if record else None, actions)
            for task in tasks for law in laws for k in range(runs)]
    for j in jobs:            # --force: the runs' logs are rewritten too
        if j[4] is not None and Path(j[4]).exists():
            if not force:
                raise OpalError(f"{j[4]} exists (use --force to overwrite)")
            Path(j[4]).unlink()
    jobs.sort(key=lambda j: j[0] != "move")   # long runs first
    t0 = time.perf_counter()
    if workers > 1:
        with pool(workers) as ex:
            rows = list(ex.map(_task_run, jobs))
    else:
        rows = [_task_run(j) for j in jobs]
    wall = time.perf_counter() - t0
    res: dict[str, Any] = {"scenario": "tasks", "runs": runs, "wall_s": wall,
                           "actions": actions or "Fig. 6.2 (hand-built)",
                           # run k: the world seeded 1000 + k, the object turned by k · turn step; the
                           # shared belief map from a world seeded 999
                           "seed": RUN_SEED, "map_seed": MAP_SEED,
                           "object_turn_step_deg": math.degrees(TURN_SPAN / runs)}
    res["params.exec"], res["params.plan"] = to_dict(ExecParams()), to_dict(PlanParams())  # flattened when written
    for task in tasks:
        for law in laws:
            rs = [r for r in rows if r["task"] == task and r["law"] == law]
            ok = [r for r in rs if r["success"]]
            n = f"{task}_{{}}_{law}"
            res[n.format("success_rate")] = len(ok) / max(len(rs), 1)
            res[n.format("successes")] = len(ok)
            for key, name in (("accuracy_robot", "error_mean"), ("accuracy_true", "error_true_mean"),
                              ("time_s", "time_mean_s"), ("time_rest_s", "time_rest_mean_s"),
                              ("search_s", "search_mean_s"),
                              ("searches", "searches_mean"), ("localise_s", "localise_mean_s")):
                vals = np.array([r.get(key, math.nan) for r in ok], dtype=np.float64)
                unit = "_deg" if task == "face" and "error" in name else ("_m" if "error" in name else "")
                res[n.format(name + unit)] = _mean(vals)
                res[n.format(name.replace("mean", "std") + unit)] = _std(vals)
            res[n.format("failures")] = len(rs) - len(ok)     # a number, as results.json holds; reasons: the report
            # the goal already true in the world when the robot declared it (the queued commands still to run)
            res[n.format("goal_true_at_done")] = sum(bool(r.get("goal_true_at_done")) for r in ok)
            res[n.format("at_rest")] = sum(bool(r.get("at_rest")) for r in ok)
    _tasks_report(sec, res, rows, tasks, laws)
    return res


def _tasks_report(sec: Path, res: dict[str, Any], rows: list[dict[str, Any]], tasks: tuple[str, ...],
                  laws: tuple[str, ...]) -> None:
    L = ["# Tasks evaluation (thesis §6.7): face, approach, move", "",
         f"{res['runs']} runs per task and control law from the thesis's start state (robot at the origin 45° off "
         f"the object at (3, 0), target (3, 2), 2 s latency), the object turned by "
         f"k·{math.degrees(TURN_SPAN) / res['runs']:.3g}° in run k. Actions: "
         f"{res['actions']}. Success is judged from ground truth at rest; accuracy as the robot measured it "
         f"(and the truth), at rest. Time is simulated seconds from the start to the robot's 'goal achieved', "
         f"the thesis's elapsed time as the robot measured its performance; up to the 2 s latency of commands "
         f"still queued then run afterwards, so the time to rest (the last motion of robot or object) is given "
         f"beside it, and how many runs had the goal already true in the world at 'goal achieved'. "
         f"Pose-search and localisation times are wall-clock seconds (the simulation pauses while they run, so "
         f"they are not part of the task time; the thesis's move time includes its 113 s of simulated "
         f"observations). The move goal is worked on, and judged achieved by the robot, "
         f"{res.get('params.exec', {}).get('location_margin', math.nan):g} m inside its 0.15 m (the believed "
         f"pose errs by a few cm), and its push runs on towards "
         f"{res.get('params.exec', {}).get('finish_fraction', math.nan):g} of the radius from the centre "
         f"(ours). The planner adds to the pushing action's context that it points the object at the goal "
         f"(ours: its push line passes within β·r of the goal for the constant law, `line`; within a cone for "
         f"the closed law, `cone`; `stages.plan`). σ: sample standard deviation (ddof 1). "
         f"Wall time of the section: {res['wall_s']:.0f} s.", "",
         "## Table 6.1", "",
         "| task | goal | law | success | accuracy (robot) | accuracy (truth) | time (s) | time to rest (s) | "
         "goal true at 'goal achieved' | thesis accuracy | thesis time (s) |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for task in tasks:
        ta, ts, u, tt, tts, lb = THESIS_TASKS[task]
        unit = "_deg" if task == "face" else "_m"
        for law in laws:
            g = lambda k, task=task, law=law: res.get(f"{task}_{k}_{law}", math.nan)  # noqa: E731
            L.append(f"| {task} | `{TASK_GOALS[task]}` | {law} | {g('successes')}/{res['runs']} | "
                     f"{g('error_mean' + unit):.3g}{u} (σ {g('error_std' + unit):.2g}) | "
                     f"{g('error_true_mean' + unit):.3g}{u} (σ {g('error_true_std' + unit):.2g}) | "
                     f"{g('time_mean_s'):.3g} (σ {g('time_std_s'):.2g}) | "
                     f"{g('time_rest_mean_s'):.3g} (σ {g('time_rest_std_s'):.2g}) | "
                     f"{g('goal_true_at_done')}/{g('successes')} | {ta}{u} (σ {ts}) | {tt} (σ {tts}) |")
    L += ["", "## Table 6.2", "", "The lower bound is the latency plus the turn or travel at top speed (§6.7.1): "
          "physical completion, which the time to rest measures.", "",
          "| task | law | time (s) | time to rest (s) | pose searches | pose search (s, wall) | "
          "shape-model localisation (s, wall) | thesis time (s) | thesis lower bound (s) |",
          "|---|---|---|---|---|---|---|---|---|"]
    for task in tasks:
        ta, ts, u, tt, tts, lb = THESIS_TASKS[task]
        for law in laws:
            g = lambda k, task=task, law=law: res.get(f"{task}_{k}_{law}", math.nan)  # noqa: E731
            L.append(f"| {task} | {law} | {g('time_mean_s'):.3g} (σ {g('time_std_s'):.2g}) | "
                     f"{g('time_rest_mean_s'):.3g} (σ {g('time_rest_std_s'):.2g}) | "
                     f"{g('searches_mean'):.2g} | {g('search_mean_s'):.2g} | {g('localise_mean_s'):.2g} | "
                     f"{tt} (σ {tts}) | {lb} |")
    L += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for task in tasks:
        acc_t, time_t = TASK_TARGETS[task]
        unit = "_deg" if task == "face" else "_m"
        for law in laws:
            sr = res.get(f"{task}_successes_{law}", 0)
            L.append(f"| {task} {law}: {res['runs']}/{res['runs']} succeed | {sr} | "
                     f"{'yes' if sr == res['runs'] else 'no'} |")
            e = res.get(f"{task}_error_mean{unit}_{law}", math.nan)
            L.append(f"| {task} {law}: accuracy ≤ {acc_t} | {e:.3g} | {'yes' if e <= acc_t else 'no'} |")
        t = res.get(f"{task}_time_mean_s_closed", math.nan)
        L.append(f"| {task} closed: time ≤ {time_t} s (to 'goal achieved') | {t:.3g} | "
                 f"{'yes' if t <= time_t else 'no'} |")
    for law in laws:
        n_ok = sum(int(res.get(f"{task}_successes_{law}", 0)) for task in tasks)
        n_all = res["runs"] * len(tasks)
        L.append(f"| {law} law: {n_all}/{n_all} runs succeed | {n_ok} | {'yes' if n_ok == n_all else 'no'} |")
    L.append(f"| section within 600 s (wall) | {res['wall_s']:.0f} s | {'yes' if res['wall_s'] <= 600 else 'no'} |")
    fails = [r for r in rows if not r["success"]]
    L += ["", "## Failures", ""] + ([f"- {r['task']} {r['law']} run {r['run']}: {r['reason']}" for r in fails]
                                    or ["none"])
    L += ["", "## Per run", "",
          "| task | law | run | success | reason | time (s) | to rest (s) | goal true then | search (s) | acc robot | "
          "acc truth |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['task']} | {r['law']} | {r['run']} | {r['success']} | {r['reason']} | "
                 f"{r.get('time_s', math.nan):.1f} | {r.get('time_rest_s', math.nan):.1f} | "
                 f"{r.get('goal_true_at_done', False)} | "
                 f"{r.get('search_s', math.nan):.2f} | {r.get('accuracy_robot', math.nan):.3f} | "
                 f"{r.get('accuracy_true', math.nan):.3f} |")
    traj = [(r["law"], r["trajectory"]) for r in rows if r.get("trajectory")]
    if traj:
        fig = new_figure(5 * len(traj), 5)
        for k, (law, tr) in enumerate(traj):
            ax = fig.add_subplot(1, len(traj), k + 1)
            a = np.array(tr)
            ax.plot(a[:, 1], a[:, 2], "-", label="robot (truth)")
            ax.plot(a[:, 3], a[:, 4], "-", label="object (truth)")
            ax.plot([0], [0], "o", mfc="none", label="robot start")
            ax.plot([3], [0], "s", mfc="none", label="object start")
            ax.plot([3], [2], "x", ms=12, label="goal (3, 2)")
            ax.set_aspect("equal")
            ax.set_title(f"Fig. 6.3: pushing, {law} law")
            ax.legend(fontsize=7)
        save_png(fig, sec / "fig_6_3.png")
        L += ["", "## Fig. 6.3", "", "![pushing trajectories](fig_6_3.png)"]
    L += ["", "Each run is recorded as `TASK_LAW_K.mcap` beside this report (scans, tf, commands, ground truth, "
          "each stamped when sensed or sent, the settle after 'goal achieved' included; the plan and its steps as "
          "log messages on `/plan`)."]
    with atomic_path(sec / "report.md") as tmp:
        tmp.write_text("\n".join(L) + "\n")
    write_results_json(sec / "results.json", res)


