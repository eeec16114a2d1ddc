"""Keeps the local Ray head of one handdata run, and removes every process of it when the run ends or dies.

Run as `python -m handdata.execution.raykeeper PARENT_PID TEMP_DIR -- ray start --head --block --temp-dir TEMP_DIR ...`
by handdata.execution.cluster; TEMP_DIR (Ray's sessions, sockets, logs) is removed after. It makes
itself a child subreaper (so Ray's agents and workers, orphaned when the raylet goes, are reparented to it, not to
init) and asks for SIGTERM when its parent dies; when the parent is gone, or it is told to stop, it sends SIGTERM
to every process below it, waits up to 5 s (the raylet cleans its shared memory), then SIGKILLs what is left.
Linux only (prctl); elsewhere handdata runs Ray through ray.init() as usual.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time

PR_SET_PDEATHSIG, PR_SET_CHILD_SUBREAPER = 1, 36


def _children() -> list[int]:
    me, found = os.getpid(), []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me:  # fields after the name: state, ppid, ...
            found.append(int(entry))
    return found


def _reap() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def _stop_all(grace: float = 5.0) -> None:
    deadline = time.monotonic() + grace
    sig = signal.SIGTERM
    while True:
        _reap()
        children = _children()
        if not children:
            return
        if time.monotonic() > deadline:
            sig = signal.SIGKILL
        for pid in children:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        time.sleep(0.1)


def main() -> None:
    parent, temp, command = int(sys.argv[1]), sys.argv[2], sys.argv[sys.argv.index("--") + 1:]
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C of the run reaches the run; the run then stops us
    if os.getppid() != parent:  # the run died before this keeper could ask to be told: nothing was started
        shutil.rmtree(temp, ignore_errors=True)
        return
    subprocess.Popen(command, stdin=subprocess.DEVNULL)
    while not stop and os.getppid() == parent:
        _reap()
        time.sleep(0.2)
    for grace in (5.0, 1.0):  # a second round for a process a dying one started meanwhile (a head still booting)
        _stop_all(grace)
        shutil.rmtree(temp, ignore_errors=True)
        time.sleep(0.3)


if __name__ == "__main__":
    main()
