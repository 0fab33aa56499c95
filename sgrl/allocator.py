"""The memory allocator sgrl's commands run under: mimalloc, preloaded by the Makefile.

XLA's CPU backend allocates each large activation buffer of an update (a conv
layer at batch 64 is 52 MB) afresh on every call. glibc's malloc serves blocks
that large with ``mmap`` and returns them with ``munmap``, so every update
page-faults its whole working set back in (about 36,000 minor page faults per `dqn`
update here; glibc's ``mmap_threshold`` tunable tops out at 32 MiB, below these
buffers, so tuning glibc does not help). mimalloc keeps freed segments mapped;
with ``MIMALLOC_PURGE_DELAY=-1`` it never hands them back to the OS, so the
buffers stay faulted in across updates. ``make bench`` measures both
allocators in one run (``bench_learner --allocators``).

An allocator has to be chosen before a process starts, so this module does not
switch it; the Makefile prefixes its commands with ``$(python -m sgrl.allocator)``,
which prints the variables below. Run a command by hand the same way::

    env $(.venv/bin/python -m sgrl.allocator) .venv/bin/python -m sgrl.train ...

``SGRL_ALLOCATOR=system`` opts out (prints nothing). The library comes from the
``cmeel-mimalloc`` wheel (Linux); where it is missing, nothing is printed and
the system allocator is used. The allocator changes speed and resident memory
(freed memory stays with the process), never a result.
"""

import os
import sys
import sysconfig
from pathlib import Path

PURGE_DELAY = "-1"  # never return freed segments to the OS (see the module docstring)


def library() -> Path | None:
    """The mimalloc shared library installed by ``cmeel-mimalloc``, or None."""
    for key in ("purelib", "platlib"):
        lib = Path(sysconfig.get_paths()[key]) / "cmeel.prefix" / "lib"
        for name in ("libmimalloc.so.3", "libmimalloc.so"):
            if (lib / name).is_file():
                return lib / name
    return None


def environ(env: dict | None = None) -> dict[str, str]:
    """The variables that make a new process run under mimalloc ({} to opt out)."""
    env = os.environ if env is None else env
    lib = library()
    if env.get("SGRL_ALLOCATOR", "mimalloc") == "system" or lib is None or sys.platform != "linux":
        return {}
    preload = ":".join(p for p in (str(lib), env.get("LD_PRELOAD", "")) if p)
    return {"LD_PRELOAD": preload, "MIMALLOC_PURGE_DELAY": env.get("MIMALLOC_PURGE_DELAY",
                                                                   PURGE_DELAY)}


def active() -> str:
    """The allocator this process runs under: "mimalloc" or "system"."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return "system"
    return "mimalloc" if "libmimalloc" in maps else "system"


def advice(env: dict | None = None) -> str | None:
    """What to tell a user whose process runs under glibc's malloc although mimalloc is
    installed and not opted out of (a command run by hand, not through ``make``); None
    otherwise. `sgrl.train` prints it: a study unit's epochs took 1.5× as long under
    glibc's malloc (docs/performance.md, "mimalloc")."""
    env = os.environ if env is None else env
    if active() == "mimalloc" or not environ(env):
        return None
    return ("sgrl: this process runs under glibc's malloc, which page-faults every update's "
            "buffers in again (sgrl/allocator.py); run it through make, or as "
            "`env $(python -m sgrl.allocator) python ...`, for mimalloc, or set "
            "SGRL_ALLOCATOR=system to keep glibc's and silence this")


if __name__ == "__main__":
    print(" ".join(f"{k}={v}" for k, v in environ().items()))
