"""The actions section's figures (stages/figures_actions.py): the threshold panels take the samples and
the ε the learner takes, and both figures are written as PNG files, atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stages.figures_actions import adequacy_figure, threshold_figure, threshold_panels
from stages.learn_actions import learn_action
from tests.stages.test_learn_actions import planted, pushes

PNG = b"\x89PNG\r\n\x1a\n"


def test_threshold_panels_use_the_learners_samples_and_epsilon() -> None:
    seq = planted(1)
    panels = threshold_panels(seq, {("distance", "dec"): 0.19, ("distance", "inc"): 0.19},
                              {("distance", "dec"): "IV", ("distance", "inc"): "III"})
    assert [p.name for p in panels] == ["IV", "III"]
    iv, iii = panels
    act = learn_action(seq, "distance", "dec")
    assert act is not None and iv.choice.epsilon == pytest.approx(act.epsilon)
    # dec thresholds −δ, inc δ: the same changes with opposite signs
    assert np.sort(iv.samples) == pytest.approx(np.sort(-iii.samples))
    # the planted effect is a 0.2 m decrease with 2 cm noise: ε lies between the noise and the effect
    assert 0.05 < iv.choice.epsilon < 0.18 and iv.choice.rule == "minimum"
    assert iv.thesis == 0.19 and iv.unit == "m"


def test_threshold_panels_of_a_vector_filter_threshold_the_norm() -> None:
    seq = pushes(2)
    (v,) = threshold_panels(seq, {("location", "dir"): 0.21}, {("location", "dir"): "V"})
    assert v.samples.min() >= 0
    act = learn_action(seq, "location", "dir[robot_heading]")
    assert act is not None and v.choice.epsilon == pytest.approx(act.epsilon)


def test_figures_are_png_files(tmp_path: Path) -> None:
    seq = planted(3)
    panels = threshold_panels(seq, {("distance", "dec"): 0.19, ("angle", "inc"): 12.0},
                              {("distance", "dec"): "IV", ("angle", "inc"): "I"})
    out = threshold_figure(tmp_path / "t.png", panels, "thresholds")
    assert out.read_bytes()[:8] == PNG
    out = adequacy_figure(tmp_path / "a.png", {"u": [5, 5, 4, 1, 0], "accuracy": [0, 1, 2, 3, 4]}, 5,
                          ["I", "II", "III", "IV", "V"], {"u": "YYYYY", "accuracy": "NNNNN"}, "Table 6.3")
    assert out.read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "t.png"]     # no temporary left
