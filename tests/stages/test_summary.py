"""Where `opal demo` draws its figures: from the scans' own times, whatever the laser's rate."""

from __future__ import annotations

import numpy as np
import pytest

from stages.summary import demo_window


@pytest.mark.parametrize("hz", [5.0, 12.0, 40.0])
def test_the_window_ends_at_75_s_at_any_scan_rate(hz: float):
    t = (1_700_000_000 * 10**9 + np.arange(int(200 * hz)) * (1e9 / hz)).astype(np.int64)
    scan, t_from, t_to = demo_window(t)
    assert (t[scan] - t[0]) / 1e9 <= 75.0 < (t[scan + 1] - t[0]) / 1e9
    assert t_to == pytest.approx(75.0, abs=1.0 / hz)
    assert t_from == pytest.approx(t_to - 20.0)


def test_a_short_log_gives_its_last_scan_and_last_20_s():
    t = (np.arange(360) * (1e9 / 12)).astype(np.int64)    # 30 s at 12 Hz
    scan, t_from, t_to = demo_window(t)
    assert scan == 359
    assert t_to == pytest.approx(359 / 12)
    assert t_from == pytest.approx(359 / 12 - 20.0)
    assert demo_window(t[:5]) == (4, 0.0, pytest.approx(4 / 12))


def test_no_scans_is_an_error():
    with pytest.raises(ValueError, match="no scans"):
        demo_window(np.array([], dtype=np.int64))


def test_summarise_a_hand_built_scan_table(tmp_path):
    """Five scans 0.5 s apart (4 intervals in 2 s: 2 Hz), four beams from −45° by 30° (the last at
    +45°), ranges 1, 2, no return, 4 (75 % returns, median 2 m), the laser 1 m further each scan
    (4 m), labels static, entity 1, no return, entity 2, localisation errors 0, 1, 1, 2, 10 cm."""
    import pyarrow as pa

    from stages.artifacts import write_table
    from stages.ingest import SCAN_SCHEMA
    from stages.summary import summarise

    n = 5
    x = np.arange(n, dtype=float)
    t = pa.table({"time_ns": pa.array(np.arange(n) * 500_000_000, pa.int64()), "pose_x": x, "pose_y": np.zeros(n),
                  "pose_theta": np.zeros(n), "angle_min": np.full(n, -np.pi / 4),
                  "angle_increment": np.full(n, np.pi / 6), "range_max": np.full(n, 10.0),
                  "ranges": pa.array([[1.0, 2.0, np.inf, 4.0]] * n, pa.list_(pa.float32())),
                  "true_pose_x": x + [0.0, 0.01, 0.01, 0.02, 0.10], "true_pose_y": np.zeros(n),
                  "true_pose_theta": np.zeros(n), "beam_labels": pa.array([[0, 1, -1, 2]] * n, pa.list_(pa.int32()))})
    path = write_table(t, tmp_path / "scans.parquet", SCAN_SCHEMA, "scans")
    assert summarise(path) == [
        "scans: 5 over 2.0 s (2.0 Hz)",
        "beams: 4-4 per scan, field of view -45.0..45.0 deg, range max 10.0 m",
        "returns: 75.0% of beams, median range 2.00 m",
        "laser path: 4.0 m",
        "beam labels: 25.0% static world, 50.0% on 2 movable entities, 25.0% no return",
        "localisation error: median 1.0 cm, max 10.0 cm"]
