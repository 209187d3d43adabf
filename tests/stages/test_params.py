"""Parameter files: every value is checked against its field's type before any stage runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from opal_cli.main import app
from stages.align import AlignParams
from stages.errors import InputError, ParameterError
from stages.params import from_dict
from stages.perceive_shapes import ShapeParams
from stages.recognize import RecognizeParams
from stages.reproduce import ReproParams


@pytest.mark.parametrize("cls, values, message", [
    (ShapeParams, {"epsilon": "a"}, 'ShapeParams.epsilon must be a number (in m), not "a"'),
    (ShapeParams, {"epsilon": [1, 2]}, "ShapeParams.epsilon must be a number (in m), not [1, 2]"),
    (ShapeParams, {"epsilon": True}, "ShapeParams.epsilon must be a number (in m), not true"),
    (ShapeParams, {"image_rotations": 2.5}, "ShapeParams.image_rotations must be a whole number (in rotations), "
                                            "not 2.5"),
    (AlignParams, {"skip_occluded_bounds": 1}, "AlignParams.skip_occluded_bounds must be true or false, not 1"),
    (AlignParams, {"solver": 3}, "AlignParams.solver must be a string, not 3"),
    (ReproParams, {"discovery_seeds": [1, "x"]}, 'ReproParams.discovery_seeds must be a list of whole numbers, '
                                                 'not [1, "x"]'),
    (ReproParams, {"discovery_seeds": 3}, "ReproParams.discovery_seeds must be a list of whole numbers, not 3"),
    (RecognizeParams, {"align": 3}, "RecognizeParams.align must be a table, not 3"),
    (RecognizeParams, {"align": {"solver": 3}}, "f.toml [recognize].align: AlignParams.solver must be a string"),
])
def test_a_value_of_the_wrong_type_is_refused_with_its_field_and_file(cls, values, message):
    with pytest.raises(ParameterError) as err:
        from_dict(cls, values, source="f.toml [recognize]")
    assert message in str(err.value) and str(err.value).startswith("f.toml [recognize]")


def test_values_of_the_right_type_are_taken_as_before():
    p = from_dict(ShapeParams, {"epsilon": 1, "image_rotations": 4})
    assert p.epsilon == 1.0 and isinstance(p.epsilon, float) and p.image_rotations == 4
    r = from_dict(ReproParams, {"discovery_seeds": [3, 4]})
    assert r.discovery_seeds == (3, 4)
    a = from_dict(RecognizeParams, {"align": {"skip_occluded_bounds": False}})
    assert a.align.skip_occluded_bounds is False


def test_a_wrong_type_in_a_params_file_is_one_line_before_any_work(tmp_path: Path, discovery_log: Path):
    """It used to pass: `opal run --params` then failed in the shapes stage with scipy's TypeError."""
    f = tmp_path / "p.toml"
    f.write_text('[shapes]\nepsilon = "a"\n')
    r = CliRunner().invoke(app, ["run", str(discovery_log), "--out", str(tmp_path / "out"), "--params", str(f)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.output.strip() == f'opal: error: {f} [shapes]: ShapeParams.epsilon must be a number (in m), not "a"'
    assert not (tmp_path / "out").exists()


def test_a_toml_file_that_is_not_utf8_is_one_line(tmp_path) -> None:
    from stages.params import load_toml

    for name, data in (("bin.toml", b"\xff\xfe\x00garbage"), ("utf16.toml", "delta_I = 0.4\n".encode("utf-16"))):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=f"{name}: not valid TOML \\(not UTF-8 text: byte 0 is 0xff\\)"):
            load_toml(tmp_path / name)


def test_discovery_params_from_a_file_of_run_tables_are_all_checked(tmp_path) -> None:
    """`--params` of a section: top-level keys, or a file of `opal run`'s tables (its [discovery] used);
    in the latter an unknown table or a key beside the tables is refused, not dropped."""
    from stages.discovery_params import load_params

    f = tmp_path / "p.toml"
    f.write_text("delta_I = 0.4\n")
    assert load_params(f).delta_I == 0.4
    f.write_text("[discovery]\ndelta_I = 0.4\n[shapes]\nepsilon = 0.06\n")
    assert load_params(f).delta_I == 0.4
    for text, line in (("delta_I = 0.4\n[discovery]\ndelta_T = 1.0\n", r"p.toml: delta_I is a key beside the tables"),
                       ("[discovery]\ndelta_T = 1.0\n[shapes]\nnot_a_param = 1\n", "not_a_param"),
                       ("[shapes]\nepsilon = 0.06\n", r"p.toml: no \[discovery\] table \(only \[shapes\]\)")):
        f.write_text(text)
        with pytest.raises(ParameterError, match=line):
            load_params(f)


def test_a_trial_gap_of_zero_is_refused() -> None:
    from stages.filters import FilterParams

    for gap in (0.0, -1.0, float("nan")):
        with pytest.raises(ParameterError, match="FilterParams.trial_gap_s"):
            FilterParams(trial_gap_s=gap)
    assert FilterParams(trial_gap_s=0.5).trial_gap_s == 0.5


def test_ranges_are_closed_at_both_ends_and_check_every_element_of_a_tuple() -> None:
    from simulator.robot import RobotParams

    # RobotParams.radius has the range [0.05, 1.0] m: both ends are allowed, a hair beyond is not
    assert RobotParams(radius=0.05).radius == 0.05 and RobotParams(radius=1.0).radius == 1.0
    with pytest.raises(ParameterError, match=r"RobotParams\.radius = 1\.000001 is above its maximum 1\.0 m"):
        RobotParams(radius=1.000001)
    # seeds have a minimum of 0: the second element is checked too
    with pytest.raises(ParameterError, match=r"ReproParams\.discovery_seeds = -2 is below its minimum 0"):
        ReproParams(discovery_seeds=(1, -2))


def test_a_ranged_field_refuses_what_is_not_a_number() -> None:
    # from_dict refuses these from a file; a Python caller reaches validate() directly
    from simulator.robot import RobotParams

    for bad in (False, "0.2", None):
        with pytest.raises(ParameterError, match=rf"RobotParams\.radius = {bad!r} is not a number"):
            RobotParams(radius=bad)
    with pytest.raises(ParameterError, match=r"ReproParams\.discovery_seeds = True is not a number"):
        ReproParams(discovery_seeds=(1, True))
    assert RobotParams(radius=np.float32(0.25)).radius == np.float32(0.25)   # numpy scalars are numbers


def test_a_pure_number_has_no_unit_in_the_messages():
    """δ_C is a fraction (unit "1"): "above its maximum 1.0", not "1.0 1"; "(in 1)" is not written either."""
    with pytest.raises(ParameterError) as err:
        from_dict(ShapeParams, {"delta_C": 5.0}, source="p.toml")
    assert str(err.value) == "p.toml: ShapeParams.delta_C = 5.0 is above its maximum 1.0"
    with pytest.raises(ParameterError) as err:
        from_dict(ShapeParams, {"delta_C": "a"}, source="p.toml")
    assert str(err.value) == 'p.toml: ShapeParams.delta_C must be a number, not "a"'
    with pytest.raises(ParameterError, match=r"ShapeParams.epsilon must be a number \(in m\)"):
        from_dict(ShapeParams, {"epsilon": "a"}, source="p.toml")
