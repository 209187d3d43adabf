"""Tests of simulator.catalogue: the ten-object catalogue and the Table 5.1 reference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simulator.catalogue import (
    KINDS,
    MAX_POLY_VERTS,
    ObjectModel,
    convexity_problem,
    load_catalogue,
    load_reference_table_5_1,
)
from simulator.geometry import Part, polygon_signed_area
from stages.errors import InputError

NAMES = {"recycle-bin", "black-bin", "garbage-can", "big-chair", "red-chair", "office-chair",
         "wheelchair", "yoga-ball", "dell-box", "atrv-jr"}
TABLE_5_1 = ("recycle-bin", "big-chair", "garbage-can", "red-chair", "dell-box")
POROUS = ("big-chair", "red-chair", "office-chair", "wheelchair")


@pytest.fixture(scope="module")
def cat() -> dict[str, ObjectModel]:
    return load_catalogue()


def _part_area(p: Part) -> float:
    if p.kind == "circle":
        return float(np.pi * p.radius ** 2)
    assert p.verts is not None
    return polygon_signed_area(p.verts)


def _line_misses(parts: tuple[Part, ...], n: np.ndarray, d: float) -> bool:
    """True when the line {q : q·n = d} (n a unit normal) touches no part."""
    for p in parts:
        if p.kind == "circle":
            assert p.center is not None
            if abs(float(p.center @ n) - d) <= p.radius:
                return False
        else:
            assert p.verts is not None
            s = p.verts @ n - d
            if not (np.all(s > 0) or np.all(s < 0)):
                return False
    return True


def _gap_lines(m: ObjectModel, margin: float = 0.05) -> list[tuple[float, float]]:
    """(angle, offset) of beam lines that cross the hull at least ``margin`` deep yet hit no part."""
    hull = m.outline()
    found = []
    for th in np.radians(np.arange(0.0, 180.0, 1.0)):
        n = np.array([np.cos(th), np.sin(th)])
        proj = hull @ n
        for d in np.linspace(proj.min() + margin, proj.max() - margin, 41):
            if _line_misses(m.parts, n, float(d)):
                found.append((float(th), float(d)))
    return found


# --- the catalogue ----------------------------------------------------------------------------------

def test_all_ten_objects_present(cat: dict[str, ObjectModel]) -> None:
    assert set(cat) == NAMES


def test_fields_are_plausible(cat: dict[str, ObjectModel]) -> None:
    for m in cat.values():
        assert m.kind in KINDS
        assert m.description and "\n" not in m.description
        assert 0 < m.mass < 200
        assert 0.3 <= m.friction <= 0.8
        assert m.radius > 0 and m.hull_area > 0 and m.hull_perimeter > 0
    assert cat["yoga-ball"].kind == "ball" and 0.30 <= cat["yoga-ball"].radius <= 0.33
    atrv = cat["atrv-jr"].hull_points()
    assert np.ptp(atrv[:, 0]) == pytest.approx(0.78, abs=0.02)
    assert np.ptp(atrv[:, 1]) == pytest.approx(0.64, abs=0.02)


def test_table_5_1_objects_match_the_thesis(cat: dict[str, ObjectModel]) -> None:
    ref = load_reference_table_5_1()
    assert set(ref) == set(TABLE_5_1)
    for name in TABLE_5_1:
        area_cm2, perim_cm = cat[name].hull_area * 1e4, cat[name].hull_perimeter * 100
        assert area_cm2 == pytest.approx(ref[name]["area_cm2"], rel=0.10), name
        assert perim_cm == pytest.approx(ref[name]["perimeter_cm"], rel=0.10), name
        assert ref[name]["area_sigma_cm2"] > 0 and ref[name]["perimeter_sigma_cm"] > 0


def test_black_bin_is_almost_the_recycle_bin(cat: dict[str, ObjectModel]) -> None:
    a, b = cat["recycle-bin"].hull_area, cat["black-bin"].hull_area
    assert a != b
    assert abs(a - b) / a < 0.10


def test_polygons_are_convex_and_small(cat: dict[str, ObjectModel]) -> None:
    for m in cat.values():
        for p in m.parts:
            if p.kind == "poly":
                assert p.verts is not None
                assert 3 <= len(p.verts) <= MAX_POLY_VERTS
                assert convexity_problem(p.verts) is None, m.name
                assert polygon_signed_area(p.verts) > 0, m.name  # counter-clockwise


@pytest.mark.parametrize("name", POROUS)
def test_chairs_and_wheelchair_are_porous(cat: dict[str, ObjectModel], name: str) -> None:
    m = cat[name]
    assert m.porous
    assert len(m.parts) >= 3
    solid = sum(_part_area(p) for p in m.parts)
    assert solid < 0.25 * m.hull_area
    assert _gap_lines(m), f"no beam passes between {name}'s parts"


def test_solid_objects_stop_every_beam(cat: dict[str, ObjectModel]) -> None:
    for m in cat.values():
        if not m.porous:
            assert not _gap_lines(m, margin=0.005), m.name


def test_outline_is_the_ccw_hull(cat: dict[str, ObjectModel]) -> None:
    for m in cat.values():
        o = m.outline()
        assert o.ndim == 2 and o.shape[1] == 2 and len(o) >= 3
        assert not np.allclose(o[0], o[-1])  # closed implicitly
        assert polygon_signed_area(o) == pytest.approx(m.hull_area, rel=1e-9)
        assert convexity_problem(o) is None
        assert np.max(np.linalg.norm(o, axis=1)) <= m.radius + 1e-9
        pts = m.hull_points()
        assert pts.shape[1] == 2 and len(pts) >= len(o)


def test_shapes_places_and_tags_parts(cat: dict[str, ObjectModel]) -> None:
    m = cat["red-chair"]
    s = m.shapes((1.0, 2.0, np.pi / 2), entity_id=7)
    n_seg = sum(len(p.verts) for p in m.parts if p.kind == "poly" and p.verts is not None)
    n_circ = sum(p.kind == "circle" for p in m.parts)
    assert len(s.seg_a) == n_seg and len(s.circ_c) == n_circ
    assert set(s.seg_id.tolist()) == {7} and set(s.circ_id.tolist()) == {7}
    assert np.all(np.linalg.norm(s.circ_c - [1.0, 2.0], axis=1) <= m.radius)
    with pytest.raises(ValueError, match="entity id must be >= 1, got 0"):
        m.shapes((0.0, 0.0, 0.0), entity_id=0)


# --- error paths ------------------------------------------------------------------------------------

GOOD = """
[[object]]
name = "crate"
kind = "box"
description = "a crate"
mass = 2.0
friction = 0.5
porous = false
parts = [ {PART} ]
"""
SQUARE = '{ type = "poly", verts = [[0.1, -0.1], [0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1]] }'


def _write(tmp_path: Path, text: str, name: str = "objects.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_minimal_file_loads(tmp_path: Path) -> None:
    cat = load_catalogue(_write(tmp_path, GOOD.replace("{PART}", SQUARE)))
    assert cat["crate"].hull_area == pytest.approx(0.04)
    assert cat["crate"].radius == pytest.approx(np.sqrt(0.02))


def test_clockwise_polygon_is_accepted_and_reoriented(tmp_path: Path) -> None:
    cw = '{ type = "poly", verts = [[-0.1, -0.1], [-0.1, 0.1], [0.1, 0.1], [0.1, -0.1]] }'
    cat = load_catalogue(_write(tmp_path, GOOD.replace("{PART}", cw)))
    verts = cat["crate"].parts[0].verts
    assert verts is not None and polygon_signed_area(verts) > 0


@pytest.mark.parametrize("text, match", [
    (GOOD.replace("{PART}", SQUARE) * 2, r"objects\.toml: object 'crate': duplicate name"),
    (GOOD.replace("{PART}", '{ type = "poly", verts = [[0, 0], [1, 0], [0.2, 0.2], [0, 1]] }'),
     r"objects\.toml: object 'crate': part 1: polygon is not convex"),
    (GOOD.replace("{PART}", '{ type = "poly", verts = [[0, 0], [1, 1], [1, 0], [0, 1]] }'),
     r"objects\.toml: object 'crate': part 1: polygon is not convex"),
    (GOOD.replace("{PART}", '{ type = "ellipse", center = [0, 0], r = 0.1 }'),
     r"objects\.toml: object 'crate': part 1: unknown part type 'ellipse'"),
    (GOOD.replace("{PART}", '{ type = "circle", center = [0, 0], r = -0.1 }'),
     r"object 'crate': part 1: circle radius .* must be positive"),
    (GOOD.replace("{PART}", '{ type = "circle", centre = [0, 0], r = 0.1 }'),
     r"object 'crate': part 1: a circle needs exactly the keys"),
    (GOOD.replace("{PART}", SQUARE).replace("mass = 2.0", "mass = 0.0"),
     r"object 'crate': mass = 0.0 kg must be positive"),
    (GOOD.replace("{PART}", SQUARE).replace("friction = 0.5", "friction = 2.5"),
     r"object 'crate': friction = 2.5 is outside \(0.0, 2.0\)"),
    (GOOD.replace("{PART}", SQUARE).replace('kind = "box"', 'kind = "sofa"'),
     r"object 'crate': unknown kind 'sofa'"),
    (GOOD.replace("{PART}", SQUARE).replace("porous = false", "porous = 1"),
     r"object 'crate': 'porous' must be true or false"),
    (GOOD.replace("{PART}", SQUARE).replace("porous = false\n", ""),
     r"object 'crate': missing key\(s\) porous"),
    ("[[object]]\nname = 'x'\nkind = [", r"objects\.toml: not valid TOML"),
    ("title = 'nothing'\n", r"objects\.toml: unknown top-level key"),
])
def test_bad_catalogue_is_one_line_input_error(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        load_catalogue(_write(tmp_path, text))
    assert "\n" not in str(info.value)


def test_missing_catalogue_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nowhere\.toml: no such file"):
        load_catalogue(tmp_path / "nowhere.toml")


def test_bad_reference_table(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"no such file"):
        load_reference_table_5_1(tmp_path / "missing.toml")
    p = _write(tmp_path, "[recycle-bin]\narea_cm2 = 932.0\n", "t51.toml")
    with pytest.raises(InputError, match=r"t51\.toml: 'recycle-bin': missing"):
        load_reference_table_5_1(p)
    p = _write(tmp_path, "[recycle-bin]\narea_cm2 = 'big'\narea_sigma_cm2 = 1\nperimeter_cm = 1\n"
                         "perimeter_sigma_cm = 1\n", "t51b.toml")
    with pytest.raises(InputError, match=r"t51b\.toml: 'recycle-bin'\.area_cm2"):
        load_reference_table_5_1(p)


def test_shapes_rotates_the_outline_counter_clockwise(cat: dict[str, ObjectModel]) -> None:
    """At heading π/2 a body-frame point (x, y) lands at (px − y, py + x): the front (+x) faces +y."""
    m = cat["red-chair"]
    s = m.shapes((1.0, 2.0, np.pi / 2), entity_id=3)
    polys = [p.verts for p in m.parts if p.kind == "poly" and p.verts is not None]
    centres = [p.center for p in m.parts if p.kind == "circle" and p.center is not None]
    assert polys and centres
    v = np.concatenate(polys)
    assert np.allclose(s.seg_a, np.c_[1.0 - v[:, 1], 2.0 + v[:, 0]], atol=1e-12)
    c = np.array(centres)
    assert np.allclose(s.circ_c, np.c_[1.0 - c[:, 1], 2.0 + c[:, 0]], atol=1e-12)
    # each polygon's edges run from a vertex to the next one, the last back to the first
    first = polys[0]
    b = s.seg_b[:len(first)]
    nxt = np.roll(first, -1, axis=0)
    assert np.allclose(b, np.c_[1.0 - nxt[:, 1], 2.0 + nxt[:, 0]], atol=1e-12)


def test_hull_of_a_circle_is_the_circle(cat: dict[str, ObjectModel]) -> None:
    """The yoga-ball is one circle of r = 0.316 m: its hull is the disc to the 5 mm sampling's accuracy."""
    ball = cat["yoga-ball"]
    r = 0.316
    assert ball.radius == pytest.approx(r, abs=1e-12)
    assert ball.hull_area == pytest.approx(np.pi * r * r, rel=2e-4)
    assert ball.hull_perimeter == pytest.approx(2 * np.pi * r, rel=1e-4)


def test_polygon_vertex_count_limit_is_inclusive(tmp_path: Path) -> None:
    def ngon(k: int) -> str:
        a = np.linspace(0, 2 * np.pi, k, endpoint=False)
        pts = ", ".join(f"[{0.2 * np.cos(t):.6f}, {0.2 * np.sin(t):.6f}]" for t in a)
        return f'{{ type = "poly", verts = [{pts}] }}'

    cat = load_catalogue(_write(tmp_path, GOOD.replace("{PART}", ngon(MAX_POLY_VERTS))))
    assert cat["crate"].parts[0].verts is not None and len(cat["crate"].parts[0].verts) == MAX_POLY_VERTS
    with pytest.raises(InputError, match=rf"a polygon needs 3 to {MAX_POLY_VERTS} vertices, got {MAX_POLY_VERTS + 1}"):
        load_catalogue(_write(tmp_path, GOOD.replace("{PART}", ngon(MAX_POLY_VERTS + 1))))


def test_friction_interval_is_open(tmp_path: Path) -> None:
    for mu in ("0.0", "2.0"):
        text = GOOD.replace("{PART}", SQUARE).replace("friction = 0.5", f"friction = {mu}")
        with pytest.raises(InputError, match=rf"friction = {mu} is outside \(0.0, 2.0\)"):
            load_catalogue(_write(tmp_path, text))
    ok = GOOD.replace("{PART}", SQUARE).replace("friction = 0.5", "friction = 1.99")
    assert load_catalogue(_write(tmp_path, ok))["crate"].friction == 1.99


def test_zero_circle_radius_is_an_input_error(tmp_path: Path) -> None:
    text = GOOD.replace("{PART}", '{ type = "circle", center = [0, 0], r = 0.0 }')
    with pytest.raises(InputError, match=r"object 'crate': part 1: circle radius r = 0.0 m must be positive"):
        load_catalogue(_write(tmp_path, text))


def test_convexity_problem_names_collinear_vertices_and_double_winding() -> None:
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    assert convexity_problem(np.array(square)) is None
    collinear = [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    assert convexity_problem(np.array(collinear)) == "vertex 2 is collinear with its neighbours"
    # a pentagram turns the same way at every vertex but winds twice round its centre
    a = np.radians(90.0 + 144.0 * np.arange(5))
    star = np.c_[np.cos(a), np.sin(a)]
    assert convexity_problem(star) == "it winds 2 times (self-intersecting)"
