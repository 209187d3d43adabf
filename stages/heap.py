"""glibc's malloc thresholds while a stage runs.

glibc serves a block above its *mmap threshold* with fresh pages of its own (``mmap``) and gives them
back on ``free``; below it, from the heap, which it shrinks only past its *trim threshold*. By default
both thresholds adapt: freeing a large mmapped block raises the mmap threshold to its size (up to
32 MiB on 64-bit systems) and the trim threshold to twice that, so a loop that allocates and frees the
same megabyte-sized arrays soon reuses heap memory. Setting any of ``MALLOC_TRIM_THRESHOLD_``,
``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TOP_PAD_`` or ``MALLOC_MMAP_MAX_`` (or their ``GLIBC_TUNABLES``)
turns that adaptation off (mallopt(3)). A Dask nanny starts its workers with
``MALLOC_TRIM_THRESHOLD_=65536``, so there every array above 128 KiB is page-faulted in afresh: one
classification against a class set took 7.8 s instead of 3.6 s (1.49 million minor page faults
against 32,000; with the lift below, 3.5 s and 12,500).

:func:`reusable_heap` sets, for as long as a stage runs, the thresholds glibc's own adaptation
reaches (mmap 32 MiB, trim 64 MiB) and afterwards restores the ones the environment set and returns
the freed heap to the system (``malloc_trim``), which is what the setting asked for. Elsewhere (no
such variable, or not glibc) it does nothing. Allocation never changes a result.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
import sys
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path

#: mallopt(3) parameter numbers (glibc's malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -2, -3, -4
#: the thresholds glibc's dynamic adjustment stops at on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX), bytes
ADAPTED_MMAP_THRESHOLD = 32 * 1024 * 1024
ADAPTED_TRIM_THRESHOLD = 2 * ADAPTED_MMAP_THRESHOLD
#: glibc's initial thresholds, bytes (what an unset variable stands for once adaptation is off)
DEFAULT_THRESHOLD = 128 * 1024

#: the variables that turn glibc's adaptation off, with their GLIBC_TUNABLES names
FIXING_VARIABLES = {"MALLOC_TRIM_THRESHOLD_": "glibc.malloc.trim_threshold",
                    "MALLOC_MMAP_THRESHOLD_": "glibc.malloc.mmap_threshold",
                    "MALLOC_TOP_PAD_": "glibc.malloc.top_pad",
                    "MALLOC_MMAP_MAX_": "glibc.malloc.mmap_max"}


def start_environment() -> Mapping[str, str]:
    """The environment this process started with, which is what glibc read: ``/proc/self/environ``.
    ``os.environ`` may have changed since (a Dask nanny writes ``MALLOC_TRIM_THRESHOLD_`` into the
    environment of the process that starts it, whose own malloc never saw it); it stands in where
    ``/proc`` is missing or holds no variable (a process title written over it)."""
    try:
        raw = Path("/proc/self/environ").read_bytes()
    except OSError:
        return os.environ
    env = {}
    for item in raw.split(b"\0"):
        key, sep, value = item.partition(b"=")
        if sep and key:
            env[os.fsdecode(key)] = os.fsdecode(value)
    return env or os.environ


def fixed_thresholds(environ: Mapping[str, str] | None = None) -> dict[str, int] | None:
    """The thresholds an environment (default: :func:`start_environment`) fixes (``{"trim": bytes,
    "mmap": bytes}``, an unset one at glibc's initial 128 KiB), or None when it fixes none and glibc
    adapts them itself. A tunable in ``GLIBC_TUNABLES`` counts as its variable; the variable wins
    over it, as in glibc."""
    env = start_environment() if environ is None else environ
    tunables: dict[str, str] = {}
    for item in env.get("GLIBC_TUNABLES", "").split(":"):
        name, _, value = item.partition("=")
        tunables[name.strip()] = value.strip()
    found: dict[str, int] = {}
    for var, tunable in FIXING_VARIABLES.items():
        raw = env.get(var, tunables.get(tunable))
        if raw is None:
            continue
        try:
            found[var] = int(raw, 0)
        except ValueError:
            found[var] = DEFAULT_THRESHOLD  # not a number: counted, at glibc's initial threshold
    if not found:
        return None
    return {"trim": found.get("MALLOC_TRIM_THRESHOLD_", DEFAULT_THRESHOLD),
            "mmap": found.get("MALLOC_MMAP_THRESHOLD_", DEFAULT_THRESHOLD)}


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """glibc, when this process runs on it (None elsewhere: musl, macOS, Windows)."""
    try:
        if not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None:
            return None
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
    except (OSError, ValueError, AttributeError):
        return None
    return libc


@functools.cache
def _lifted() -> dict[str, int] | None:
    """The thresholds this process started with fixed, when :func:`reusable_heap` lifts them here
    (glibc, and a fixing variable at start), else None. Read once: neither changes afterwards."""
    fixed = fixed_thresholds()
    return fixed if fixed is not None and _libc() is not None else None


def lifts_here() -> bool:
    """Whether :func:`reusable_heap` changes anything in this process (glibc, thresholds fixed by
    the environment); ``Client.run(lifts_here)`` asks a cluster's workers."""
    return _lifted() is not None


_INT_MAX = 2**31 - 1  # mallopt takes an int
_lock = threading.Lock()
_depth = 0


@contextlib.contextmanager
def reusable_heap() -> Iterator[bool]:
    """Within: glibc's adapted thresholds, when the environment fixed them (yields True), else
    nothing changes (False). Nested or concurrent uses share one setting; the last to leave
    restores the environment's thresholds and trims the heap."""
    global _depth
    fixed, libc = _lifted(), _libc()
    if fixed is None or libc is None:
        yield False
        return
    with _lock:
        if _depth == 0:
            libc.mallopt(M_MMAP_THRESHOLD, ADAPTED_MMAP_THRESHOLD)
            libc.mallopt(M_TRIM_THRESHOLD, ADAPTED_TRIM_THRESHOLD)
        _depth += 1
    try:
        yield True
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                libc.mallopt(M_MMAP_THRESHOLD, min(fixed["mmap"], _INT_MAX))
                libc.mallopt(M_TRIM_THRESHOLD, min(fixed["trim"], _INT_MAX))
                libc.malloc_trim(0)
