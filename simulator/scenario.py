"""Scenarios: a world (walls, furniture, movable objects, pedestrians), a robot programme, and the
loop that simulates them and records the log.

A scenario is a TOML file in ``data/scenarios/``. Its tables:

``[scenario]``
    ``name``, ``description``, ``duration`` (s, the log ends there or when the programme ends,
    whichever is first; ``opal simulate --duration`` overrides it), ``robot_start``
    ``[x, y, theta]`` (m, m, rad).
``[laser]``, ``[robot]``, ``[localisation]``, ``[pedestrian_params]``, ``[sim]``
    overrides of :class:`~simulator.laser.LaserParams`, :class:`~simulator.robot.RobotParams`,
    :class:`~simulator.localisation.LocalisationParams`,
    :class:`~simulator.pedestrians.PedestrianParams` and :class:`SimParams`.
``[[wall]]``
    ``points = [[x, y], ...]`` a polyline of wall segments (m, map frame); ``closed = true`` joins
    the last point to the first.
``[[furniture]]``
    ``poly = [[x, y], ...]`` a static convex polygon (m, map frame).
``[[object]]``
    ``name`` (catalogue name), ``label`` (optional unique handle, default the name), ``pose``
    ``[x, y, theta]``, ``present = true`` if it is there from the start (else a ``place`` step
    puts it there).
``[[pedestrian]]``
    ``start`` (s) and ``waypoints = [[x, y, speed m/s, dwell s], ...]``; the pedestrian walks
    from the first waypoint and leaves the scene after the last.
``[[step]]``
    the robot programme, run in order; ``type`` is one of ``wait`` (``duration``), ``spin``
    (``angle`` rad, ``w`` rad/s), ``goto`` (``waypoints``), ``ring`` (``center``, ``radius``: drive
    radially onto that circle), ``circle`` (``target`` label,
    ``radius`` m, ``sides``, ``laps``, ``ccw``), ``babble`` (``duration``, ``hold`` s, ``v`` and ``w``
    command sets, or ``commands``: [v, w] pairs), and the instantaneous world edits ``place``
    (``target``, ``pose`` or ``in_view``
    ``= {distance = [lo, hi], bearing = [lo, hi]}`` relative to the robot, or ``{gap = [lo, hi],
    bearing = [lo, hi]}``: that much free space between the object and the robot's disc and bumper,
    along the bearing), ``remove`` (``target``)
    and ``move`` (``target``, ``pose``, ``unseen = true`` to wait until no beam sees the object),
    and ``teleport_robot`` (``pose`` or ``region = [[xmin, ymin], [xmax, ymax]]``).
``[circling]`` / ``[babbling]``
    generators that expand into objects and steps with the scenario's random stream: see
    :func:`expand_circling` and :func:`expand_babbling`.

Randomness: one :class:`numpy.random.SeedSequence` from the seed is split into independent
streams for the scenario generator, the laser noise, the localisation error and the programme's
random choices, so changing one use of randomness does not reshuffle the others.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from stages.data_files import DATA_DIR
from stages.errors import InputError, ParameterError
from stages.params import field, from_dict, load_toml, to_dict, validate

from .catalogue import ObjectModel, xy_pairs, convexity_problem, load_catalogue
from .geometry import STATIC_ID, Part, Shapes, compose, moved, part_contains, parts_sample_points, wrap_angle
from .laser import Laser, LaserParams
from .localisation import LocalisationError, LocalisationParams
from .pedestrians import Pedestrian, PedestrianParams
from .physics import ROBOT_ID, PhysicsWorld
from .robot import CommandQueue, RobotParams

SCENARIO_DIR = DATA_DIR / "scenarios"
NS_PER_S = 1_000_000_000
Pose = tuple[float, float, float]


@dataclass(frozen=True)
class SimParams:
    """Simulation loop settings."""

    substeps: int = field(5, unit="steps", lo=1, hi=100,
                          doc="physics steps per laser scan (dt = 1 / (rate_hz · substeps))")
    move_epsilon: float = field(0.001, unit="m, rad", lo=0.0, hi=1.0,
                                doc="an object is re-sent on /ground_truth/objects when it moved more "
                                    "than this (or turned more than move_epsilon rad) since last sent")
    unseen_scans: int = field(12, unit="scans", lo=1, hi=10_000,
                              doc="a `move ... unseen` edit waits until no beam hit the object for this "
                                  "many consecutive scans")

    def __post_init__(self) -> None:
        validate(self)


@dataclass
class ObjectSpec:
    entity_id: int
    label: str
    model: ObjectModel
    pose: Pose
    present: bool


@dataclass
class Scenario:
    """A scenario resolved from its TOML file and seed, ready to simulate."""

    name: str
    description: str
    duration: float
    seed: int
    laser: LaserParams
    robot: RobotParams
    localisation: LocalisationParams
    pedestrian_params: PedestrianParams
    sim: SimParams
    walls: list[Part]
    furniture: list[Part]
    robot_start: Pose
    objects: list[ObjectSpec]
    pedestrians: list[Pedestrian]
    steps: list[dict[str, Any]]
    source: str
    extra: dict[str, Any] = dc_field(default_factory=dict)

    def params(self) -> dict[str, Any]:
        """Every parameter that made this scenario's log, for the log's metadata."""
        return {"laser": to_dict(self.laser), "robot": to_dict(self.robot),
                "localisation": to_dict(self.localisation),
                "pedestrian": to_dict(self.pedestrian_params), "sim": to_dict(self.sim),
                "duration": self.duration, **self.extra}


# ---------------------------------------------------------------------------------------------
# loading


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def scenario_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise InputError(f"{p}: no such scenario file")
        return p
    q = SCENARIO_DIR / f"{name_or_path}.toml"
    if not q.exists():
        raise InputError(f"unknown scenario {name_or_path!r}; valid: {', '.join(list_scenarios())}")
    return q


def _pose(v: Any, where: str) -> Pose:
    try:
        x, y, th = (float(a) for a in v)
    except (TypeError, ValueError) as err:
        raise InputError(f"{where}: a pose is [x, y, theta], got {v!r}") from err
    return (x, y, th)


#: the longest simulation (s) a scenario or --duration may ask for: 1e6 s (11.6 days), some
#: 10⁷ scans at 10 Hz, already far beyond a log anyone records; it keeps scan counts in range
MAX_DURATION_S = 1.0e6


def _check_numbers(v: Any, src: str, key: str = "") -> None:
    """Raise :class:`InputError` naming the key of the first number of a scenario's TOML that is
    not finite (TOML has nan and inf), or of a step with a negative duration."""
    if isinstance(v, float) and not math.isfinite(v):
        raise InputError(f"{src}: {key} = {v}: every number in a scenario must be finite")
    if isinstance(v, dict):
        for k, x in v.items():
            _check_numbers(x, src, f"{key}.{k}" if key else str(k))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _check_numbers(x, src, f"{key}[{i}]")
    if key.startswith("step[") and isinstance(v, dict):
        d = v.get("duration", 0.0)
        if isinstance(d, (int, float)) and d < 0:
            raise InputError(f"{src}: {key}.duration = {d}: a step's duration (s) cannot be negative")


#: the keys each table of a scenario's TOML may hold (the parameter tables [laser], [robot],
#: [localisation], [sim] and [pedestrian_params] are checked by their dataclasses)
_TABLE_KEYS: dict[str, set[str] | None] = {
    "scenario": {"name", "description", "duration", "robot_start"},
    "wall": {"points", "closed"}, "furniture": {"poly"}, "object": {"name", "label", "pose", "present"},
    "pedestrian": {"waypoints", "start"}, "step": None,
    "circling": {"objects", "observations", "center", "jitter", "clearance", "sides", "laps"},
    "babbling": {"object", "trials", "trial_duration", "hold", "region", "v", "w", "commands", "placement",
                 "gap", "distance", "bearing"},
    "tasks": {"object", "object_position"},
    "laser": None, "robot": None, "localisation": None, "sim": None, "pedestrian_params": None,
}
#: the keys of each step type, besides ``type`` and the labels ``trial`` and ``observation`` (which a
#: place or move step's /events message carries)
_STEP_KEYS = {"wait": {"duration"}, "spin": {"angle", "w"}, "goto": {"waypoints"}, "ring": {"center", "radius"},
              "circle": {"target", "radius", "sides", "laps", "ccw"},
              "babble": {"duration", "hold", "v", "w", "commands"},
              "place": {"target", "pose", "in_view"}, "move": {"target", "pose", "in_view", "unseen"},
              "remove": {"target"}, "teleport_robot": {"pose", "region"}}


def _unknown(found: Any, allowed: set[str]) -> str:
    keys = sorted(set(found) - allowed) if isinstance(found, dict) else []
    return ", ".join(keys)


def _check_keys(raw: dict[str, Any], src: str) -> None:
    """Raise :class:`InputError` for a table or key a scenario's TOML may not hold (a typo would
    otherwise be silently ignored and the default used)."""
    bad = _unknown(raw, set(_TABLE_KEYS))
    if bad:
        raise InputError(f"{src}: unknown table or key {bad}; a scenario has {', '.join(sorted(_TABLE_KEYS))}")
    for table, allowed in _TABLE_KEYS.items():
        if allowed is None or table not in raw:
            continue
        entries = raw[table] if isinstance(raw[table], list) else [raw[table]]
        for i, e in enumerate(entries):
            bad = _unknown(e, allowed)
            where = f"[[{table}]] {i + 1}" if isinstance(raw[table], list) else f"[{table}]"
            if bad:
                raise InputError(f"{src}: {where}: unknown key {bad}; valid: {', '.join(sorted(allowed))}")
    for i, pl in enumerate(raw.get("babbling", {}).get("placement", []) if isinstance(raw.get("babbling"), dict)
                           else []):
        bad = _unknown(pl, {"gap", "distance", "bearing"})
        if bad:
            raise InputError(f"{src}: [[babbling.placement]] {i + 1}: unknown key {bad}; valid: bearing, distance, gap")
    for i, s in enumerate(raw.get("step", [])):
        allowed = _STEP_KEYS.get(s.get("type")) if isinstance(s, dict) else None
        bad = _unknown(s, allowed | {"type", "trial", "observation"}) if allowed is not None else ""
        if bad:
            raise InputError(f"{src}: step {i + 1} ({s['type']}): unknown key {bad}; valid: "
                             f"{', '.join(sorted(allowed))}")


def _sub(cls: type, raw: dict[str, Any], key: str, src: str) -> Any:
    return from_dict(cls, raw.get(key, {}), source=f"{src} [{key}]")


def _scenario_duration(value: Any, src: str) -> float:
    """A scenario file's ``duration``: a number, positive and at most :data:`MAX_DURATION_S` (an
    InputError naming the file and the key)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{src}: scenario.duration = {value!r} must be a number (s)")
    if not math.isfinite(value) or not 0 < value <= MAX_DURATION_S:
        raise ParameterError(f"{src}: duration must be positive and at most {MAX_DURATION_S:g} s, got {float(value)}")
    return float(value)


#: the parameter tables ``overrides`` may set (each checked by its dataclass)
OVERRIDE_TABLES = ("laser", "robot", "localisation", "sim", "pedestrian_params")


def parse_overrides(items: list[str] | tuple[str, ...], option: str = "--set") -> dict[str, dict[str, Any]]:
    """``["localisation.trans_sigma=0", ...]`` → ``{"localisation": {"trans_sigma": 0}}``: each item
    ``TABLE.KEY=VALUE`` with a TOML value (a number, true/false, a quoted string, an array); a
    malformed one is a :class:`ParameterError` naming ``option`` and the item."""
    import tomllib

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        name, eq, text = item.partition("=")
        table, dot, key = name.strip().partition(".")
        if not eq or not dot or not table or not key or table not in OVERRIDE_TABLES:
            raise ParameterError(f"{option} {item!r}: expected TABLE.KEY=VALUE with TABLE one of "
                                 f"{', '.join(OVERRIDE_TABLES)} (e.g. localisation.trans_sigma=0)")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise ParameterError(f"{option} {item!r}: {text.strip()!r} is not a TOML value (a number, true or "
                                 "false, a quoted string, an array)") from None
        out.setdefault(table, {})[key.strip()] = value
    return out


def load_scenario(name_or_path: str, seed: int = 1, duration: float | None = None,
                  overrides: dict[str, dict[str, Any]] | None = None) -> Scenario:
    """Read a scenario file and resolve its generators with ``seed``. ``overrides``: ``{table:
    {key: value}}`` set over the file's parameter tables (:data:`OVERRIDE_TABLES`), e.g.
    ``{"localisation": {"trans_sigma": 0.0}}``: the same scene under other sensing."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed must be a non-negative integer (numpy's SeedSequence), got {seed!r}")
    path = scenario_path(name_or_path)
    raw = load_toml(path)
    src = str(path)
    for table, values in (overrides or {}).items():
        if table not in OVERRIDE_TABLES or not isinstance(values, dict):
            raise ParameterError(f"scenario override [{table}]: only the tables {', '.join(OVERRIDE_TABLES)} "
                                 "may be overridden, each with key = value pairs")
        raw[table] = {**raw.get(table, {}), **values}
    if overrides:
        src = f"{src} (with overrides)"
    _check_numbers(raw, src)
    _check_keys(raw, src)
    head = raw.get("scenario", {})
    catalogue = load_catalogue()
    ss = np.random.SeedSequence(int(seed))
    gen_rng = np.random.default_rng(ss.spawn(1)[0])
    try:
        walls: list[Part] = []
        for w in raw.get("wall", []):
            pts = [list(map(float, p)) for p in w["points"]]
            if len(pts) < 2:
                raise InputError(f"{src}: a [[wall]] needs at least two points, got {len(pts)}")
            if _flag(w, "closed", False, f"{src}: [[wall]]"):
                pts = pts + [pts[0]]
            walls += [Part.segment(a, b) for a, b in zip(pts[:-1], pts[1:])]
        furniture = [_furniture(f, f"{src}: [[furniture]] {i + 1}") for i, f in enumerate(raw.get("furniture", []))]
        objects: list[ObjectSpec] = []
        for o in raw.get("object", []):
            _add_object(objects, catalogue, o, src)
        ped_params = _sub(PedestrianParams, raw, "pedestrian_params", src)
        peds_raw = list(raw.get("pedestrian", []))
        steps = [dict(s) for s in raw.get("step", [])]
        extra: dict[str, Any] = {}
        if "circling" in raw:
            extra["circling"] = expand_circling(raw["circling"], objects, steps, catalogue, gen_rng, src)
        if "babbling" in raw:
            extra["babbling"] = expand_babbling(raw["babbling"], objects, steps, catalogue, src)
        if "tasks" in raw:
            extra["tasks"] = dict(raw["tasks"])
        pedestrians = [_pedestrian(p, ped_params, f"{src}: [[pedestrian]] {i + 1}") for i, p in enumerate(peds_raw)]
        if "duration" in head:      # the file's own, checked even when --duration stands in for it
            _scenario_duration(head["duration"], src)
        sc = Scenario(
            name=str(head.get("name", path.stem)), description=str(head.get("description", "")),
            duration=float(duration if duration is not None else head.get("duration", 60.0)),
            seed=int(seed), laser=_sub(LaserParams, raw, "laser", src),
            robot=_sub(RobotParams, raw, "robot", src),
            localisation=_sub(LocalisationParams, raw, "localisation", src),
            pedestrian_params=ped_params, sim=_sub(SimParams, raw, "sim", src), walls=walls,
            furniture=furniture, robot_start=_pose(head.get("robot_start", [0, 0, 0]), f"{src} robot_start"),
            objects=objects, pedestrians=pedestrians, steps=steps, source=src, extra=extra)
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, ParameterError):
            raise
        raise InputError(f"{src}: malformed scenario ({type(err).__name__}: {err})") from err
    # the file's own duration was checked above (_scenario_duration); --duration is checked here
    if duration is not None and (not math.isfinite(sc.duration) or not 0 < sc.duration <= MAX_DURATION_S):
        raise ParameterError(f"--duration must be positive and at most {MAX_DURATION_S:g} s, got {sc.duration}")
    # each duration in play must hold a scan: the one run, and the file's own under --duration too
    durations = [("--duration" if duration is not None else f"{src}: duration", sc.duration)]
    if duration is not None and "duration" in head:
        durations.append((f"{src}: duration", float(head["duration"])))
    for where, d in durations:
        if math.floor(d * sc.laser.rate_hz + 1e-9) < 1:     # Simulation.run's scan count
            raise ParameterError(f"{where} {d:g} s is shorter than one scan period "
                                 f"({1 / sc.laser.rate_hz:g} s at {sc.laser.rate_hz:g} Hz): the log would hold no scan")
    _check_physics_step(sc)
    if not steps:
        raise InputError(f"{src}: the robot programme is empty (no [[step]], [babbling] or [circling]): the log "
                         "would end at its first scan")
    labels = {o.label for o in objects}
    for i, s in enumerate(steps):
        if s.get("type") not in STEP_TYPES:
            raise InputError(f"{src}: step {i + 1} has unknown type {s.get('type')!r}; "
                             f"valid: {', '.join(sorted(STEP_TYPES))}")
        if "target" in s and s["target"] not in labels:
            raise InputError(f"{src}: step {i + 1} targets unknown object {s['target']!r}; "
                             f"objects: {', '.join(sorted(labels))}")
        _check_step(s, f"{src}: step {i + 1} ({s['type']})")
    return sc


#: how deep (m) two bodies may overlap at the start or where a step sets one down (the solver's
#: slop is 1 mm; a body resting against a wall is not an overlap)
OVERLAP_M = 0.005

#: the farthest (m) a point of the robot may move in one physics step: the contact solver sees
#: overlaps, not paths, so a body moving more than a wall's thickness and the robot's depth in a step
#: can pass through (a review's 1 s step at 1 m/s, or 2 s at 0.2 m/s, did); 60 steps a second at
#: 0.2 m/s move 3.3 mm
MAX_PHYSICS_STEP_M = 0.05


def _check_physics_step(sc: Scenario) -> None:
    """Refuse a scan rate and substep count whose physics step lets the robot move farther than
    :data:`MAX_PHYSICS_STEP_M`."""
    rp, rate, sub = sc.robot, sc.laser.rate_hz, sc.sim.substeps
    reach = max(rp.radius, math.hypot(rp.bumper_front, 0.5 * rp.bumper_width))
    per_step = (rp.v_max + rp.w_max * reach) / (rate * sub)
    if per_step > MAX_PHYSICS_STEP_M:
        need = math.ceil((rp.v_max + rp.w_max * reach) / (rate * MAX_PHYSICS_STEP_M))
        raise InputError(f"{sc.source}: [sim] substeps = {sub} at [laser] rate_hz = {rate:g} gives physics steps of "
                         f"{1 / (rate * sub):.3g} s, in which the robot moves up to {per_step:.3g} m, more than "
                         f"{MAX_PHYSICS_STEP_M:g} m: bodies could pass through walls; give substeps >= {need}")


def _is_number(v: Any) -> bool:
    """A TOML integer or float (a boolean is an int to Python, not a number here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _step_number(s: dict[str, Any], key: str, where: str, default: float, lo: float, hi: float = math.inf,
                 integer: bool = False, open_lo: bool = False) -> None:
    v = s.get(key, default)
    ok = _is_number(v) and (not integer or float(v).is_integer())
    if ok:
        x = float(v)
        ok = math.isfinite(x) and (x > lo if open_lo else x >= lo) and x <= hi
    if not ok:
        bound = f"{'above' if open_lo else 'at least'} {lo:g}" + (f" and at most {hi:g}" if math.isfinite(hi) else "")
        raise InputError(f"{where}: {key} must be {'an integer' if integer else 'a number'} {bound}, got {v!r}")


def _step_points(v: Any, where: str, key: str, n: int, at_least: int = 1) -> list[list[float]]:
    try:
        pts = [[float(a) for a in q] for q in v]
    except (TypeError, ValueError) as err:
        raise InputError(f"{where}: {key} must be a list of [{', '.join('xyz'[:n])}] points, got {v!r}") from err
    if len(pts) < at_least or any(len(q) != n or not all(map(math.isfinite, q)) for q in pts):
        raise InputError(f"{where}: {key} must be a list of at least {at_least} [{', '.join('xyz'[:n])}] "
                         f"points of finite numbers, got {v!r}")
    return pts


def _flag(d: dict[str, Any], key: str, default: bool, where: str) -> bool:
    """A true/false key: TOML's booleans only (``bool("false")`` is True)."""
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise InputError(f"{where}: {key} must be true or false, got {v!r}")
    return v


def _check_range(v: Any, where: str, key: str, lo: float, hi: float = math.inf) -> None:
    """A [lo, hi] pair of numbers inside [``lo``, ``hi``] with its first at most its second."""
    ok = (isinstance(v, list) and len(v) == 2
          and all(_is_number(x) and math.isfinite(x) for x in v))
    if not ok or not lo <= v[0] <= v[1] <= hi:
        bound = f"in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f"at least {lo:g}"
        raise InputError(f"{where}: {key} must be [lo, hi] with lo <= hi, both {bound}, got {v!r}")


def _check_in_view(v: Any, where: str) -> None:
    """A place/move step's ``in_view``: a ``bearing`` [lo, hi] rad and a ``distance`` [lo, hi] m from
    the robot's centre or a ``gap`` [lo, hi] m of free space to its outline."""
    if not isinstance(v, dict) or "bearing" not in v or ("gap" in v) == ("distance" in v):
        raise InputError(f"{where}: in_view must hold a bearing [lo, hi] (rad) and one of distance [lo, hi] or "
                         f"gap [lo, hi] (m), got {v!r}")
    bad = _unknown(v, {"bearing", "gap", "distance"})
    if bad:
        raise InputError(f"{where}: in_view: unknown key {bad}; valid: bearing, distance, gap")
    _check_range(v["bearing"], f"{where}: in_view", "bearing", -math.pi, math.pi)
    if "gap" in v:
        _check_range(v["gap"], f"{where}: in_view", "gap", 0.0, 4.0)
    else:
        _check_range(v["distance"], f"{where}: in_view", "distance", 0.0)


def _check_step(s: dict[str, Any], where: str) -> None:
    """Refuse a step whose values its motion or edit could not use (at load, not when the step starts,
    which a short --duration may never reach): one line naming the scenario, the step and the key."""
    kind = s["type"]
    if kind in ("place", "move", "remove", "circle") and "target" not in s:
        raise InputError(f"{where}: needs a target (the label of an [[object]])")
    if kind == "circle":
        _flag(s, "ccw", True, where)
    if kind == "move":
        _flag(s, "unseen", False, where)
    if kind == "wait":
        _step_number(s, "duration", where, 0.0, 0.0)
    elif kind == "spin":
        _step_number(s, "angle", where, 2 * math.pi, -1e6, 1e6)
        _step_number(s, "w", where, 0.4, 0.0, open_lo=True)
    elif kind == "goto":
        _step_points(s.get("waypoints"), where, "waypoints", 2)
    elif kind == "ring":
        _step_points([s.get("center")], where, "center", 2)
        _step_number(s, "radius", where, math.nan, 0.0, open_lo=True)
    elif kind == "circle":
        _step_number(s, "radius", where, 1.25, 0.0, open_lo=True)
        _step_number(s, "sides", where, 8, 3, integer=True)
        _step_number(s, "laps", where, 1.0, 0.0, open_lo=True)
    elif kind == "babble":
        _step_number(s, "duration", where, math.nan, 0.0, open_lo=True)
        _step_number(s, "hold", where, 2.0, 0.0, open_lo=True)
        if s.get("commands") is not None:
            _step_points(s["commands"], where, "commands", 2)
        else:
            for key in ("v", "w"):
                vals = s.get(key, [0.0])
                if not (isinstance(vals, list) and vals and all(
                        _is_number(x) and math.isfinite(x) for x in vals)):
                    raise InputError(f"{where}: {key} must be a non-empty list of numbers, got {vals!r}")
    elif kind in ("place", "move"):
        if "in_view" in s:
            _check_in_view(s["in_view"], where)
        elif "pose" in s:
            _step_points([s["pose"]], where, "pose", 3)
        else:
            raise InputError(f"{where}: needs a pose [x, y, theta] or an in_view table (where to set the object "
                             "down)")
    elif kind == "teleport_robot":
        if "region" in s:
            (x0, y0), (x1, y1) = _step_points(s["region"], where, "region", 2, at_least=2)[:2]
            if not (x0 < x1 and y0 < y1):
                raise InputError(f"{where}: region must be [[xmin, ymin], [xmax, ymax]] with xmin < xmax and "
                                 f"ymin < ymax, got {s['region']!r}")
        elif "pose" in s:
            _step_points([s["pose"]], where, "pose", 3)


def _furniture(f: dict[str, Any], where: str) -> Part:
    """A piece of furniture: one convex polygon (the physics would take a concave one's hull, which the
    laser does not see; give such a piece as several [[furniture]] polygons)."""
    verts = xy_pairs(where, "poly", f.get("poly"))
    if len(verts) < 3:
        raise InputError(f"{where}: a furniture polygon needs at least three [x, y] points, got {len(verts)}")
    problem = convexity_problem(verts)
    if problem:
        raise InputError(f"{where}: polygon is not convex ({problem}): the physics would use its convex hull, "
                         "which the laser does not see; give the piece as several convex polygons")
    return Part.poly(verts)


def _pedestrian(p: dict[str, Any], params: PedestrianParams, where: str) -> Pedestrian:
    """A pedestrian's route: [x, y, speed, dwell] waypoints (m, m, m/s, s)."""
    wps = p.get("waypoints")
    if not (isinstance(wps, list) and all(
            isinstance(w, list) and len(w) == 4
            and all(_is_number(x) for x in w) for w in wps)):
        raise InputError(f"{where}: waypoints must be [x, y, speed, dwell] lists (m, m, m/s, s), got {wps!r}")
    start = p.get("start", 0.0)
    if not _is_number(start) or start < 0:
        raise InputError(f"{where}: start must be a non-negative number of seconds, got {start!r}")
    try:
        return Pedestrian([tuple(map(float, w)) for w in wps], float(start), params)
    except ParameterError as err:
        raise InputError(f"{where}: {err}") from err


def _add_object(objects: list[ObjectSpec], catalogue: dict[str, ObjectModel], o: dict[str, Any],
                src: str) -> ObjectSpec:
    name = o["name"]
    if name not in catalogue:
        raise InputError(f"{src}: unknown object {name!r}; catalogue: {', '.join(sorted(catalogue))}")
    label = str(o.get("label", name))
    if any(s.label == label for s in objects):
        raise InputError(f"{src}: two objects are labelled {label!r}; give each a unique label")
    spec = ObjectSpec(len(objects) + 1, label, catalogue[name], _pose(o.get("pose", [0, 0, 0]), src),
                      _flag(o, "present", True, f"{src}: object {label!r}"))
    objects.append(spec)
    return spec


def expand_circling(cfg: dict[str, Any], objects: list[ObjectSpec], steps: list[dict[str, Any]],
                    catalogue: dict[str, ObjectModel], rng: np.random.Generator, src: str) -> dict[str, Any]:
    """The chapter-5 data collection: every object observed on several occasions.

    ``objects`` (catalogue names), ``observations`` per object, ``center`` [x, y], ``jitter`` (m,
    uniform in a disc), ``clearance`` [lo, hi] (m): the robot's circle has the object's bounding
    radius plus a clearance drawn from this range, ``sides`` of the polygon the robot drives,
    ``laps``. Occasions are ordered round by round (every object once per round, in a
    random order), so two observations of an object are far apart in time: a different object
    pose (random heading) and a different localisation error. Each occasion places the object,
    circles it and removes it.
    """
    where = f"{src}: [circling]"
    names = list(cfg.get("objects", sorted(catalogue)))
    unknown = [str(n) for n in names if n not in catalogue]
    if unknown or not names:
        raise InputError(f"{where}: objects must name catalogue objects, got "
                         f"{', '.join(map(repr, unknown)) or 'none'}; catalogue: {', '.join(sorted(catalogue))}")
    _step_number(cfg, "observations", where, 5, 1, integer=True)
    _step_number(cfg, "jitter", where, 0.3, 0.0, 10.0)
    _step_number(cfg, "sides", where, 8, 3, integer=True)
    _step_number(cfg, "laps", where, 1.0, 0.0, open_lo=True)
    n_obs = int(cfg.get("observations", 5))
    cx, cy = (float(v) for v in cfg.get("center", [0.0, 0.0]))
    jitter = float(cfg.get("jitter", 0.3))
    c_lo, c_hi = (float(v) for v in cfg.get("clearance", [0.8, 1.2]))
    sides, laps = int(cfg.get("sides", 8)), float(cfg.get("laps", 1.0))
    park = max(catalogue[n].radius for n in names) + c_hi + jitter + 0.3
    occasions = []
    for rnd in range(n_obs):
        for name in rng.permutation(names):
            a, r = rng.uniform(0, 2 * np.pi), jitter * math.sqrt(rng.uniform())
            pose = (cx + r * math.cos(a), cy + r * math.sin(a), float(rng.uniform(-np.pi, np.pi)))
            spec = _add_object(objects, catalogue, {"name": str(name), "label": f"{name}#{rnd + 1}",
                                                    "pose": list(pose), "present": False}, src)
            radius = catalogue[str(name)].radius + float(rng.uniform(c_lo, c_hi))
            # park outside every object's circle before the next object appears, so it is never
            # placed on top of the robot
            steps += [{"type": "ring", "center": [cx, cy], "radius": park},
                      {"type": "place", "target": spec.label, "pose": list(pose)},
                      {"type": "circle", "target": spec.label, "radius": radius, "sides": sides,
                       "laps": laps, "ccw": True, "observation": rnd + 1},
                      {"type": "remove", "target": spec.label}]
            occasions.append({"label": spec.label, "object": str(name), "observation": rnd + 1,
                              "radius": radius})
    return {"observations": n_obs, "objects": names, "occasions": len(occasions)}


def _babbling_view(cfg: dict[str, Any], k: int) -> dict[str, Any]:
    """Where trial ``k`` (from 0) sets the object down: the ``placement`` tables in turn (each a ``gap``
    [lo, hi] m between the object and the robot's outline, or a ``distance`` [lo, hi] m from the
    robot's centre, and a ``bearing`` [lo, hi] rad), else the ``[babbling]`` table's own keys."""
    places = cfg.get("placement") or [cfg]
    pl = places[k % len(places)]
    where = {"gap": pl["gap"]} if "gap" in pl else {"distance": pl.get("distance", [0.6, 2.0])}
    return where | {"bearing": pl.get("bearing", [-0.7, 0.7])}


def expand_babbling(cfg: dict[str, Any], objects: list[ObjectSpec], steps: list[dict[str, Any]],
                    catalogue: dict[str, ObjectModel], src: str) -> dict[str, Any]:
    """Motor babbling (thesis §6.5): ``trials`` of ``trial_duration`` s; at each trial's start the
    robot is set down somewhere in ``region`` and the ``object`` is placed in its view (``distance``
    [lo, hi] m from the robot's centre or ``gap`` [lo, hi] m of free space to its outline, and
    ``bearing`` [lo, hi] rad; or the ``placement`` tables in turn, trial after trial:
    :func:`_babbling_view`); then it holds random commands from ``v`` × ``w`` (or from ``commands``,
    a list of [v, w] pairs, when given) for ``hold`` s each."""
    obj = str(cfg.get("object", "recycle-bin"))
    commands = None
    if "commands" in cfg:
        commands = [[float(c) for c in pair] for pair in cfg["commands"]]
        if not commands or any(len(pair) != 2 for pair in commands):
            raise InputError(f"{src}: babbling commands must be a non-empty list of [v, w] pairs, "
                             f"got {cfg['commands']!r}")
    spec = _add_object(objects, catalogue, {"name": obj, "label": obj, "present": False}, src)
    _step_number(cfg, "trials", f"{src}: [babbling]", 10, 1, integer=True)
    _step_number(cfg, "trial_duration", f"{src}: [babbling]", 60.0, 0.0, open_lo=True)
    trials = int(cfg.get("trials", 10))
    for k in range(trials):
        steps += [{"type": "remove", "target": spec.label} if k else {"type": "wait", "duration": 0.0},
                  {"type": "teleport_robot", "region": cfg.get("region", [[-1.0, -1.0], [1.0, 1.0]])},
                  {"type": "place", "target": spec.label, "in_view": _babbling_view(cfg, k), "trial": k + 1},
                  {"type": "babble", "duration": float(cfg.get("trial_duration", 60.0)),
                   "hold": float(cfg.get("hold", 2.0)), "v": cfg.get("v", [-0.2, 0.0, 0.2]),
                   "w": cfg.get("w", [-0.4, 0.0, 0.4]), **({"commands": commands} if commands else {})}]
    return {"trials": trials, "object": obj, "hold": float(cfg.get("hold", 2.0))}


# ---------------------------------------------------------------------------------------------
# robot programme


@dataclass
class WorldView:
    """What a programme step may look at (ground truth: the programme is the experimenter)."""

    t: float
    robot: Pose
    objects: dict[str, Pose]
    rng: np.random.Generator
    #: where the robot will be when a command issued now takes effect (its commands in flight through
    #: the motor latency, :meth:`simulator.robot.CommandQueue.planned`); ``robot`` without latency.
    #: Motions steer on it: steering on ``robot`` with a latency overshoots every turn and circles
    #: every goal
    planned: Pose | None = None

    @property
    def steer(self) -> Pose:
        return self.robot if self.planned is None else self.planned


def _goto_command(robot: Pose, target: tuple[float, float], v_max: float, w_max: float,
                  tol: float) -> tuple[float, float] | None:
    dx, dy = target[0] - robot[0], target[1] - robot[1]
    dist = math.hypot(dx, dy)
    if dist < tol:
        return None
    err = float(wrap_angle(math.atan2(dy, dx) - robot[2]))
    w = min(max(2.0 * err, -w_max), w_max)
    v = v_max * max(0.0, math.cos(err)) ** 4 if abs(err) < math.pi / 4 else 0.0
    return (min(v, 1.5 * dist), w)


class Step:
    """A programme step: ``command(view)`` returns (v, w) or None once it is done."""

    def command(self, view: WorldView) -> tuple[float, float] | None:  # pragma: no cover
        raise NotImplementedError


class Wait(Step):
    def __init__(self, duration: float) -> None:
        self.duration, self.t0 = float(duration), None

    def command(self, view: WorldView) -> tuple[float, float] | None:
        if self.t0 is None:
            self.t0 = view.t
        return (0.0, 0.0) if view.t - self.t0 < self.duration - 1e-9 else None


class Spin(Step):
    """Turn in place by ``angle`` rad at ``w`` rad/s (sign of angle gives the direction)."""

    def __init__(self, angle: float, w: float) -> None:
        self.angle, self.w, self.turned, self.last = float(angle), abs(float(w)), 0.0, None

    def command(self, view: WorldView) -> tuple[float, float] | None:
        if self.last is not None:
            self.turned += abs(float(wrap_angle(view.steer[2] - self.last)))
        self.last = view.steer[2]
        left = abs(self.angle) - self.turned
        if left <= 0.01:
            return None
        return (0.0, math.copysign(min(self.w, max(0.05, 2.0 * left)), self.angle))


class Goto(Step):
    def __init__(self, waypoints: list[tuple[float, float]], v_max: float, w_max: float, tol: float = 0.08):
        self.wps, self.i, self.v_max, self.w_max, self.tol = list(waypoints), 0, v_max, w_max, tol

    def command(self, view: WorldView) -> tuple[float, float] | None:
        while self.i < len(self.wps):
            cmd = _goto_command(view.steer, self.wps[self.i], self.v_max, self.w_max, self.tol)
            if cmd is not None:
                return cmd
            self.i += 1
        return None


class Ring(Step):
    """Drive radially to the circle of ``radius`` around ``center`` (keeping the robot's bearing)."""

    def __init__(self, center: tuple[float, float], radius: float, v_max: float, w_max: float) -> None:
        self.center, self.radius, self.v_max, self.w_max = center, radius, v_max, w_max
        self.goto: Goto | None = None

    def command(self, view: WorldView) -> tuple[float, float] | None:
        if self.goto is None:
            cx, cy = self.center
            a = math.atan2(view.steer[1] - cy, view.steer[0] - cx)
            self.goto = Goto([(cx + self.radius * math.cos(a), cy + self.radius * math.sin(a))],
                             self.v_max, self.w_max)
        return self.goto.command(view)


class Circle(Step):
    """Drive a regular polygon of ``sides`` around the target object, ``laps`` times.

    A polygon rather than a circle because the laser sees only ±90°: on a true circle the object
    sits at the edge of the field of view; on a chord it is at 90° − 180°/sides at the chord's
    start, so for the first half of every chord the whole object is in view with free beams on
    both sides (the bounds that chapter 5's alignment needs).
    """

    def __init__(self, target: str, radius: float, sides: int, laps: float, ccw: bool,
                 v_max: float, w_max: float) -> None:
        self.target, self.radius, self.sides, self.laps, self.ccw = target, radius, sides, laps, ccw
        self.v_max, self.w_max = v_max, w_max
        self.goto: Goto | None = None

    def command(self, view: WorldView) -> tuple[float, float] | None:
        if self.goto is None:
            cx, cy, _ = view.objects[self.target]
            a0 = math.atan2(view.steer[1] - cy, view.steer[0] - cx)
            sgn = 1.0 if self.ccw else -1.0
            n = int(round(self.sides * self.laps)) + 1
            wps = [(cx + self.radius * math.cos(a0 + sgn * 2 * math.pi * k / self.sides),
                    cy + self.radius * math.sin(a0 + sgn * 2 * math.pi * k / self.sides)) for k in range(n)]
            self.goto = Goto(wps, self.v_max, self.w_max, tol=0.05)
        return self.goto.command(view)


class Babble(Step):
    """Random commands from ``v`` × ``w`` (or from ``commands``, [v, w] pairs) held for ``hold`` s each
    (thesis §6.5)."""

    def __init__(self, duration: float, hold: float, v: list[float], w: list[float],
                 commands: list[list[float]] | None = None) -> None:
        self.duration, self.hold = float(duration), float(hold)
        self.cmds = ([(float(a), float(b)) for a, b in commands] if commands
                     else [(float(a), float(b)) for a in v for b in w])
        self.t0: float | None = None
        self.next_t, self.cmd = -1.0, (0.0, 0.0)

    def command(self, view: WorldView) -> tuple[float, float] | None:
        if self.t0 is None:
            self.t0 = self.next_t = view.t
        if view.t - self.t0 >= self.duration - 1e-9:
            return None
        if view.t >= self.next_t - 1e-9:
            self.cmd = self.cmds[int(view.rng.integers(len(self.cmds)))]
            self.next_t += self.hold
        return self.cmd


STEP_TYPES = {"wait", "spin", "goto", "ring", "circle", "babble", "place", "remove", "move", "teleport_robot"}
EDITS = ("place", "remove", "move", "teleport_robot")
"""The instantaneous steps: edits of the world, between scans."""


# ---------------------------------------------------------------------------------------------
# the simulation


@dataclass
class Tick:
    """One recorded instant, handed to the recorder (and to tests)."""

    t_ns: int
    scan_index: int
    true_base: Pose
    believed_base: Pose
    true_laser: Pose
    ranges: np.ndarray           # (n_beams,) float32, +inf = no return
    labels: np.ndarray           # (n_beams,) int32
    cmd: tuple[float, float]     # issued at this tick
    active: tuple[float, float]  # in force at this tick (after latency)
    bumper: bool
    changed: list[Any]           # EntityState of entities that appeared or moved
    removed: list[int]           # entity ids that left
    events: list[dict[str, Any]]


class Simulation:
    """Steps a scenario scan by scan. ``run(on_tick)`` calls ``on_tick(tick)`` for every scan."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        ss = np.random.SeedSequence(sc.seed).spawn(4)
        self.noise_rng = np.random.default_rng(ss[1])
        self.loc = LocalisationError(sc.localisation, np.random.default_rng(ss[2]))
        self.prog_rng = np.random.default_rng(ss[3])
        self.laser = Laser(sc.laser)
        self.period_s = 1.0 / sc.laser.rate_hz
        self.phys = PhysicsWorld(dt=self.period_s / sc.sim.substeps)
        self.phys.add_static(sc.walls + sc.furniture)
        self.phys.add_robot(sc.robot, sc.robot_start)
        self.queue = CommandQueue(sc.robot)
        self.mount: Pose = (sc.laser.mount_x, sc.laser.mount_y, sc.laser.mount_theta)
        self.static_shapes = Shapes.concat([Shapes.from_parts(sc.walls + sc.furniture, (0, 0, 0), STATIC_ID)])
        self.by_label = {o.label: o for o in sc.objects}
        self.present: dict[int, ObjectSpec] = {}
        self.sent: dict[int, Pose] = {}
        self.unseen: dict[int, int] = {}
        self._local: dict[int, Shapes] = {}                   # body-frame shapes per object
        self._placed: dict[int, tuple[Pose, Shapes]] = {}     # last pose and map-frame shapes
        self._ped_state: list[tuple[bool, Pose, np.ndarray]] = []
        self._ped_t = -1.0
        self.pending: list[dict[str, Any]] = []
        self.ped_ids = [len(sc.objects) + 1 + k for k in range(len(sc.pedestrians))]
        self.ped_active: set[int] = set()
        #: pedestrian id -> (t s, m from the robot's centre to the body's) when its legs first touched the
        #: robot: pedestrians walk their routes whatever is in the way (a function of time), so a route
        #: across the robot's path walks through it, and the log then holds legs at range_min
        self.pedestrian_contacts: dict[int, tuple[float, float]] = {}
        self._robot_parts = sc.robot.parts()
        self._robot_outline = parts_sample_points(self._robot_parts, step=0.005)
        self._robot_reach = float(np.linalg.norm(self._robot_outline, axis=1).max())
        self.step_i = 0
        self.current: Step | None = None
        self.settling = False            # current is the stop after a motion (motor latency)
        self.changed: list[Any] = []
        self.removed: list[int] = []
        self.events: list[dict[str, Any]] = []
        for o in sc.objects:
            if o.present:
                self._place(o, o.pose)
        for eid in (ROBOT_ID, *self.present):
            problem = self._overlap(eid)
            if problem:
                raise InputError(f"{sc.source}: at the start {problem}: the physics would push them apart at once "
                                 "(an impossible jump in the log); move one of them")

    def _overlap(self, eid: int) -> str | None:
        """What the robot (``ROBOT_ID``) or object ``eid`` overlaps by more than :data:`OVERLAP_M`, or
        None."""
        hits = self.phys.overlaps(eid, OVERLAP_M)
        if not hits:
            return None
        other, depth = max(hits.items(), key=lambda kv: kv[1])

        def name(e: int) -> str:
            if e == ROBOT_ID:
                return "the robot"
            if e == STATIC_ID:
                return "a wall or furniture"
            return f"object {self.present[e].label!r}"

        return f"{name(eid)} overlaps {name(other)} by {100 * depth:.1f} cm"

    # world edits ------------------------------------------------------------------------------

    def _place(self, o: ObjectSpec, pose: Pose) -> None:
        if o.entity_id in self.present:
            self.phys.set_pose(o.entity_id, pose)
        else:
            self.phys.add_object(o.entity_id, list(o.model.parts), o.model.mass, o.model.friction, pose)
            self.present[o.entity_id] = o
            self._local[o.entity_id] = o.model.shapes((0.0, 0.0, 0.0), o.entity_id)
        self.sent.pop(o.entity_id, None)
        self.unseen[o.entity_id] = 0

    def _remove(self, o: ObjectSpec) -> None:
        if o.entity_id in self.present:
            self.phys.remove_object(o.entity_id)
            del self.present[o.entity_id]
            self._placed.pop(o.entity_id, None)
            self.sent.pop(o.entity_id, None)
            self.removed.append(o.entity_id)

    def _free_spot(self, pose: Pose, radius: float, robot_clearance: float = 0.35) -> bool:
        """No wall, furniture, present object or the robot within ``radius`` + margin of ``pose``
        (``robot_clearance``: free space kept between the object's and the robot's bounding circles)."""
        p = np.array(pose[:2])
        sh = self.static_shapes
        if len(sh.seg_a):
            ab = sh.seg_b - sh.seg_a
            t = np.clip(np.einsum("ij,ij->i", p - sh.seg_a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12),
                        0, 1)
            if np.min(np.linalg.norm(sh.seg_a + t[:, None] * ab - p, axis=1)) < radius + 0.15:
                return False
        rx, ry, _ = self.phys.robot_pose()
        if math.hypot(rx - p[0], ry - p[1]) < radius + self.sc.robot.radius + robot_clearance:
            return False
        for eid, o in self.present.items():
            q = self.phys.pose(eid)
            if math.hypot(q[0] - p[0], q[1] - p[1]) < radius + o.model.radius + 0.1:
                return False
        return True

    @staticmethod
    def _outline(o: ObjectSpec) -> np.ndarray:
        """(k, 2) the object's outline in its own frame, sampled every 5 mm (babbling placements)."""
        pts = []
        for part in o.model.parts:
            if part.kind == "circle":
                n = max(8, int(math.ceil(2 * math.pi * part.radius / 0.005)))
                a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
                pts.append(part.center + part.radius * np.column_stack([np.cos(a), np.sin(a)]))
            else:
                v = np.asarray(part.verts)
                ends = np.roll(v, -1, axis=0) if part.kind == "poly" else v[1:]
                for a, b in zip(v[: len(ends)], ends):
                    n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / 0.005)))
                    f = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
                    pts.append(a + f * (b - a))
        return np.vstack(pts)

    def _robot_gap(self, o: ObjectSpec, pose: Pose, outline: np.ndarray | None = None) -> float:
        """Free space (m) between the object at ``pose`` and the robot's outline (disc and bumper);
        negative when they overlap (babbling only). ``outline``: the object's :meth:`_outline`, when
        the caller tries many poses of one object."""
        rp = self.sc.robot
        rx, ry, rth = self.phys.robot_pose()
        c, sn = math.cos(pose[2]), math.sin(pose[2])
        u = self._outline(o) if outline is None else outline
        p = np.column_stack([c * u[:, 0] - sn * u[:, 1] + pose[0] - rx, sn * u[:, 0] + c * u[:, 1] + pose[1] - ry])
        cr, sr = math.cos(rth), math.sin(rth)
        q = np.column_stack([cr * p[:, 0] + sr * p[:, 1], -sr * p[:, 0] + cr * p[:, 1]])  # robot frame
        disc = np.hypot(q[:, 0], q[:, 1]) - rp.radius
        x0, x1 = rp.bumper_x - 0.5 * rp.bumper_depth, rp.bumper_front
        hw = 0.5 * rp.bumper_width
        dx = np.maximum(np.maximum(x0 - q[:, 0], q[:, 0] - x1), 0.0)
        dy = np.maximum(np.abs(q[:, 1]) - hw, 0.0)
        inside = (q[:, 0] >= x0) & (q[:, 0] <= x1) & (np.abs(q[:, 1]) <= hw)
        box = np.where(inside, -1.0, np.hypot(dx, dy))
        gap = float(min(disc.min(), box.min()))
        # the outline can lie wholly outside the robot because it encloses it (a box over the robot):
        # overlap too, at least the robot's radius deep
        centre = np.array([c * (rx - pose[0]) + sn * (ry - pose[1]), -sn * (rx - pose[0]) + c * (ry - pose[1])])
        if any(part_contains(part, centre) for part in o.model.parts):
            gap = min(gap, -float(np.hypot(q[:, 0], q[:, 1]).min()) - rp.radius)
        return gap

    def _gap_spot(self, o: ObjectSpec, gap: list[float], bearing: list[float]) -> Pose:
        """Babbling placement (thesis §6.5, the experimenter puts the object in view): a bearing and a
        heading at random, then the object slid out along the ray from the robot's centre until
        ``gap`` (a random draw in [lo, hi] m) separates it from the robot's disc and bumper."""
        rx, ry, rth = self.phys.robot_pose()
        outline = self._outline(o)
        for _ in range(200):
            g, b = self.prog_rng.uniform(*map(float, gap)), self.prog_rng.uniform(*map(float, bearing))
            th = float(self.prog_rng.uniform(-np.pi, np.pi))
            for r in np.arange(0.0, 4.0, 0.002):
                pose = (rx + r * math.cos(rth + b), ry + r * math.sin(rth + b), th)
                if self._robot_gap(o, pose, outline) >= g:
                    break
            if self._free_spot(pose, o.model.radius, robot_clearance=-math.inf):
                return pose
        raise InputError(f"{self.sc.source}: found no free spot in view for {o.label}")

    def _edit(self, s: dict[str, Any], t: float) -> bool:
        """Apply an instantaneous step; False when it must wait (``move ... unseen``)."""
        kind = s["type"]
        if kind == "teleport_robot":
            for _ in range(200 if "region" in s else 1):
                if "pose" in s:
                    pose = _pose(s["pose"], "teleport_robot")
                else:
                    (x0, y0), (x1, y1) = s["region"]
                    pose = (float(self.prog_rng.uniform(x0, x1)), float(self.prog_rng.uniform(y0, y1)),
                            float(self.prog_rng.uniform(-np.pi, np.pi)))
                self.phys.set_robot_pose(pose)
                problem = self._overlap(ROBOT_ID)
                if problem is None:
                    break
            else:
                where = "at " + ", ".join(f"{v:g}" for v in pose) if "pose" in s else "anywhere in its region"
                raise InputError(f"{self.sc.source}: teleport_robot at {t:.2f} s: set down {where}, {problem}")
            self.queue.stop(int(round(t * NS_PER_S)))     # the commands in flight do not follow it
            self.events.append({"event": "teleport_robot", "pose": list(pose)})
            return True
        o = self.by_label[s["target"]]
        if kind == "remove":
            self._remove(o)
            self.events.append({"event": "remove", "entity_id": o.entity_id, "label": o.label})
            return True
        if kind == "move" and s.get("unseen", False) and self.unseen.get(o.entity_id, 0) < self.sc.sim.unseen_scans:
            return False
        if "in_view" in s and "gap" in s["in_view"]:
            pose = self._gap_spot(o, s["in_view"]["gap"], s["in_view"]["bearing"])
        elif "in_view" in s:
            d_lo, d_hi = s["in_view"]["distance"]
            b_lo, b_hi = s["in_view"]["bearing"]
            rx, ry, rth = self.phys.robot_pose()
            for _ in range(200):
                d, b = self.prog_rng.uniform(d_lo, d_hi), self.prog_rng.uniform(b_lo, b_hi)
                pose = (rx + d * math.cos(rth + b), ry + d * math.sin(rth + b),
                        float(self.prog_rng.uniform(-np.pi, np.pi)))
                if self._free_spot(pose, o.model.radius):
                    break
            else:
                raise InputError(f"{self.sc.source}: found no free spot in view for {o.label}")
        else:
            pose = _pose(s["pose"], f"step {kind}")
        self._place(o, pose)
        problem = self._overlap(o.entity_id)
        if problem:
            raise InputError(f"{self.sc.source}: {kind} {o.label!r} at {t:.2f} s: set down at "
                             f"{', '.join(f'{v:.3g}' for v in pose)}, {problem}")
        ev = {"event": kind, "entity_id": o.entity_id, "label": o.label, "pose": list(pose)}
        ev.update({k: s[k] for k in ("trial", "observation") if k in s})
        self.events.append(ev)
        return True

    def _make_step(self, s: dict[str, Any]) -> Step:
        rp = self.sc.robot
        kind = s["type"]
        if kind == "wait":
            return Wait(s.get("duration", 0.0))
        if kind == "spin":
            return Spin(s.get("angle", 2 * math.pi), s.get("w", rp.w_max))
        if kind == "goto":
            return Goto([tuple(map(float, w[:2])) for w in s["waypoints"]], rp.v_max, rp.w_max)
        if kind == "ring":
            return Ring(tuple(map(float, s["center"])), float(s["radius"]), rp.v_max, rp.w_max)
        if kind == "circle":
            return Circle(s["target"], float(s.get("radius", 1.25)), int(s.get("sides", 8)),
                          float(s.get("laps", 1.0)), bool(s.get("ccw", True)), rp.v_max, rp.w_max)
        if kind == "babble":
            return Babble(s["duration"], s.get("hold", 2.0), s.get("v", [-0.2, 0, 0.2]), s.get("w", [-0.4, 0, 0.4]),
                          s.get("commands"))
        raise InputError(f"{self.sc.source}: step type {kind!r} is not a motion")

    def _programme(self, view: WorldView) -> tuple[tuple[float, float], bool]:
        """The command for this tick, and whether the programme has finished."""
        steps = self.sc.steps
        while True:
            if self.current is None:
                # pending `move ... unseen` edits do not block the programme
                self.pending = [s for s in self.pending if not self._edit(s, view.t)]
                if self.step_i >= len(steps):
                    return (0.0, 0.0), True
                s = steps[self.step_i]
                if s["type"] in EDITS:
                    if not self._edit(s, view.t):
                        self.pending.append(s)
                    self.step_i += 1
                    view = self._view(view.t)
                    continue
                self.current = self._make_step(s)
            cmd = self.current.command(view)
            if cmd is not None:
                self.pending = [s for s in self.pending if not self._edit(s, view.t)]
                return cmd, False
            settled, self.current = self.settling, None
            self.settling = False
            if settled:
                continue
            self.step_i += 1
            # a motion steers on the pose its commands will have taken the robot to; before an edit
            # or the programme's end the robot stands still until they have played out, so that the
            # edit sees (and the log holds) the whole motion
            if self.queue.latency_ns > 0 and (self.step_i >= len(steps) or steps[self.step_i]["type"] in EDITS):
                self.current, self.settling = Wait(self.queue.latency_ns / NS_PER_S), True

    def _view(self, t: float) -> WorldView:
        robot = self.phys.robot_pose()
        return WorldView(t, robot, {o.label: self.phys.pose(eid) for eid, o in self.present.items()},
                         self.prog_rng, self.queue.planned(robot, int(round(t * NS_PER_S))))

    # sensing ----------------------------------------------------------------------------------

    def _pedestrian_states(self, t: float) -> list[tuple[bool, Pose, np.ndarray]]:
        if not self._ped_state or self._ped_t != t:
            self._ped_state = [ped.state(t) for ped in self.sc.pedestrians]
            self._ped_t = t
        return self._ped_state

    def shapes(self, t: float) -> Shapes:
        """Everything the laser can hit at time ``t`` s, in the map frame."""
        parts = [self.static_shapes]
        for eid in self.present:
            pose = self.phys.pose(eid)
            cached = self._placed.get(eid)
            if cached is None or cached[0] != pose:   # objects at rest keep their shapes
                cached = (pose, moved(self._local[eid], pose))
                self._placed[eid] = cached
            parts.append(cached[1])
        legs = [(eid, st[2]) for eid, st in zip(self.ped_ids, self._pedestrian_states(t)) if st[0]]
        if legs:
            c = np.concatenate([lg for _, lg in legs])
            z2 = np.zeros((0, 2))
            parts.append(Shapes(z2, z2, np.zeros(0, np.int32), c,
                                np.full(len(c), self.sc.pedestrian_params.leg_radius),
                                np.repeat(np.array([eid for eid, _ in legs], np.int32), 2)))
        return Shapes.concat(parts)

    def _check_pedestrians(self, t: float, base: Pose) -> None:
        """Note in :attr:`pedestrian_contacts` each pedestrian whose leg first overlaps the robot's disc
        or bumper at ``t`` (``base`` the robot's true pose)."""
        r_leg = self.sc.pedestrian_params.leg_radius
        c, s_ = math.cos(base[2]), math.sin(base[2])
        for eid, (active, body, legs) in zip(self.ped_ids, self._pedestrian_states(t)):
            if not active or eid in self.pedestrian_contacts or \
                    math.hypot(body[0] - base[0], body[1] - base[1]) > self._robot_reach + 1.0:  # legs within 1 m
                continue
            d = np.asarray(legs, dtype=np.float64).reshape(-1, 2) - np.array(base[:2])
            local = np.c_[c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1]]    # in the robot's frame
            local = local[np.linalg.norm(local, axis=1) <= self._robot_reach + r_leg]
            if not len(local):
                continue
            gap = np.linalg.norm(local[:, None, :] - self._robot_outline[None], axis=2).min()
            if gap < r_leg or any(part_contains(part, p) for p in local for part in self._robot_parts):
                self.pedestrian_contacts[eid] = (t, float(math.hypot(body[0] - base[0], body[1] - base[1])))

    def _entity_updates(self, t: float) -> None:
        from .record import EntityState

        eps = self.sc.sim.move_epsilon
        for eid, o in self.present.items():
            pose = self.phys.pose(eid)
            last = self.sent.get(eid)
            if last is None or math.hypot(pose[0] - last[0], pose[1] - last[1]) > eps or \
                    abs(float(wrap_angle(pose[2] - last[2]))) > eps:
                self.changed.append(EntityState(eid, "object", o.label, pose, outline=o.model.outline()))
                self.sent[eid] = pose
        for eid, ped, (active, body, legs) in zip(self.ped_ids, self.sc.pedestrians,
                                                  self._pedestrian_states(t)):
            if active:
                self.changed.append(EntityState(eid, "pedestrian", f"pedestrian-{eid}", tuple(map(float, body)),
                                                legs=np.asarray(legs), leg_radius=ped.params.leg_radius))
                self.ped_active.add(eid)
            elif eid in self.ped_active:
                self.ped_active.discard(eid)
                self.removed.append(eid)

    def run(self, on_tick: Callable[[Tick], None], progress: Callable[[float], None] | None = None) -> int:
        """Simulate until the duration or the programme's end; returns the number of scans."""
        sc = self.sc
        n_max = int(math.floor(sc.duration * sc.laser.rate_hz + 1e-9))
        k = 0
        for k in range(n_max):
            t_ns = int(round(k * NS_PER_S / sc.laser.rate_hz))
            t = t_ns / NS_PER_S
            view = self._view(t)
            cmd, done = self._programme(view)
            if done:
                break
            cmd = self.queue.push(t_ns, *cmd)
            true_base = self.phys.robot_pose()
            true_laser = compose(true_base, self.mount)
            ranges, labels, _ = self.laser.scan(true_laser, self.shapes(t), self.noise_rng)
            for eid in self.present:
                hit = bool(np.any(labels == eid))
                self.unseen[eid] = 0 if hit else self.unseen.get(eid, 0) + 1
            self._entity_updates(t)
            if self.sc.pedestrians:
                self._check_pedestrians(t, true_base)
            believed = self.loc.believed(true_base)
            active = self.queue.active(t_ns)
            tick = Tick(t_ns, k, true_base, believed, true_laser, ranges, labels, cmd, active,
                        self.phys.bumper_pressed(), self.changed, self.removed, self.events)
            on_tick(tick)
            self.changed, self.removed, self.events = [], [], []
            # advance to the next scan: the physics integrates the active command over the period,
            # re-reading the latency queue at every substep
            dt_sub = self.period_s / sc.sim.substeps
            for j in range(sc.sim.substeps):
                self.phys.set_robot_velocity(*self.queue.active(t_ns + int(round(j * dt_sub * NS_PER_S))))
                self.phys.step(1)
            self.loc.step(self.period_s)
            if progress is not None and k % 120 == 0:
                progress(t)
        else:
            k = n_max
        return k


def simulate(name_or_path: str, seed: int, out: str | Path, *, duration: float | None = None,
             force: bool = False, progress: Callable[[float], None] | None = None,
             overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Simulate a scenario and record its MCAP log at ``out`` (atomically). Returns a summary.
    ``overrides``: see :func:`load_scenario`; the log's metadata records them (``overrides``) and the
    parameters in effect (``params``)."""
    from stages.artifacts import OPAL_VERSION, atomic_path, check_destination, check_distinct
    from .record import LogWriter

    sc = load_scenario(name_or_path, seed=seed, duration=duration, overrides=overrides)
    check_distinct([out], [scenario_path(name_or_path)])
    dest = check_destination(out, force)
    sim = Simulation(sc)
    lp = sc.laser
    meta = {"scenario": sc.name, "scenario_file": Path(sc.source).name, "seed": str(sc.seed),
            "opal_version": OPAL_VERSION, "params": sc.params(), "overrides": overrides or {},
            "entities": [{"entity_id": o.entity_id, "label": o.label, "name": o.model.name, "kind": "object"}
                         for o in sc.objects]
            + [{"entity_id": eid, "label": f"pedestrian-{eid}", "name": "pedestrian", "kind": "pedestrian"}
               for eid in sim.ped_ids]}
    counts = {"scans": 0, "events": 0}
    with atomic_path(dest) as tmp:
        with LogWriter(tmp, laser_meta={"range_min": lp.range_min, "range_max": lp.range_max},
                       metadata=meta) as log:
            def on_tick(tk: Tick) -> None:
                log.tf(tk.t_ns, tk.believed_base, sim.mount)
                log.truth(tk.t_ns, tk.true_base)
                log.scan(tk.t_ns, lp.angle_min, lp.angle_max, tk.ranges, tk.labels)
                log.entities(tk.t_ns, tk.changed, tk.removed)
                log.command(tk.t_ns, *tk.cmd, *tk.active)
                log.bumper(tk.t_ns, tk.bumper)
                for ev in tk.events:
                    log.event(tk.t_ns, ev)
                counts["scans"] += 1
                counts["events"] += len(tk.events)

            sim.run(on_tick, progress)
            if not counts["scans"]:
                raise InputError(f"{sc.source}: the robot programme ends before the first scan (its steps take "
                                 "no time): the log would hold no scan")
    return {"path": str(dest), "scenario": sc.name, "seed": sc.seed, "scans": counts["scans"],
            "simulated_s": counts["scans"] / lp.rate_hz, "objects": len(sc.objects),
            "object_models": len({o.model.name for o in sc.objects}),
            "pedestrians": len(sc.pedestrians), "events": counts["events"],
            "pedestrian_contacts": {f"pedestrian-{eid}": tr for eid, tr in sorted(sim.pedestrian_contacts.items())}}
