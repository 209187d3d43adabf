"""Figures are written atomically: a drawing that fails leaves the earlier PNG and no temporary file."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from stages.background import PERMANENT, RIM, TRANSIENT, UNKNOWN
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


def test_fig_4_1_panel_a_draws_cells_first_seen_after_the_scan_as_unknown() -> None:
    """Before scan 10: a cell free since 5 is transient, one hit at 2 permanent, one hit at 3 and free
    since 20 still permanent; one the robot first saw at 20 (free since then, never hit) was unknown,
    not permanent as its free_since ≥ 10 alone would say; one never seen is unknown."""
    from stages.background import NEVER
    from stages.figures import grid_before
    from stages.individuate import GridArtifact, GridSpec

    fs = np.array([[5, NEVER, 20, NEVER, 20]], dtype=np.int32)
    hs = np.array([[NEVER, 2, NEVER, NEVER, 3]], dtype=np.int32)
    final = np.array([[TRANSIENT, PERMANENT, TRANSIENT, UNKNOWN, TRANSIENT]], dtype=np.int8)
    g = GridArtifact(GridSpec(0.1, 0.0, 0.0, 1, 5), 30, np.zeros((1, 5), np.int16), final, fs,
                     {"params": {"rim": False}}, hs)
    assert grid_before(g, 10).tolist() == [[TRANSIENT, PERMANENT, UNKNOWN, UNKNOWN, PERMANENT]]
    assert grid_before(g, 30).tolist() == [[TRANSIENT, PERMANENT, TRANSIENT, UNKNOWN, TRANSIENT]]
    # rim_of_hits: the rim is held by the neighbours hit and not yet free (cell 1 next to cell 0)
    g.metadata["params"] = {"rim": True, "rim_width": 1, "rim_of_hits": True}
    assert grid_before(g, 10).tolist() == [[RIM, PERMANENT, UNKNOWN, UNKNOWN, PERMANENT]]


def test_fig_4_1_readings_are_the_runs_labels_online_and_in_hindsight(discovery_scans, tmp_path) -> None:
    """Fig. 4.1 (b) labels a scan's readings as the run did: from labels.parquet, so a hindsight run's
    figure shows its final-grid labels, not the online ones the grid's free_since gives."""
    import warnings

    from stages.background import NEVER, transient_since
    from stages.discovery_params import DiscoveryParams
    from stages.figures import _scan_row, figure_readings
    from stages.individuate import individuate, read_grid, read_labels

    scan = 40
    row = _scan_row(discovery_scans, scan)
    seen = {}
    for hindsight in (False, True):
        out = tmp_path / str(hindsight)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            individuate(discovery_scans, out, DiscoveryParams(hindsight=hindsight), force=True)
        g = read_grid(out / "grid.parquet")
        tt = transient_since(g.free_since, True, DiscoveryParams().rim_width)
        _, _, lab = figure_readings(row, scan, g, tt, NEVER if hindsight else scan, out / "labels.parquet")
        wrote = np.asarray(read_labels(out / "labels.parquet")["labels"][scan].as_py())
        assert np.array_equal(lab, wrote[wrote >= 0])
        if not hindsight:   # online, the grid's free_since gives the same labels without the file
            _, _, again = figure_readings(row, scan, g, tt, scan, None)
            assert np.array_equal(again, lab)
        seen[hindsight] = lab
    assert not np.array_equal(seen[False], seen[True])      # the early scans read otherwise in hindsight


def test_fig_4_3_picks_a_complete_model_first_even_one_that_lost_completeness():
    """pick_model: a model complete once (lost_complete_ns ≥ 0) beats a larger one never complete;
    between it and one complete at its end, the one with more snapshots is drawn."""
    from stages.figures_shapes import pick_model

    shapes = {"model_id": [0, 1, 2], "tracker_id": [4, 4, 5], "complete": [False, False, False],
              "lost_complete_ns": [-1, 7, -1], "n_snapshots": [30, 10, 50]}
    assert pick_model(shapes, 4) == 1 and pick_model(shapes) == 1
    shapes["complete"][2] = True
    assert pick_model(shapes) == 2
    shapes["lost_complete_ns"][1], shapes["n_snapshots"][1] = 7, 60
    assert pick_model(shapes) == 1
