"""Shared fixtures: small simulated logs, made once per test session."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def discovery_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 s of the discovery scenario, seed 1."""
    from simulator.scenario import simulate

    out = tmp_path_factory.mktemp("logs") / "discovery.mcap"
    simulate("discovery", 1, out, duration=30.0)
    return out


@pytest.fixture(scope="session")
def discovery_scans(discovery_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stages.ingest import ingest

    out = tmp_path_factory.mktemp("scans") / "scans.parquet"
    ingest(discovery_log, out)
    return out


@pytest.fixture
def python_default_signal_handlers() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP as Python starts with them (``default_int_handler``, ``SIG_DFL``) for the
    test, the runner's own again afterwards (see ``tests/handlers.py``)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)      # (a runner under nohup ignores it)
    try:
        yield
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
