"""glibc's malloc thresholds while a stage runs (stages.heap): parsed from the environment, lifted
and restored, measured by the page faults of a loop over large arrays."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from stages.heap import DEFAULT_THRESHOLD, fixed_thresholds

REPO = Path(__file__).resolve().parents[2]
glibc_only = pytest.mark.skipif(not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
                                reason="mallopt is glibc's")


def test_an_environment_without_malloc_variables_fixes_nothing():
    assert fixed_thresholds({}) is None
    assert fixed_thresholds({"GLIBC_TUNABLES": "glibc.pthread.rseq=0", "MALLOC_ARENA_MAX": "2"}) is None


def test_the_variables_and_tunables_that_fix_the_thresholds():
    assert fixed_thresholds({"MALLOC_TRIM_THRESHOLD_": "65536"}) == {"trim": 65536, "mmap": DEFAULT_THRESHOLD}
    # any of the four turns adaptation off; the unset thresholds are glibc's initial 128 KiB
    assert fixed_thresholds({"MALLOC_TOP_PAD_": "0"}) == {"trim": DEFAULT_THRESHOLD, "mmap": DEFAULT_THRESHOLD}
    tunables = "glibc.malloc.mmap_threshold=262144:glibc.malloc.trim_threshold=0x100000"
    assert fixed_thresholds({"GLIBC_TUNABLES": tunables}) == {"trim": 1 << 20, "mmap": 262144}
    # the variable wins over its tunable
    assert fixed_thresholds({"MALLOC_TRIM_THRESHOLD_": "4096", "GLIBC_TUNABLES": "glibc.malloc.trim_threshold=8192"}
                            ) == {"trim": 4096, "mmap": DEFAULT_THRESHOLD}
    assert fixed_thresholds({"MALLOC_MMAP_MAX_": "junk"}) == {"trim": DEFAULT_THRESHOLD, "mmap": DEFAULT_THRESHOLD}


PROBE = textwrap.dedent("""
    import json, resource, numpy as np
    from stages.heap import reusable_heap

    def faults():  # minor page faults of 40 allocations of a 2 MiB array, each freed at once
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(40):
            a = np.ones(1 << 18)
            del a
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0

    out = {"before": faults()}
    with reusable_heap() as outer:
        out["outer"] = outer
        with reusable_heap() as inner:
            out["inner"] = inner
            out["nested"] = faults()
        out["after_inner"] = faults()  # the outer use still holds
    out["after"] = faults()

    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize()

    r0 = rss()
    with reusable_heap():
        held = [np.ones(1 << 17) for _ in range(200)]  # 200 MiB in 1 MiB arrays: heap memory while lifted
        pin = np.ones(1000)  # above them, so freeing them cannot shrink the heap from its top
        out["grown"] = rss() - r0
        del held
    out["kept"] = rss() - r0  # what leaving gave back to the system
    del pin
    print(json.dumps(out))
""")


def _python(code: str, env: dict[str, str]) -> str:
    """The output of ``code`` in a fresh interpreter started with ``env`` and no other malloc setting."""
    keep = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**keep, **env}, capture_output=True, text=True,
                          timeout=60, check=True).stdout


def _probe(env: dict[str, str]) -> dict[str, int]:
    return json.loads(_python(PROBE, env))


@glibc_only
def test_a_fixed_trim_threshold_faults_every_large_array_in_afresh_until_lifted():
    pages = 40 * (1 << 21) // os.sysconf("SC_PAGE_SIZE")
    got = _probe({"MALLOC_TRIM_THRESHOLD_": "65536"})  # a Dask nanny's setting
    assert got["outer"] is True and got["inner"] is True
    assert got["before"] >= 0.9 * pages          # each array: fresh pages from mmap
    assert got["nested"] < 0.1 * pages           # lifted: heap memory reused
    assert got["after_inner"] < 0.1 * pages
    assert got["after"] >= 0.9 * pages           # restored when the last use leaves
    assert got["grown"] > 190 << 20 and got["kept"] < 10 << 20  # and the freed heap returned (malloc_trim)


@glibc_only
def test_a_variable_set_after_the_process_started_does_not_count():
    # what a Dask nanny does to the process that starts a LocalCluster: that process's malloc never read it
    code = ("import os; os.environ['MALLOC_TRIM_THRESHOLD_'] = '65536'\n"
            "from stages.heap import fixed_thresholds, lifts_here; print(fixed_thresholds(), lifts_here())")
    assert _python(code, {}).split() == ["None", "False"]


@glibc_only
def test_without_the_variable_nothing_changes_and_glibc_adapts_itself():
    pages = 40 * (1 << 21) // os.sysconf("SC_PAGE_SIZE")
    got = _probe({})
    assert got["outer"] is False and got["inner"] is False
    assert max(got["nested"], got["after_inner"], got["after"]) < 0.1 * pages


MMAPPED = textwrap.dedent("""
    import ctypes, json
    from stages.heap import reusable_heap

    class Mallinfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                    "fsmblks", "uordblks", "fordblks", "keepcost")]

    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = Mallinfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]

    def mmapped(size):  # whether malloc serves a block of `size` bytes with pages of its own
        h0 = libc.mallinfo2().hblks
        p = libc.malloc(size)
        h1 = libc.mallinfo2().hblks
        libc.free(p)
        return h1 > h0

    out = {"before": [mmapped(96 << 10), mmapped(192 << 10)]}
    with reusable_heap():
        out["lifted"] = [mmapped(96 << 10), mmapped(192 << 10)]
    out["after"] = [mmapped(96 << 10), mmapped(192 << 10)]
    print(json.dumps(out))
""")


@glibc_only
def test_leaving_restores_each_threshold_to_its_own_value():
    """MALLOC_TRIM_THRESHOLD_=65536 alone leaves the mmap threshold at glibc's initial 128 KiB: a
    96 KiB block comes from the heap and a 192 KiB one is mmapped, before the lift and after it
    (restoring the mmap threshold to the trim value, 64 KiB, would mmap the 96 KiB block too)."""
    got = json.loads(_python(MMAPPED, {"MALLOC_TRIM_THRESHOLD_": "65536"}))
    assert got == {"before": [False, True], "lifted": [False, False], "after": [False, True]}


def test_an_environ_with_no_variable_left_falls_back_to_os_environ(monkeypatch):
    # a process title written over /proc/self/environ leaves only NUL bytes: os.environ stands in
    import stages.heap as heap

    class Blank:
        def __init__(self, *_):
            pass

        def read_bytes(self):
            return b"\0" * 64

    monkeypatch.setattr(heap, "Path", Blank)
    assert heap.start_environment() is os.environ
