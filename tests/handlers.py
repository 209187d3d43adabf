"""A mark for the tests that send SIGINT or SIGTERM to the test process and count on Python's default
handlers being there to replace (opal keeps a signal its caller set to be ignored ignored): they run
with those defaults installed (the ``python_default_signal_handlers`` fixture of ``conftest.py``),
whatever the runner set; a shell's background job without job control starts with SIGINT ignored,
which made them fail, and skipping them there left them unrun."""

from __future__ import annotations

import pytest

default_handlers = pytest.mark.usefixtures("python_default_signal_handlers")
