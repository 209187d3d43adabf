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
