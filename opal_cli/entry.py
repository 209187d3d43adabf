"""The ``opal`` console script's entry point.

Before anything else it takes SIGINT, SIGTERM and SIGHUP, so that a signal in the 0.3 s the script spends
importing opal's libraries is one line and the shell's code for it (Python's defaults gave an
import's traceback for Ctrl-C and ended silently for SIGTERM). Nothing has been written then, so the
handler just says so and exits. :func:`opal_cli.main.main` replaces it with the command's handlers
(:mod:`opal_cli.interrupts`). Kept free of imports beyond the standard library's smallest.
"""

from __future__ import annotations

import os
import signal

#: what a signal is called in opal's one line, and the shell's code for it
SIGNAL_WORDS = {signal.SIGINT: ("interrupted", 130), signal.SIGTERM: ("terminated", 143),
                signal.SIGHUP: ("hung up", 129)}
BEFORE_START = "before the command started; nothing was written"


def before_start(signum: int, frame: object) -> None:
    word, code = SIGNAL_WORDS[signum]
    os.write(2, f"opal: error: {word} {BEFORE_START}\n".encode())
    os._exit(code)


def main() -> None:
    for s in SIGNAL_WORDS:
        if signal.getsignal(s) is not signal.SIG_IGN:      # ignored by whoever started us: stays ignored
            signal.signal(s, before_start)
    from opal_cli.main import main as opal_main

    opal_main()


if __name__ == "__main__":
    main()
