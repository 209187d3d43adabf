"""SIGINT and SIGTERM in opal's main process (:mod:`opal_cli.interrupts`): raised as exceptions that
unwind the command, never in the middle of an import, and a repeat of the same request ignored."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from opal_cli.interrupts import REPEAT_S, signals_raised_between_imports
from stages.errors import Terminated
from stages.signals import signals_held
from tests.handlers import default_handlers

pytestmark = default_handlers

BOTH = {signal.SIGINT, signal.SIGTERM}


def _wait_for_signal(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(0.01)


def test_sigterm_unwinds_as_terminated_and_the_defaults_come_back():
    with pytest.raises(Terminated):
        with signals_raised_between_imports():
            os.kill(os.getpid(), signal.SIGTERM)
            _wait_for_signal(5.0)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert issubclass(Terminated, KeyboardInterrupt)     # every clean-up for Ctrl-C runs for it too


def test_sighup_unwinds_as_terminated_and_is_said_hung_up():
    """A closed terminal or ssh session (SIGHUP) ended opal by Python's default, on the spot: its
    temporary files stayed beside the outputs. It now unwinds as SIGTERM does, said as "hung up"."""
    from opal_cli.interrupts import said_as

    with pytest.raises(Terminated) as caught:
        with signals_raised_between_imports():
            os.kill(os.getpid(), signal.SIGHUP)
            _wait_for_signal(5.0)
    assert caught.value.signum == signal.SIGHUP and said_as(caught.value) == ("hung up", 129)
    assert said_as(Terminated()) == ("terminated", 143) and said_as(KeyboardInterrupt()) == ("interrupted", 130)
    assert signal.getsignal(signal.SIGHUP) is signal.SIG_DFL


def test_a_signal_during_an_import_is_raised_once_the_import_is_done(tmp_path: Path, monkeypatch):
    """A module that is sent Ctrl-C half-way through its import still finishes it; the interrupt comes
    right after. (Python's own handler raised it inside the import: the module was never made.)"""
    (tmp_path / "opal_test_slow_import.py").write_text(
        "import os, signal, time\n"
        "os.kill(os.getpid(), signal.SIGINT)\n"
        "for _ in range(30):\n"
        "    time.sleep(0.01)\n"
        "done = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "opal_test_slow_import", raising=False)
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with signals_raised_between_imports():
            import opal_test_slow_import  # noqa: F401
            reached.append("after the import")
            _wait_for_signal(10.0)
            reached.append("never")
    assert reached == ["after the import"]
    assert sys.modules["opal_test_slow_import"].done


def test_a_signal_deferred_when_the_command_ends_is_raised_at_its_end(tmp_path: Path, monkeypatch):
    (tmp_path / "opal_test_slow_import2.py").write_text(
        "import os, signal, time\nos.kill(os.getpid(), signal.SIGTERM)\ntime.sleep(0.2)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "opal_test_slow_import2", raising=False)
    with pytest.raises(Terminated):
        with signals_raised_between_imports():
            import opal_test_slow_import2  # noqa: F401
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def _interrupted_then_again(after: float, cleaned: list[str]) -> None:
    """SIGINT, and in the clean-up it starts, SIGINT again ``after`` seconds later; then the clean-up
    ends (``cleaned`` records it)."""
    with signals_raised_between_imports():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            _wait_for_signal(5.0)
        except KeyboardInterrupt:
            _wait_for_signal(after)
            os.kill(os.getpid(), signal.SIGINT)
            _wait_for_signal(0.2)
            cleaned.append(f"after {after}")
            raise


def test_the_same_request_twice_is_raised_once_and_a_later_one_again():
    """``timeout`` signals the command and its process group: two SIGINTs at once; the second must not
    cut the first one's clean-up short. One sent after REPEAT_S (the user presses Ctrl-C again) is a
    new request and cuts it."""
    cleaned: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        _interrupted_then_again(0.0, cleaned)        # the copy for the process group
    assert cleaned == ["after 0.0"]
    with pytest.raises(KeyboardInterrupt):
        _interrupted_then_again(REPEAT_S + 0.1, cleaned)
    assert cleaned == ["after 0.0"]


def test_a_held_step_takes_a_signal_after_it_even_one_another_thread_received():
    """Blocking SIGINT in the main thread does not keep its handler out: the kernel gives it to another
    thread, and Python runs the handler in the main thread at its next instruction. That cut a pool's
    process start in two (the process ran on with no parent); signals_held records it and replays it."""
    import threading

    from stages.signals import signals_held

    go, sent = threading.Event(), threading.Event()

    def other() -> None:              # a thread made before the step: SIGINT is not blocked in it
        go.wait(10)
        signal.raise_signal(signal.SIGINT)
        sent.set()

    t = threading.Thread(target=other, daemon=True)
    t.start()
    steps = []
    with pytest.raises(KeyboardInterrupt):
        with signals_raised_between_imports():             # opal's handler, which a held step defers
            with signals_held():
                go.set()
                assert sent.wait(10)
                _wait_for_signal(0.2)                   # the handler would have run by now
                steps.append("the step ran to its end")
    assert steps == ["the step ran to its end"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def _after_a_finished_command(lines: str) -> str:
    """A script running :func:`opal_cli.main.main` whose command (one that ``handled`` wraps) has
    finished, then ``lines`` (Python, indented 4), before main's exit."""
    return ("import os, signal, subprocess, sys, time\n"
            "import opal_cli.main as m\n"
            "from opal_cli.app import handled\n"
            "@handled\n"
            "def command():\n"
            "    return 0\n"
            "def run(*a, **k):\n"
            "    command()\n"
            + lines +
            "    return 0\n"
            "m.run = run\n"
            "m.main()\n")


def _script(body: str, **kw: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", body], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1], **kw)  # type: ignore[call-overload]


def test_the_console_script_says_a_signal_at_every_stage_of_its_life():
    """opal_cli.entry holds SIGINT and SIGTERM from its first instant: SIGTERM while opal's libraries
    import (it ended the process silently, -15); a signal while Typer parses the command line (Typer made
    it a silent exit 130); and one after the command finished is ignored (Python's default ended the
    process by the signal while it shut down, with no word, though its outputs were complete)."""
    during_import = ("import os, signal, sys\n"
                     "class Boom:\n"
                     "    def find_spec(self, name, path, target=None):\n"
                     "        if name == 'opal_cli.cmd_evaluate':\n"
                     "            os.kill(os.getpid(), signal.SIGTERM)\n"
                     "sys.meta_path.insert(0, Boom())\n"
                     "sys.argv = ['opal', '--version']\n"
                     "from opal_cli.entry import main\n"
                     "main()\n")
    r = _script(during_import)
    assert (r.returncode, r.stderr, r.stdout) == (
        143, "opal: error: terminated before the command started; nothing was written\n", ""), r.stderr
    # a command of Typer's that is not a handled one of ours: outside handled, as Typer is while it parses
    while_parsing = ("import os, signal, sys, time\n"
                     "import opal_cli.main as m\n"
                     "@m.app.command('parse-probe')\n"
                     "def probe():\n"
                     "    os.kill(os.getpid(), signal.SIGINT)\n"
                     "    time.sleep(5)\n"
                     "sys.argv = ['opal', 'parse-probe']\n"
                     "from opal_cli.entry import main\n"
                     "main()\n")
    r = _script(while_parsing)
    assert (r.returncode, r.stderr) == (
        130, "opal: error: interrupted before the command started; nothing was written\n"), r.stderr
    after_the_command = _after_a_finished_command("    os.kill(os.getpid(), signal.SIGTERM)\n"
                                                  "    os.kill(os.getpid(), signal.SIGINT)\n"
                                                  "    time.sleep(0.3)\n")
    r = _script(after_the_command)
    assert (r.returncode, r.stderr) == (0, ""), r.stderr
    # signals are ignored while the process exits, but a shutdown that hangs (a thread that will not end)
    # is ended after EXIT_GRACE_S (30 s; 1.5 s here), with the command's code
    hangs = after_the_command.replace(
        "    os.kill(os.getpid(), signal.SIGTERM)\n    os.kill(os.getpid(), signal.SIGINT)\n    time.sleep(0.3)\n",
        "    import threading\n"
        "    threading.Thread(target=time.sleep, args=(60,)).start()\n"
        "    threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()\n").replace(
        "m.run = run\n", "m.run = run\nm.EXIT_GRACE_S = 1.5\n")
    assert hangs.count("EXIT_GRACE_S") == 1 and "Timer" in hangs
    t0 = time.monotonic()
    r = _script(hangs)
    assert (r.returncode, r.stderr) == (0, "opal: error: still exiting 1.5 s after the command finished; ended\n")
    assert time.monotonic() - t0 < 30


def test_held_steps_under_a_storm_of_signals_leave_nothing_blocked_or_lost():
    """A thread sends SIGINT every 0.2 ms to a handler that defers to held steps and raises otherwise,
    around 1.5 s of held steps (in a process of its own: such a handler raises anywhere). No held step
    is cut short, the mask is as it was, and the signals keep coming through between the steps."""
    body = ("import os, signal, threading, time\n"
            "from stages.signals import deferred, signals_held\n"
            "armed, cut_inside = False, 0\n"
            "def handler(signum, frame):\n"       # opal's kind: defers; raises once per arming
            "    global armed\n"
            "    if deferred(signum):\n"
            "        return\n"
            "    if armed:\n"
            "        armed = False\n"
            "        raise KeyboardInterrupt\n"
            "stop, go = threading.Event(), threading.Event()\n"
            "def hammer():\n"
            "    go.wait()\n"
            "    while not stop.is_set():\n"
            "        signal.raise_signal(signal.SIGINT)\n"
            "        time.sleep(0.0002)\n"
            "t = threading.Thread(target=hammer, daemon=True)\n"
            "t.start()\n"
            "signal.signal(signal.SIGINT, handler)\n"
            "go.set()\n"
            "deadline, n, raised = time.monotonic() + 1.5, 0, 0\n"
            "while time.monotonic() < deadline:\n"
            "    try:\n"
            "        armed = True\n"
            "        with signals_held():\n"
            "            inside = True\n"
            "            for _ in range(200):\n"
            "                pass\n"
            "            inside = False\n"
            "            n += 1\n"
            "        armed = False\n"
            "    except KeyboardInterrupt:\n"
            "        raised += 1\n"
            "        cut_inside += inside\n"
            "        inside = False\n"
            "stop.set()\n"
            "t.join(5)\n"
            "time.sleep(0.05)\n"
            "blocked = signal.pthread_sigmask(signal.SIG_BLOCK, set())\n"
            "print(sorted(int(x) for x in blocked & {signal.SIGINT, signal.SIGTERM}), cut_inside,\n"
            "      signal.getsignal(signal.SIGINT) is handler, n > 100, raised > 10, flush=True)\n"
            "os._exit(0)\n")
    r = _script(body)
    assert (r.returncode, r.stdout) == (0, "[] 0 True True True\n"), (r.stdout, r.stderr[-2000:])


# --- from a mutation audit: what no test pinned down -----------------------------------------------

def _probe_sending(sig: str, seconds: float) -> str:
    """A console-script run (through opal_cli.entry) of a command `probe` that sends itself ``sig``,
    then sleeps ``seconds`` and prints "unwound" as it unwinds."""
    return ("import os, signal, sys, time\n"
            "import opal_cli.main as m\n"
            "from opal_cli.app import handled\n"
            "@m.app.command('probe')\n"
            "@handled\n"
            "def probe():\n"
            "    try:\n"
            f"        os.kill(os.getpid(), signal.{sig})\n"
            f"        time.sleep({seconds})\n"
            "    finally:\n"
            "        print('unwound', flush=True)\n"
            "sys.argv = ['opal', 'probe']\n"
            "from opal_cli.entry import main\n"
            "main()\n")


def test_a_signal_in_a_command_of_the_console_script_is_said_once_as_the_commands():
    """Through opal_cli.entry (before_start installed first), Ctrl-C in a running command unwinds it
    and is said once, as the command's, not 'before the command started' and not twice."""
    body = _probe_sending("SIGINT", 5)
    r = _script(body)
    assert (r.returncode, r.stdout, r.stderr) == (
        130, "unwound\n",
        "opal: error: interrupted; no file was left half-written\n")


def test_a_hangup_in_a_command_is_said_once_and_ignored_under_nohup():
    """SIGHUP in a running command unwinds it (its finally runs) and is said once, exit 129; under
    nohup (SIGHUP ignored by whoever started opal) it changes nothing."""
    body = _probe_sending("SIGHUP", 2)
    r = _script(body)
    assert (r.returncode, r.stdout, r.stderr) == (
        129, "unwound\n", "opal: error: hung up; no file was left half-written\n")
    r = _script(body, preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    assert (r.returncode, r.stdout, r.stderr) == (0, "unwound\n", ""), (r.returncode, r.stderr)


def test_a_signal_the_parent_ignores_stays_ignored():
    """`opal ... &` in a script, or nohup: SIGINT ignored by whoever started opal stays ignored."""
    body = ("import os, signal, sys\n"
            "class Boom:\n"
            "    def find_spec(self, name, path, target=None):\n"
            "        if name == 'opal_cli.cmd_evaluate':\n"
            "            os.kill(os.getpid(), signal.SIGINT)\n"
            "sys.meta_path.insert(0, Boom())\n"
            "sys.argv = ['opal', '--version']\n"
            "from opal_cli.entry import main\n"
            "main()\n")
    r = _script(body, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert r.returncode == 0 and r.stderr == "" and r.stdout.strip(), (r.returncode, r.stderr)


def test_signals_through_the_interpreters_shutdown_do_not_end_a_finished_command():
    """SIGTERM sent over and over from the command's end to the process's exit: exit 0, no word."""
    body = _after_a_finished_command(
        "    hammer = ('import os, sys, time\\nend = time.monotonic() + 3\\nfirst = True\\n'\n"
        "              'while os.getppid() == int(sys.argv[1]) and time.monotonic() < end:\\n'\n"
        "              '    os.kill(int(sys.argv[1]), 15)\\n'\n"
        "              '    if first: open(sys.argv[2], \"w\").close(); first = False\\n')\n"
        "    import tempfile\n"
        "    ready = os.path.join(tempfile.mkdtemp(), 'ready')\n"
        "    subprocess.Popen([sys.executable, '-S', '-c', hammer, str(os.getpid()), ready],\n"
        "                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
        "    end = time.monotonic() + 30\n"
        "    while not os.path.exists(ready) and time.monotonic() < end:   # (signalled before it returns)\n"
        "        time.sleep(0.01)\n"
        "    time.sleep(0.1)\n")
    for _ in range(3):
        r = _script(body)
        assert (r.returncode, r.stderr) == (0, ""), r


def test_a_later_request_during_an_import_is_raised_at_once_and_the_first_not_again(tmp_path: Path, monkeypatch):
    """Ctrl-C during an import is deferred; Ctrl-C again more than REPEAT_S later is raised at once
    (inside the import); the deferred first one is then not raised a second time into the clean-up."""
    (tmp_path / "opal_test_slow_import3.py").write_text(
        "import os, signal, time\n"
        "os.kill(os.getpid(), signal.SIGINT)\n"
        f"time.sleep({REPEAT_S + 0.3})\n"
        "os.kill(os.getpid(), signal.SIGINT)\n"
        "time.sleep(1.0)\n"
        "done = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "opal_test_slow_import3", raising=False)
    events: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        with signals_raised_between_imports():
            try:
                import opal_test_slow_import3  # noqa: F401
                events.append("imported")
            except KeyboardInterrupt:
                events.append("interrupted")
                _wait_for_signal(1.0)
                events.append("cleaned")
                raise
    assert events == ["interrupted", "cleaned"]


# --- stages/signals.py -------------------------------------------------------------------------------

def test_a_held_step_blocks_both_signals_and_unblocks_them_after():
    """A process started in a held step inherits SIGINT and SIGTERM blocked (_worker_start unblocks SIGTERM)."""
    with signals_held():
        assert BOTH <= signal.pthread_sigmask(signal.SIG_BLOCK, set())
    assert not BOTH & signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_a_held_step_replays_the_first_signal_that_came_during_it():
    go, sent = threading.Event(), threading.Event()

    def other() -> None:
        go.wait(10)
        signal.raise_signal(signal.SIGTERM)
        time.sleep(0.2)
        signal.raise_signal(signal.SIGINT)
        sent.set()

    threading.Thread(target=other, daemon=True).start()
    with pytest.raises(KeyboardInterrupt) as got:
        with signals_raised_between_imports():
            with signals_held():
                go.set()
                while not sent.is_set():        # (polling: the handler runs as each one comes)
                    time.sleep(0.01)
                _wait_for_signal(0.2)
    assert type(got.value) is Terminated       # SIGTERM came first: "terminated", 143


def test_a_held_step_in_another_thread_holds_nothing_back_in_the_main_thread():
    entered, leave = threading.Event(), threading.Event()

    def other() -> None:
        with signals_held():
            entered.set()
            leave.wait(10)

    t = threading.Thread(target=other, daemon=True)
    t.start()
    assert entered.wait(10)
    try:
        t0 = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            with signals_raised_between_imports():
                os.kill(os.getpid(), signal.SIGINT)
                _wait_for_signal(2.0)
        assert time.monotonic() - t0 < 1.0
    finally:
        leave.set()
        try:
            t.join(10)
            _wait_for_signal(0.2)
        except KeyboardInterrupt:
            pass
