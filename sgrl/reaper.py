"""Engines die with their trainer: a sidecar that kills a dead process's ViZDoom engines.

ViZDoom starts each engine as a child process and offers no hook into that start (no
parent-death signal can be set on it); an engine ignores SIGTERM and outlives a trainer
that was SIGKILLed, as the OOM killer does, holding ≈ 17 MB each. So the first engine
a process starts also starts one reaper, ``python -m sgrl.reaper``, whose stdin is a
pipe from that process (close-on-exec: no engine inherits it). The process writes
``+<dir>`` before an engine starts in its private directory and ``-<dir>`` when it
closes it. When the pipe reaches end of file — its writer has exited, however it died
— the reaper SIGKILLs every process whose command line names a directory still listed
(an engine mid-start included), removes those directories and exits. The reaper
ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C reaches the whole process group, and the
trainer, which handles it, closes its engines itself; the reaper must outlive it to
see how it ends.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading

_lock = threading.Lock()
_proc: subprocess.Popen | None = None


def _send(line: str) -> None:
    global _proc
    with _lock:
        if _proc is None or _proc.poll() is not None:
            _proc = subprocess.Popen([sys.executable, "-m", "sgrl.reaper"],
                                     stdin=subprocess.PIPE, text=True)
        try:
            _proc.stdin.write(line + "\n")
            _proc.stdin.flush()
        except (BrokenPipeError, OSError):  # (the reaper was killed: engines are unwatched)
            _proc = None


def watch(directory: str) -> None:
    """Asks the reaper to kill every process whose command line names `directory` (an
    engine's private directory) and remove it, if this process ends before it calls
    `forget(directory)`. Called before the engine starts, so no start escapes it."""
    _send(f"+{directory}")


def forget(directory: str | None) -> None:
    """The engine of `directory` was closed by its owner: the reaper no longer watches it."""
    if directory is not None and _proc is not None:
        _send(f"-{directory}")


def _engines_naming(directories: set[str]) -> list:
    import psutil

    found = []
    for proc in psutil.process_iter(["cmdline"]):
        try:
            line = " ".join(proc.info["cmdline"] or [])
        except psutil.Error:
            continue
        if any(d in line for d in directories):
            found.append(proc)
    return found


def main() -> int:
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    import psutil

    watched: set[str] = set()
    for line in sys.stdin:
        line = line.rstrip("\n")
        if line.startswith("+"):
            watched.add(line[1:])
        elif line.startswith("-"):
            watched.discard(line[1:])
    if watched:  # the owner is gone: nobody will close these engines
        for proc in _engines_naming(watched):
            try:
                proc.send_signal(signal.SIGKILL)
            except psutil.Error:
                pass
        for directory in watched:
            shutil.rmtree(directory, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
