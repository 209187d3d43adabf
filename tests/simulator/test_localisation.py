import math

import numpy as np
import pytest

from simulator.localisation import LocalisationError, LocalisationParams


def _run(seed, n, dt):
    err = LocalisationError(LocalisationParams(), np.random.default_rng(seed))
    return np.array([err.step(dt) for _ in range(n)])


def test_defaults():
    p = LocalisationParams()
    assert p.heading_sigma == pytest.approx(0.00873, abs=1e-5)
    assert (p.trans_sigma, p.trans_tau, p.heading_tau) == (0.04, 5.0, 1.0)


def test_stationary_std_and_autocorrelation():
    p = LocalisationParams()
    dt = 0.5
    e = _run(1, 60_000, dt)  # 30 000 s: 6000 translation correlation times
    lag = int(round(1.0 / dt))
    for axis, sigma, tau in [(0, p.trans_sigma, p.trans_tau), (1, p.trans_sigma, p.trans_tau),
                             (2, p.heading_sigma, p.heading_tau)]:
        x = e[:, axis]
        assert x.std() == pytest.approx(sigma, rel=0.2)
        r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
        assert r == pytest.approx(math.exp(-1.0 / tau), abs=0.05)


def test_starts_from_stationary_distribution():
    p = LocalisationParams()
    first = np.array([LocalisationError(p, np.random.default_rng(s)).error for s in range(2000)])
    assert first[:, 0].std() == pytest.approx(p.trans_sigma, rel=0.1)
    assert first[:, 2].std() == pytest.approx(p.heading_sigma, rel=0.1)


def test_determinism_with_seed():
    np.testing.assert_array_equal(_run(7, 500, 0.1), _run(7, 500, 0.1))
    assert not np.array_equal(_run(7, 50, 0.1), _run(8, 50, 0.1))


def test_three_normals_per_step_even_for_zero_dt():
    rng = np.random.default_rng(3)
    err = LocalisationError(LocalisationParams(), rng)
    e0 = err.error
    assert err.step(0.0) == e0
    err.step(0.2)
    ref = np.random.default_rng(3)
    ref.standard_normal(9)
    assert rng.bit_generator.state == ref.bit_generator.state


def test_believed_pose_adds_error_and_wraps():
    err = LocalisationError(LocalisationParams(heading_sigma=0.1), np.random.default_rng(0))
    ex, ey, eth = err.error
    b = err.believed((1.0, 2.0, math.pi - 1e-9))
    assert b[0] == pytest.approx(1.0 + ex) and b[1] == pytest.approx(2.0 + ey)
    assert -math.pi <= b[2] < math.pi
    assert math.cos(b[2]) == pytest.approx(math.cos(math.pi + eth))


def test_negative_dt_is_refused():
    # exp(+|dt|/τ) > 1 would make the noise scale sqrt(1 - a²) NaN.
    err = LocalisationError(LocalisationParams(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt must be non-negative, got -0.5"):
        err.step(-0.5)
