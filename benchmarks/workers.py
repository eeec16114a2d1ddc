"""The benchmarks' measure of worker memory: the largest VmHWM among this process's descendants (the pool's workers
are the fork server's children, so RUSAGE_CHILDREN does not see them), polled while a run goes on."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path


def descendants(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(k) for k in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids + [d for k in kids for d in descendants(k)]


class WorkerPeak:
    """`with WorkerPeak() as peak: ...`, then `peak.mb`: the largest worker VmHWM seen (MB)."""

    def __init__(self, interval: float = 0.01):
        self.mb, self.interval, self._stop = 0.0, interval, threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.is_set():
            for pid in descendants(os.getpid()):
                try:
                    status = Path(f"/proc/{pid}/status").read_text()
                except OSError:
                    continue
                hwm = [line for line in status.splitlines() if line.startswith("VmHWM")]
                if hwm:
                    self.mb = max(self.mb, int(hwm[0].split()[1]) / 1024)
            time.sleep(self.interval)

    def __enter__(self) -> "WorkerPeak":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
