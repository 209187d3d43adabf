"""Figures are written atomically: a drawing that fails leaves the earlier PNG and no temporary file."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from stages.evaluate_shapes import _accuracy_figure
from stages.figures import new_figure, save_png
from stages.recognize import dendrogram_figure, shape_hierarchy


@pytest.fixture
def failing_savefig(monkeypatch):
    """Figure.savefig writes half a file, then fails (a full disk, a killed run)."""
    def half(self, fname, *args, **kwargs):
        with open(fname, "wb") as f:
            f.write(b"\x89PNG half")
        raise OSError("disk full")
    monkeypatch.setattr(Figure, "savefig", half)


def _earlier(tmp_path):
    out = tmp_path / "fig.png"
    out.write_bytes(b"earlier result")
    return out


def test_save_png_writes_a_png_at_its_dpi(tmp_path) -> None:
    fig = new_figure(2, 1)
    fig.add_subplot(1, 1, 1).plot([0, 1], [0, 1])
    out = save_png(fig, tmp_path / "a.png", dpi=50)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(data[16:20], "big") == 100   # IHDR width: 2 in × 50 dpi
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]


def test_save_png_keeps_the_earlier_file_when_drawing_fails(tmp_path, failing_savefig) -> None:
    out = _earlier(tmp_path)
    with pytest.raises(OSError, match="disk full"):
        save_png(new_figure(2, 1), out)
    assert out.read_bytes() == b"earlier result"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]


def test_dendrogram_and_shapes_figures_are_atomic(tmp_path, failing_savefig) -> None:
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    Z = shape_hierarchy(np.linalg.norm(X[:, None] - X[None], axis=-1))
    out = _earlier(tmp_path)
    with pytest.raises(OSError, match="disk full"):
        dendrogram_figure(Z, ["a", "b", "c"], path=out)
    with pytest.raises(OSError, match="disk full"):
        _accuracy_figure(out, {"f_C": (0.9, 0.05)}, "NN accuracy")
    assert out.read_bytes() == b"earlier result"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]
