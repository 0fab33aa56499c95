"""sgrl.allocator: the Makefile's mimalloc preload starts, and it stops the page faults."""

import json
import os
import subprocess
import sys

import pytest

from sgrl import allocator

# A child that allocates, touches and frees a 64 MiB buffer 20 times (like XLA's
# per-update activation buffers) and reports its allocator and minor page faults.
CHILD = """
import json, resource, numpy as np
from sgrl import allocator
np.ones(1)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    a = np.empty(64 * 2**20, np.uint8)
    a[::4096] = 1
    del a
after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"allocator": allocator.active(), "faults": after - before}))
"""

needs_lib = pytest.mark.skipif(allocator.library() is None or sys.platform != "linux",
                               reason="cmeel-mimalloc is installed on Linux only")


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items()
            if k not in ("LD_PRELOAD", "MIMALLOC_PURGE_DELAY", "SGRL_ALLOCATOR")}


def _child(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,
                         check=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_opt_out_prints_nothing():
    assert allocator.environ({"SGRL_ALLOCATOR": "system"}) == {}
    out = subprocess.run([sys.executable, "-m", "sgrl.allocator"], capture_output=True, text=True,
                         env={**_clean_env(), "SGRL_ALLOCATOR": "system"}, check=True)
    assert out.stdout.strip() == ""


@needs_lib
def test_environ_keeps_an_existing_preload_and_a_users_purge_delay():
    env = allocator.environ({"LD_PRELOAD": "/x/libother.so", "MIMALLOC_PURGE_DELAY": "5"})
    assert env["LD_PRELOAD"] == f"{allocator.library()}:/x/libother.so"
    assert env["MIMALLOC_PURGE_DELAY"] == "5"
    assert allocator.environ({})["MIMALLOC_PURGE_DELAY"] == allocator.PURGE_DELAY


@needs_lib
def test_preload_runs_mimalloc_and_stops_the_page_faults():
    """The Makefile's way (`env $(python -m sgrl.allocator) python ...`) gives mimalloc,
    and a buffer freed and allocated again is not faulted in again."""
    printed = subprocess.run([sys.executable, "-m", "sgrl.allocator"], capture_output=True,
                             text=True, env=_clean_env(), check=True).stdout.split()
    extra = dict(kv.split("=", 1) for kv in printed)
    system = _child({**_clean_env(), "SGRL_ALLOCATOR": "system"})
    mimalloc = _child({**_clean_env(), **extra})
    assert system["allocator"] == "system" and mimalloc["allocator"] == "mimalloc"
    # glibc mmaps and munmaps every 64 MiB buffer, so each round faults it in again:
    # at least once per 2 MiB even where the kernel maps large folios (here: 543
    # faults per round against mimalloc's 33 in all).
    assert system["faults"] >= 20 * 32
    assert mimalloc["faults"] < system["faults"] / 5


@needs_lib
def test_advice_speaks_only_to_a_process_under_glibc_that_could_have_mimalloc():
    code = "from sgrl import allocator; print(repr(allocator.advice()))"

    def advice(env):
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, check=True).stdout.strip()

    extra = dict(kv.split("=", 1) for kv in subprocess.run(
        [sys.executable, "-m", "sgrl.allocator"], capture_output=True, text=True,
        env=_clean_env(), check=True).stdout.split())
    by_hand = advice(_clean_env())  # glibc's malloc, mimalloc installed: says how to get it
    assert "glibc" in by_hand and "env $(python -m sgrl.allocator)" in by_hand
    assert advice({**_clean_env(), **extra}) == "None"  # the Makefile's way
    assert advice({**_clean_env(), "SGRL_ALLOCATOR": "system"}) == "None"  # opted out
