"""A mark for the tests that send SIGINT or SIGTERM to the test process and count on Python's default
handlers being there to replace (opal keeps a signal its caller set to be ignored ignored)."""

from __future__ import annotations

import signal

import pytest

default_handlers = pytest.mark.skipif(
    signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    or signal.getsignal(signal.SIGINT) is not signal.default_int_handler,
    reason="the test runner handles or ignores SIGINT or SIGTERM itself (a shell's background job "
           "without job control starts with SIGINT ignored)")
