"""Worker processes: they die with their parent (nothing of a killed run goes on writing), and what a job whose
worker died becomes (WORKER_DIED, said by the local pool and the Ray runner alike)."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1
WORKER_DIED = "its worker process died (a crash in a C library on its input?); the other jobs were run"


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent exits (Linux prctl; elsewhere a no-op), and exit
    now if the parent is already gone (this process was adopted by init)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: the parent check in the runner still holds
        return
    if os.getppid() == 1:
        os._exit(1)
