"""Scenarios: every built-in scenario loads, simulates deterministically, and its log agrees with
the ground-truth geometry."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from simulator.geometry import compose
from simulator.raycast import cast
from simulator.scenario import SCENARIO_DIR, Simulation, list_scenarios, load_scenario, simulate
from stages.errors import InputError, OutputError, ParameterError


def _messages(path: Path) -> list[tuple[str, int, str]]:
    with path.open("rb") as fh:
        r = make_reader(fh)
        return [(ch.topic, m.log_time, hashlib.sha1(m.data).hexdigest()) for _, ch, m in r.iter_messages()]


def test_builtin_scenarios_listed():
    assert {"discovery", "circling", "babbling", "tasks"} <= set(list_scenarios())


@pytest.mark.parametrize("name", ["discovery", "circling", "babbling", "tasks"])
def test_every_scenario_is_deterministic(name: str, tmp_path: Path):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    simulate(name, 3, a, duration=8.0)
    simulate(name, 3, b, duration=8.0)
    simulate(name, 4, c, duration=8.0)
    ma, mb, mc = _messages(a), _messages(b), _messages(c)
    assert len(ma) > 8 * 12 * 5
    assert ma == mb
    assert ma != mc  # a different seed gives different noise


def test_log_schemas_are_foxglove(discovery_log: Path):
    with discovery_log.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert schemas["/scan"] == "foxglove.LaserScan"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/ground_truth/objects"] == "foxglove.SceneUpdate"
    assert schemas["/ground_truth/robot"] == "foxglove.PoseInFrame"
    assert schemas["/ground_truth/beam_labels"] == "opal.BeamLabels"
    with discovery_log.open("rb") as fh:
        md = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert md["opal"]["scenario"] == "discovery" and md["opal"]["seed"] == "1"


def test_ranges_agree_with_ground_truth_geometry():
    """Every beam's range is the exact ray-cast distance to what its label names, within noise."""
    sc = load_scenario("discovery", seed=2, duration=60.0)
    sim = Simulation(sc)
    worst, checked, hits = 0.0, 0, {0: 0, "entity": 0}

    def on_tick(tk) -> None:
        nonlocal worst, checked
        if tk.scan_index % 24:
            return
        shapes = sim.shapes(tk.t_ns / 1e9)
        angles = sc.laser.angles + tk.true_laser[2]
        dist, ids = cast(np.array(tk.true_laser[:2]), angles, shapes, sc.laser.range_max)
        ok = np.isfinite(tk.ranges)
        assert np.array_equal(tk.labels[ok], ids[ok])       # the label names the entity hit
        assert np.all(tk.labels[~ok] == -1)
        err = np.abs(tk.ranges[ok] - dist[ok])
        worst = max(worst, float(err.max()))
        checked += int(ok.sum())
        hits[0] += int(np.sum(tk.labels == 0))
        hits["entity"] += int(np.sum(tk.labels > 0))

    sim.run(on_tick)
    # 0.005 m Gaussian noise plus 0.005 m quantisation: 6 sigma + half a quantum
    assert worst < 6 * sc.laser.noise_sigma + sc.laser.quantum / 2
    assert checked > 3_000 and hits["entity"] > 100


def test_object_moved_while_unseen(tmp_path: Path):
    sc = load_scenario("discovery", seed=1)
    sim = Simulation(sc)
    moved = []

    def on_tick(tk) -> None:
        for ev in tk.events:
            if ev["event"] == "move":
                moved.append((tk.t_ns, ev))
                eid = ev["entity_id"]
                assert not np.any(tk.labels == eid)

    sim.run(on_tick)
    assert len(moved) == 1 and moved[0][1]["label"] == "garbage-can"


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(InputError, match="unknown scenario 'nope'; valid: babbling, circling"):
        load_scenario("nope")


@pytest.mark.parametrize("extra, why", [
    ('[lasr]\nn_beams = 3\n', "unknown table or key lasr; a scenario has babbling, circling, furniture"),
    ('bogus_key = 3\n', "unknown table or key bogus_key;"),
    ('[scenario]\nname = "x"\nduraton = 5\n', "[scenario]: unknown key duraton; valid: description, duration, name, "
                                                "robot_start"),
    ('[[wall]]\npoints = [[0, 0], [1, 0]]\nclose = true\n', "[[wall]] 1: unknown key close; valid: closed, points"),
    ('[[step]]\ntype = "spin"\nangel = 1\n', "step 1 (spin): unknown key angel; valid: angle, w"),
    ('[babbling]\ntrials = 2\n[[babbling.placement]]\ngap = [0.1, 0.2]\nbaring = [0, 1]\n',
     "[[babbling.placement]] 1: unknown key baring; valid: bearing, distance, gap"),
])
def test_a_scenario_with_an_unknown_table_or_key_is_refused(extra, why, tmp_path: Path):
    """A typo would otherwise leave the default in force without a word ([lasr] n_beams = 3 gave 181 beams)."""
    p = tmp_path / "typo.toml"
    p.write_text(extra + '[[step]]\ntype = "wait"\nduration = 1\n' * ("step" not in extra))
    with pytest.raises(InputError) as err:
        load_scenario(str(p))
    assert str(err.value).startswith(f"{p}: {why}")


@pytest.mark.parametrize("extra, why", [
    ('[[step]]\ntype = "babble"\nduration = 10.0\nv = []\n', "step 1 (babble): v must be a non-empty list of numbers"),
    ('[[step]]\ntype = "spin"\nangle = "x"\n', "step 1 (spin): angle must be a number"),
    ('[[step]]\ntype = "goto"\nwaypoints = [[1.0]]\n', "step 1 (goto): waypoints must be a list of at least 1 [x, y]"),
    ('[[step]]\ntype = "teleport_robot"\nregion = [[5, 5], [1, 1]]\n',
     "step 1 (teleport_robot): region must be [[xmin, ymin], [xmax, ymax]] with xmin < xmax"),
    ('[[step]]\ntype = "ring"\ncenter = [0, 0]\nradius = -1\n', "step 1 (ring): radius must be a number above 0"),
    ('[[step]]\ntype = "babble"\nduration = 10.0\nhold = "x"\n', "step 1 (babble): hold must be a number above 0"),
    ('[circling]\nobjects = ["recycle-bin"]\nsides = 0\n', "[circling]: sides must be an integer at least 3"),
    ('[circling]\nobjects = ["recycle-bin"]\nobservations = -1\n', "[circling]: observations must be an integer"),
    ('[babbling]\ntrials = -2\n', "[babbling]: trials must be an integer at least 1"),
    # from a review of the simulator: these crashed with a traceback when the step came, or were read
    # as something else
    ('[[object]]\nname = "dell-box"\n[[step]]\ntype = "place"\ntarget = "dell-box"\n'
     'in_view = {distance = [1.0], bearing = [0, 1]}\n',
     "step 1 (place): in_view: distance must be [lo, hi] with lo <= hi"),
    ('[[object]]\nname = "dell-box"\n[[step]]\ntype = "place"\ntarget = "dell-box"\n'
     'in_view = {distance = [1.0, 2.0], bearing = [0.1, -0.1]}\n', "step 1 (place): in_view: bearing must be [lo, hi]"),
    ('[[object]]\nname = "dell-box"\n[[step]]\ntype = "place"\ntarget = "dell-box"\n',
     "step 1 (place): needs a pose [x, y, theta] or an in_view table"),
    ('[[object]]\nname = "dell-box"\n[[step]]\ntype = "remove"\n', "step 1 (remove): needs a target"),
    ('[[object]]\nname = "dell-box"\n[[step]]\ntype = "move"\ntarget = "dell-box"\npose = [1, 1, 0]\nunseen = "yes"\n',
     "step 1 (move): unseen must be true or false, got 'yes'"),
    ('[[wall]]\npoints = [[0, 0], [1, 0], [1, 1]]\nclosed = "false"\n[[step]]\ntype = "wait"\nduration = 1\n',
     "[[wall]]: closed must be true or false, got 'false'"),
    ('[[object]]\nname = "dell-box"\npresent = "false"\n[[step]]\ntype = "wait"\nduration = 1\n',
     "object 'dell-box': present must be true or false, got 'false'"),
    ('[[furniture]]\npoly = [[0, 0], [2, 0], [2, 1], [1.5, 1], [1.5, 0.3], [0.5, 0.3], [0.5, 1], [0, 1]]\n'
     '[[step]]\ntype = "wait"\nduration = 1\n',
     "[[furniture]] 1: polygon is not convex (vertex 5 turns the wrong way)"),
    ('[[pedestrian]]\nwaypoints = [[-2, 1, 1], [1, 1, 1], [1, 2, 1], [-2, 2, 1]]\n'
     '[[step]]\ntype = "wait"\nduration = 1\n',
     "[[pedestrian]] 1: waypoints must be [x, y, speed, dwell] lists"),
    ('[[pedestrian]]\nwaypoints = [[-2, 1, -1, 0], [1, 1, 1, 0]]\n[[step]]\ntype = "wait"\nduration = 1\n',
     "[[pedestrian]] 1: waypoint 0: speed -1.0 m/s is outside"),
    ('[circling]\nobjects = ["nope"]\n', "[circling]: objects must name catalogue objects, got 'nope'; catalogue: "),
    ('[laser]\nrate_hz = 1.0\n[sim]\nsubsteps = 1\n[[step]]\ntype = "wait"\nduration = 5\n',
     "[sim] substeps = 1 at [laser] rate_hz = 1 gives physics steps of 1 s, in which the robot moves up to 0.313 m"),
])
def test_a_step_value_its_motion_cannot_use_is_refused_at_load(extra, why, tmp_path: Path):
    """Step values were read when the step started: a short --duration hid them, a longer one ended in
    a ZeroDivisionError, IndexError or ValueError traceback (sides = 0, waypoints = [[1.0]], v = [])."""
    p = tmp_path / "bad.toml"
    p.write_text('[[wall]]\npoints = [[-3, -3], [3, -3], [3, 3], [-3, 3]]\nclosed = true\n' + extra)
    with pytest.raises(InputError) as err:
        load_scenario(str(p))
    assert str(err.value).startswith(f"{p}: {why}"), str(err.value)


def test_a_programme_that_takes_no_time_writes_no_log(tmp_path: Path):
    p = _scenario(tmp_path, '[[step]]\ntype = "wait"\nduration = 0.0\n')
    with pytest.raises(InputError, match=r"s.toml: the robot programme ends before the first scan"):
        simulate(str(p), 1, tmp_path / "z.mcap")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.toml"]


def test_bad_scenario_file(tmp_path: Path):
    p = tmp_path / "bad.toml"
    p.write_text('[scenario]\nname = "x"\n[[step]]\ntype = "dance"\n')
    with pytest.raises(InputError, match="unknown type 'dance'"):
        load_scenario(str(p))
    p.write_text('[scenario]\nduration = -1\n')
    with pytest.raises(ParameterError, match="duration must be positive"):
        load_scenario(str(p))
    p.write_text('[scenario]\nduration = inf\n')         # TOML has inf and nan
    with pytest.raises(InputError, match="bad.toml: scenario.duration = inf: every number in a scenario must be"):
        load_scenario(str(p))
    p.write_text('[scenario]\nduration = 2e6\n')
    with pytest.raises(ParameterError, match="bad.toml: duration must be positive and at most 1e.06 s, got 2000000.0"):
        load_scenario(str(p))
    # the file's own duration is checked even when --duration stands in for it (R19: exit 0)
    p.write_text('[scenario]\nduration = -10.0\n[[step]]\ntype = "wait"\nduration = 1\n')
    with pytest.raises(ParameterError, match="bad.toml: duration must be positive and at most 1e.06 s, got -10.0"):
        load_scenario(str(p), duration=3.0)
    p.write_text('[scenario]\nduration = "long"\n[[step]]\ntype = "wait"\nduration = 1\n')
    for d in (None, 5.0):
        with pytest.raises(InputError, match="bad.toml: scenario.duration = 'long' must be a number"):
            load_scenario(str(p), duration=d)
    p.write_text('[scenario]\nduration = 0.01\n[[step]]\ntype = "wait"\nduration = 1\n')
    with pytest.raises(ParameterError, match=r"bad.toml: duration 0.01 s is shorter than one scan period"):
        load_scenario(str(p), duration=3.0)
    for d in (math.nan, math.inf, 0.0, 1e308):
        with pytest.raises(ParameterError, match="--duration must be positive and at most 1e.06 s"):
            load_scenario("babbling", duration=d)
    hz = load_scenario("babbling").laser.rate_hz
    with pytest.raises(ParameterError, match=rf"--duration 0.01 s is shorter than one scan period \({1 / hz:g} s at "
                                             rf"{hz:g} Hz\): the log would hold no scan"):
        load_scenario("babbling", duration=0.01)
    assert load_scenario("babbling", duration=1 / hz).duration == 1 / hz       # one scan
    tasks = (SCENARIO_DIR / "tasks.toml").read_text()
    bad = {"robot_start = [nan, 0.0, 0.7854]": r"scenario.robot_start\[0\] = nan: every number in a scenario must",
           '[[step]]\ntype = "spin"\nangle = nan': r"step\[\d+\].angle = nan: every number in a scenario must",
           '[[step]]\ntype = "wait"\nduration = -1.0': r"step\[\d+\].duration = -1.0: a step's duration \(s\)"}
    for edit, message in bad.items():
        p.write_text(tasks.replace("robot_start = [0.0, 0.0, 0.7854]", edit) if edit.startswith("robot_start")
                     else tasks + "\n" + edit + "\n")
        with pytest.raises(InputError, match=message):
            load_scenario(str(p))
    p.write_text('[laser]\nrange_max = -3.0\n')
    with pytest.raises(ParameterError, match="range_max"):
        load_scenario(str(p))
    for seed in (-1, 1.5, "2"):       # numpy's SeedSequence takes non-negative integers only
        with pytest.raises(ParameterError, match="seed must be a non-negative integer"):
            load_scenario("tasks", seed=seed)  # type: ignore[arg-type]


def test_simulate_refuses_to_overwrite(tmp_path: Path):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"earlier result")
    with pytest.raises(OutputError, match="already exists"):
        simulate("tasks", 1, out, duration=1.0)
    assert out.read_bytes() == b"earlier result"
    simulate("tasks", 1, out, duration=1.0, force=True)
    assert out.read_bytes()[:5] == b"\x89MCAP"


def test_failed_simulation_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    out = tmp_path / "x.mcap"

    def boom(self, *a, **k):
        raise RuntimeError("crash mid-run")

    monkeypatch.setattr(Simulation, "run", boom)
    with pytest.raises(RuntimeError):
        simulate("tasks", 1, out, duration=1.0)
    assert list(tmp_path.iterdir()) == []


def test_circling_covers_every_object_five_times():
    sc = load_scenario("circling", seed=1)
    circles = [s for s in sc.steps if s["type"] == "circle"]
    assert len(circles) == 50
    names = [sc.objects[[o.label for o in sc.objects].index(s["target"])].model.name for s in circles]
    assert all(names.count(n) == 5 for n in set(names)) and len(set(names)) == 10


def test_laser_pose_is_mount_composed():
    sc = load_scenario("tasks", seed=1, duration=1.0)
    sim = Simulation(sc)
    got = []
    sim.run(lambda tk: got.append(tk))
    tk = got[0]
    assert np.allclose(tk.true_laser, compose(tk.true_base, sim.mount))


@pytest.mark.parametrize("name", ["discovery", "circling", "babbling", "tasks"])
def test_robot_starts_where_the_scenario_says(name: str):
    sc = load_scenario(name, seed=1, duration=0.2)
    got = []
    Simulation(sc).run(lambda tk: got.append(tk))
    assert np.allclose(got[0].true_base, sc.robot_start, atol=1e-6)
    assert np.isfinite(got[0].ranges).mean() > 0.5  # it sees its room, not the inside of a wall


def _pushes_and_moves(name: str) -> tuple[dict[int, list[float]], float, list[tuple[int, int]]]:
    """Run scenario ``name`` (seed 1): where each object was last put (place or move), the farthest
    any present object got from there (m), and per move the beams on the moved object in the scan
    before it and in the scan of the move."""
    import math

    sim = Simulation(load_scenario(name, seed=1))
    put: dict[int, list[float]] = {}
    seen_before: dict[int, int] = {}      # entity -> beams on it in the previous scan
    moves: list[tuple[int, int]] = []
    worst = 0.0

    def on_tick(tk) -> None:
        nonlocal worst
        for ev in tk.events:
            if ev["event"] in ("place", "move"):
                put[ev["entity_id"]] = ev["pose"]
            if ev["event"] == "move":
                moves.append((seen_before.get(ev["entity_id"], 0), int(np.sum(tk.labels == ev["entity_id"]))))
        seen_before.clear()
        seen_before.update(zip(*(a.tolist() for a in np.unique(tk.labels, return_counts=True))))
        for eid in sim.present:
            p, q = sim.phys.pose(eid), put[eid]
            worst = max(worst, math.hypot(p[0] - q[0], p[1] - q[1]))

    sim.run(on_tick)
    return put, worst, moves


def test_pairs_box_is_moved_in_view_and_no_object_is_pushed():
    """discovery_pairs: the second dell-box is moved while the laser sees it (in the scan before
    the move and in the scan of the move, at least 3 beams each: the move test δ_M is what must
    catch it), and the tour and the six circles push nothing."""
    put, worst, moves = _pushes_and_moves("discovery_pairs")
    assert len(put) == 6 and worst < 0.005
    assert len(moves) == 1 and min(moves[0]) >= 3, moves


def test_discovery_robot_never_pushes_an_object():
    """The tour and the circles keep clear of every object: each stays where it was put; the
    garbage-can is moved unseen (no beam on it before or at the move)."""
    put, worst, moves = _pushes_and_moves("discovery")
    assert len(put) == 5 and worst < 0.005
    assert moves == [(0, 0)]


def test_log_decodes_with_the_standard_protobuf_decoder(discovery_log: Path):
    """Other tools read our logs with mcap + mcap-protobuf-support, no opal code involved."""
    from mcap_protobuf.decoder import DecoderFactory

    seen = {}
    with discovery_log.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, _msg, decoded in reader.iter_decoded_messages(
                topics=["/scan", "/tf", "/ground_truth/beam_labels", "/ground_truth/objects"]):
            seen.setdefault(channel.topic, decoded)
    scan = seen["/scan"]
    assert scan.frame_id == "laser" and len(scan.ranges) == 181
    assert scan.start_angle == pytest.approx(-np.pi / 2) and scan.end_angle == pytest.approx(np.pi / 2)
    assert {t.child_frame_id for t in seen["/tf"].transforms} == {"base_link", "laser"}
    assert len(seen["/ground_truth/beam_labels"].labels) == 181
    kinds = {kv.key: kv.value for kv in seen["/ground_truth/objects"].entities[0].metadata}
    assert kinds["kind"] in ("object", "pedestrian") and "x" in kinds


def _babbling_with(tmp_path: Path, commands: str) -> Path:
    base = (Path(__file__).resolve().parents[2] / "data" / "scenarios" / "babbling.toml").read_text()
    p = tmp_path / "babbling_commands.toml"
    p.write_text(base.replace("\n[babbling]\n", f"\n[babbling]\ncommands = {commands}\n", 1))
    return p


def test_babbling_draws_from_an_explicit_command_list(tmp_path: Path):
    """``commands`` replaces the v × w product: every babble step carries it, and the robot is sent only
    those commands (here no arcs: straight drives and turns in place)."""
    from types import SimpleNamespace

    from simulator.scenario import Babble

    sc = load_scenario(str(_babbling_with(tmp_path, "[[0.2, 0.0], [-0.2, 0.0], [0.0, 0.4], [0.0, -0.4]]")), seed=1)
    babbles = [s for s in sc.steps if s["type"] == "babble"]
    assert len(babbles) == 30
    assert all(s["commands"] == [[0.2, 0.0], [-0.2, 0.0], [0.0, 0.4], [0.0, -0.4]] for s in babbles)
    b = Babble(20.0, 1.0, [-0.2, 0.0, 0.2], [-0.4, 0.0, 0.4], babbles[0]["commands"])
    rng = np.random.default_rng(0)
    sent = {b.command(SimpleNamespace(t=float(t), rng=rng)) for t in range(20)}
    assert sent <= {(0.2, 0.0), (-0.2, 0.0), (0.0, 0.4), (0.0, -0.4)} and len(sent) >= 3
    assert b.command(SimpleNamespace(t=20.0, rng=rng)) is None
    # without it, the product of v and w (nine commands, arcs among them)
    assert len(Babble(20.0, 1.0, [-0.2, 0.0, 0.2], [-0.4, 0.0, 0.4]).cmds) == 9


@pytest.mark.parametrize("commands", ["[[0.2]]", "[]", "[[0.2, 0.0, 1.0]]"])
def test_babbling_commands_must_be_pairs(tmp_path: Path, commands: str):
    p = _babbling_with(tmp_path, commands)
    with pytest.raises(InputError, match=r"babbling_commands.toml: babbling commands must be a non-empty list"):
        load_scenario(str(p), seed=1)


def test_a_closed_wall_joins_its_last_point_to_its_first(tmp_path: Path):
    p = tmp_path / "room.toml"
    room = '[[wall]]\npoints = [[0, 0], [4, 0], [4, 3], [0, 3]]\n'
    step = '[[step]]\ntype = "wait"\nduration = 1.0\n'
    p.write_text(room + "closed = true\n" + step)
    segs = [w.verts.tolist() for w in load_scenario(str(p)).walls]
    assert segs == [[[0, 0], [4, 0]], [[4, 0], [4, 3]], [[4, 3], [0, 3]], [[0, 3], [0, 0]]]
    p.write_text(room + step)                                          # open: three segments
    assert len(load_scenario(str(p)).walls) == 3


ROOM = '[[wall]]\npoints = [[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]]\nclosed = true\n'


def _scenario(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(ROOM + body)
    return p


def _events(sc) -> list[dict]:
    out: list[dict] = []
    Simulation(sc).run(lambda tk: out.extend(tk.events))
    return out


def test_run_records_one_scan_per_period_of_the_duration():
    got = []
    Simulation(load_scenario("tasks", seed=1, duration=1.0)).run(lambda tk: got.append(tk))
    assert [tk.scan_index for tk in got] == list(range(12))          # 1 s at 12 Hz
    assert got[-1].t_ns == round(11 * 1e9 / 12)


def test_an_object_is_present_unless_the_scenario_says_otherwise(tmp_path: Path):
    p = _scenario(tmp_path, '[[object]]\nname = "recycle-bin"\npose = [2.0, 0.0, 0.0]\n'
                            '[[object]]\nname = "dell-box"\npose = [-2.0, 0.0, 0.0]\npresent = false\n'
                            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    sc = load_scenario(str(p))
    assert [(o.entity_id, o.present) for o in sc.objects] == [(1, True), (2, False)]
    assert list(Simulation(sc).present) == [1]


def test_babbling_trials_alternate_the_placements_and_are_numbered():
    sc = load_scenario("babbling", seed=1)
    places = [s for s in sc.steps if s["type"] == "place"]
    assert [s["trial"] for s in places] == list(range(1, 31))
    assert [s["in_view"] for s in places[:3]] == [{"gap": [0.3, 2.0], "bearing": [-0.8, 0.8]},
                                                  {"gap": [0.005, 0.05], "bearing": [-0.5, 0.5]},
                                                  {"gap": [0.3, 2.0], "bearing": [-0.8, 0.8]}]
    # every trial but the first starts by removing the object the previous trial left
    assert sum(s["type"] == "remove" for s in sc.steps) == 29
    babbles = [s for s in sc.steps if s["type"] == "babble"]
    assert {(s["duration"], s["hold"]) for s in babbles} == {(20.0, 1.0)}


def test_place_events_carry_the_trial_number(tmp_path: Path):
    body = ('[[object]]\nname = "recycle-bin"\npresent = false\n'
            '[[step]]\ntype = "place"\ntarget = "recycle-bin"\npose = [2.0, 0.0, 0.0]\ntrial = 7\n'
            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    ev = _events(load_scenario(str(_scenario(tmp_path, body)), duration=0.5))
    assert ev == [{"event": "place", "entity_id": 1, "label": "recycle-bin", "pose": [2.0, 0.0, 0.0], "trial": 7}]


def test_teleport_into_a_region_stays_inside_it(tmp_path: Path):
    body = ('[[step]]\ntype = "teleport_robot"\nregion = [[0.5, 2.0], [1.0, 2.5]]\n' * 5
            + '[[step]]\ntype = "wait"\nduration = 0.5\n')
    ev = _events(load_scenario(str(_scenario(tmp_path, body)), duration=0.5))
    poses = np.array([e["pose"] for e in ev if e["event"] == "teleport_robot"])
    assert poses.shape == (5, 3)
    assert np.all((poses[:, 0] >= 0.5) & (poses[:, 0] <= 1.0)) and np.all((poses[:, 1] >= 2.0) & (poses[:, 1] <= 2.5))


def test_in_view_placement_is_at_the_bearing_from_the_robot_heading(tmp_path: Path):
    body = ('[scenario]\nrobot_start = [0.0, 0.0, 0.3]\n'
            '[[object]]\nname = "recycle-bin"\npresent = false\n'
            '[[step]]\ntype = "place"\ntarget = "recycle-bin"\n'
            'in_view = { distance = [1.5, 1.5], bearing = [0.5, 0.5] }\n'
            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    (ev,) = _events(load_scenario(str(_scenario(tmp_path, body)), duration=0.5))
    assert ev["pose"][:2] == pytest.approx([1.5 * math.cos(0.8), 1.5 * math.sin(0.8)], abs=1e-9)


def test_in_view_placement_keeps_clear_of_the_robot(tmp_path: Path):
    """The object's and the robot's bounding circles keep 0.35 m between them: a distance that leaves
    less finds no spot."""
    from simulator.catalogue import load_catalogue

    d = load_catalogue()["recycle-bin"].radius + 0.35 + 0.1      # < bin + robot (0.20 m) + 0.35
    body = ('[[object]]\nname = "recycle-bin"\npresent = false\n'
            f'[[step]]\ntype = "place"\ntarget = "recycle-bin"\n'
            f'in_view = {{ distance = [{d}, {d}], bearing = [0.0, 0.0] }}\n'
            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    with pytest.raises(InputError, match="found no free spot in view for recycle-bin"):
        _events(load_scenario(str(_scenario(tmp_path, body)), duration=0.5))


def _gap_to_robot(sim: Simulation, pts: np.ndarray) -> float:
    """Free space (m) between map points and the robot's disc and bumper box, computed here from scratch."""
    rp = sim.sc.robot
    rx, ry, rth = sim.phys.robot_pose()
    d = pts - [rx, ry]
    x = math.cos(rth) * d[:, 0] + math.sin(rth) * d[:, 1]            # robot frame
    y = -math.sin(rth) * d[:, 0] + math.cos(rth) * d[:, 1]
    disc = np.hypot(x, y) - rp.radius
    x0, x1, hw = rp.bumper_x - rp.bumper_depth / 2, rp.bumper_x + rp.bumper_depth / 2, rp.bumper_width / 2
    box = np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0.0), np.maximum(np.abs(y) - hw, 0.0))
    return float(min(disc.min(), box.min()))


@pytest.mark.parametrize("bearing, gap", [(0.0, 0.02), (0.3, 0.02), (-2.5, 0.4)])
def test_gap_placement_leaves_that_much_free_space(tmp_path: Path, bearing: float, gap: float):
    """``in_view = {gap, bearing}``: the object is slid out along the bearing (from the robot's heading
    1.0 rad) until ``gap`` m (within the 2 mm search step) separate it from the robot's disc and bumper."""
    body = ('[scenario]\nrobot_start = [0.0, 0.0, 1.0]\n'
            '[[object]]\nname = "recycle-bin"\npresent = false\n'
            f'[[step]]\ntype = "place"\ntarget = "recycle-bin"\n'
            f'in_view = {{ gap = [{gap}, {gap}], bearing = [{bearing}, {bearing}] }}\n'
            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    sc = load_scenario(str(_scenario(tmp_path, body)), duration=0.5)
    sim = Simulation(sc)
    poses = []
    sim.run(lambda tk: poses.extend(e["pose"] for e in tk.events))
    sim = Simulation(sc)                                  # the robot back at its start, as at the edit
    (x, y, th) = poses[0]
    assert math.atan2(y, x) == pytest.approx(1.0 + bearing, abs=1e-9)
    box = sc.objects[0].model.hull_points()
    pts = box @ np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]]) + [x, y]
    assert gap <= _gap_to_robot(sim, pts) <= gap + 0.0025


def test_rotation_alone_re_sends_an_object():
    sc = load_scenario("tasks", seed=1, duration=1.0)
    sim = Simulation(sc)
    o = sc.objects[0]
    sim._place(o, (3.0, 0.0, 0.0))
    sim._entity_updates(0.0)
    assert [e.entity_id for e in sim.changed] == [o.entity_id]
    for turn, resent in ((0.0005, False), (0.01, True)):
        sim.changed = []
        sim.phys.set_pose(o.entity_id, (3.0, 0.0, turn))
        sim._entity_updates(0.1)
        assert [e.entity_id for e in sim.changed] == ([o.entity_id] if resent else [])


def test_shapes_follow_an_object_that_is_moved(tmp_path: Path):
    """The map-frame shapes of an object at rest are cached; moving it must move them, rotated
    counter-clockwise by its heading (the red-chair: polygons and circles)."""
    body = '[[object]]\nname = "red-chair"\npresent = false\n[[step]]\ntype = "wait"\nduration = 0.5\n'
    sc = load_scenario(str(_scenario(tmp_path, body)), duration=0.5)
    sim = Simulation(sc)
    o = sc.objects[0]
    sim._place(o, (3.0, 0.0, 0.0))
    sim.shapes(0.0)
    sim._place(o, (1.0, 2.0, math.pi / 2))
    s = sim.shapes(0.0)
    mine = s.seg_id == o.entity_id
    local = o.model.shapes((0.0, 0.0, 0.0), o.entity_id)
    assert np.allclose(s.seg_a[mine], np.c_[1.0 - local.seg_a[:, 1], 2.0 + local.seg_a[:, 0]], atol=1e-12)
    assert np.allclose(s.seg_b[mine], np.c_[1.0 - local.seg_b[:, 1], 2.0 + local.seg_b[:, 0]], atol=1e-12)
    cm = s.circ_id == o.entity_id
    assert cm.sum() == 4 and mine.sum() == 24
    assert np.allclose(s.circ_c[cm], np.c_[1.0 - local.circ_c[:, 1], 2.0 + local.circ_c[:, 0]], atol=1e-12)


def test_furniture_is_seen_by_the_laser():
    sc = load_scenario("babbling", seed=1)
    sim = Simulation(sc)
    # straight up from (-3.35, 0): the furniture's lower edge y = 2.6 before the wall at y = 4
    dist, ids = cast(np.array([-3.35, 0.0]), [math.pi / 2], sim.shapes(0.0), 8.0)
    assert dist[0] == pytest.approx(2.6, abs=1e-12) and ids[0] == 0


def test_clockwise_circle_visits_the_corners_the_other_way():
    from simulator.scenario import Circle, WorldView

    rng = np.random.default_rng(0)
    view = WorldView(0.0, (3.0, 0.0, 0.0), {"x": (1.0, 0.0, 0.0)}, rng)
    for ccw, expected in ((True, [(2, 0), (1, 1), (0, 0), (1, -1), (2, 0)]),
                          (False, [(2, 0), (1, -1), (0, 0), (1, 1), (2, 0)])):
        c = Circle("x", 1.0, 4, 1.0, ccw, 0.2, 0.4)
        c.command(view)
        assert c.goto is not None and np.allclose(c.goto.wps, expected, atol=1e-12)


def test_circling_radius_is_the_bounding_radius_plus_a_clearance():
    sc = load_scenario("circling", seed=1)
    by_label = {o.label: o for o in sc.objects}
    clear = [s["radius"] - by_label[s["target"]].model.radius for s in sc.steps if s["type"] == "circle"]
    assert len(clear) == 50 and min(clear) >= 0.9 and max(clear) <= 1.3


def test_gap_placement_never_puts_a_large_object_over_the_robot(tmp_path: Path):
    body = ('[[object]]\nname = "dell-box"\npresent = false\n'
            '[[step]]\ntype = "place"\ntarget = "dell-box"\nin_view = { gap = [0.02, 0.02], bearing = [0.0, 0.0] }\n'
            '[[step]]\ntype = "wait"\nduration = 0.5\n')
    sc = load_scenario(str(_scenario(tmp_path, body)), duration=0.5)
    (ev,) = _events(sc)
    assert math.hypot(ev["pose"][0], ev["pose"][1]) > sc.robot.radius


def test_a_point_inside_a_closed_part_and_never_inside_a_segment():
    from simulator.geometry import Part, part_contains as _part_contains

    square = Part.poly([[0, 0], [1, 0], [1, 1], [0, 1]])
    ell = Part.poly([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]])    # not convex
    assert _part_contains(square, np.array([0.5, 0.5])) and not _part_contains(square, np.array([1.5, 0.5]))
    assert _part_contains(ell, np.array([0.5, 1.5])) and not _part_contains(ell, np.array([1.5, 1.5]))
    assert _part_contains(Part.circle([1, 1], 0.5), np.array([1.3, 1.3]))
    assert not _part_contains(Part.circle([1, 1], 0.5), np.array([1.4, 1.4]))
    assert not _part_contains(Part.segment([0, 0], [1, 1]), np.array([0.5, 0.5]))


@pytest.mark.parametrize("name", ["discovery", "discovery_twins", "discovery_pairs"])
def test_no_pedestrian_walks_through_the_robot(name):
    """Pedestrians are kinematic (a function of time), so nothing but their routes keeps them out of the
    robot: the first one walked through it near (4, 4) at 24.9 s (40 beams at range_min in one scan)."""
    sc = load_scenario(name, 1)
    sim = Simulation(sc)
    t, xy = [], []
    sim.run(lambda tk: (t.append(tk.t_ns / 1e9), xy.append(tk.true_base[:2])))
    xy = np.asarray(xy)
    clear = sc.robot.radius + sc.pedestrian_params.leg_radius
    for k, ped in enumerate(sc.pedestrians):
        d = [np.min(np.linalg.norm(np.asarray(legs).reshape(-1, 2) - p, axis=1))
             for ti, p in zip(t, xy) for on, _, legs in [ped.state(ti)] if on]
        assert min(d) > clear + 0.1, (k, min(d))


def test_the_tasks_log_starts_where_its_scenario_says():
    # tasks.toml spins with a 2 s motor latency, then sets the robot down at 45 degrees: the spin's
    # commands still in flight used to turn it on to 85.5 degrees
    ticks: list = []
    Simulation(load_scenario("tasks", seed=1)).run(ticks.append)
    at = next(i for i, tk in enumerate(ticks) if any(e["event"] == "teleport_robot" for e in tk.events))
    for tk in ticks[at:]:
        assert tk.true_base == pytest.approx((0.0, 0.0, 0.7854), abs=1e-6) and tk.active == (0.0, 0.0)
    spun = sum(abs(float(np.angle(np.exp(1j * (b.true_base[2] - a.true_base[2])))))
               for a, b in zip(ticks[:at - 1], ticks[1:at]))
    assert spun == pytest.approx(2 * math.pi, abs=0.05)          # the spin turned by its angle, not more


@pytest.mark.parametrize("latency", [0.0, 2.0])
def test_motions_reach_their_goal_with_a_motor_latency(latency: float, tmp_path: Path):
    body = (f'[robot]\nlatency = {latency}\n'
            '[[step]]\ntype = "goto"\nwaypoints = [[2.0, 2.0]]\n'
            '[[step]]\ntype = "spin"\nangle = 3.1416\n'
            '[[step]]\ntype = "wait"\nduration = 3.0\n')
    ticks: list = []
    Simulation(load_scenario(str(_scenario(tmp_path, body)), duration=60.0)).run(ticks.append)
    x, y, th = ticks[-1].true_base
    assert math.hypot(x - 2.0, y - 2.0) < 0.08                                   # goto's tolerance
    path = sum(math.dist(a.true_base[:2], b.true_base[:2]) for a, b in zip(ticks, ticks[1:]))
    assert path < 1.02 * math.hypot(2.0, 2.0)          # no circling round the goal (7.8 m before)
    assert len(ticks) / 12 < 30                        # it finished: 120 s, the cap, before
    turned = [tk.true_base[2] for tk in ticks if math.hypot(tk.true_base[0] - 2, tk.true_base[1] - 2) < 0.08]
    # the spin at the goal turned by its angle (it overshot by the latency's 0.8 rad before)
    assert abs(float(np.angle(np.exp(1j * (turned[-1] - turned[0]))))) == pytest.approx(math.pi, abs=0.15)


@pytest.mark.parametrize("body, why", [
    ('[[object]]\nname = "dell-box"\npose = [4.9, 0.0, 0.0]\n', "at the start object 'dell-box' overlaps a wall or "
                                                                 "furniture by 24.0 cm"),
    ('[[object]]\nname = "dell-box"\npose = [0.3, 0.0, 0.0]\n', "at the start the robot overlaps object 'dell-box'"),
    ('[[furniture]]\npoly = [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]\n',
     "at the start the robot overlaps a wall or furniture by "),
])
def test_bodies_overlapping_at_the_start_are_refused(body: str, why: str, tmp_path: Path):
    # the solver pushed them apart in the first scans: a box jumped 8 cm in 1/12 s, the robot in the
    # furniture 0.21 m, against its 0.2 m/s, with no push (from the simulator review)
    p = _scenario(tmp_path, body + '[[step]]\ntype = "wait"\nduration = 1.0\n')
    with pytest.raises(InputError) as err:
        simulate(str(p), 1, tmp_path / "o.mcap")
    assert str(err.value).startswith(f"{p}: {why}"), str(err.value)
    assert not (tmp_path / "o.mcap").exists()


def test_a_step_setting_a_body_down_on_another_is_refused_and_a_region_avoids_them(tmp_path: Path):
    wall = '[[step]]\ntype = "wait"\nduration = 0.5\n[[step]]\ntype = "teleport_robot"\npose = [4.95, 0.0, 0.0]\n'
    with pytest.raises(InputError, match=r"s.toml: teleport_robot at 0.50 s: set down at 4.95, 0, 0, the robot "
                                         r"overlaps a wall or furniture by 16.0 cm"):
        Simulation(load_scenario(str(_scenario(tmp_path, wall)))).run(lambda tk: None)
    onto = ('[[object]]\nname = "dell-box"\npresent = false\n'
            '[[step]]\ntype = "place"\ntarget = "dell-box"\npose = [0.2, 0.0, 0.0]\n'
            '[[step]]\ntype = "wait"\nduration = 1\n')
    with pytest.raises(InputError, match=r"place 'dell-box' at 0.00 s: set down at 0.2, 0, 0, object 'dell-box' "
                                         r"overlaps the robot"):
        Simulation(load_scenario(str(_scenario(tmp_path, onto)))).run(lambda tk: None)
    # a region half covered by furniture: every set-down lands in the free half
    region = ('[[furniture]]\npoly = [[0.0, -2.0], [2.5, -2.0], [2.5, 2.0], [0.0, 2.0]]\n'
              + '[[step]]\ntype = "teleport_robot"\nregion = [[-2.0, -1.0], [2.0, 1.0]]\n' * 20
              + '[[step]]\ntype = "wait"\nduration = 0.5\n')
    sc = load_scenario(str(_scenario(tmp_path, region)), duration=0.5)
    sc.robot_start = (-3.0, 0.0, 0.0)                                # outside the furniture
    poses = np.array([e["pose"] for e in _events(sc) if e["event"] == "teleport_robot"])
    assert poses.shape == (20, 3) and poses[:, 0].max() < -0.2       # the disc (0.2 m) clear of x = 0
