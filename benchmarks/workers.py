"""The benchmarks' measure of worker memory and CPU: the largest VmHWM among this process's descendants, and the
user + sys seconds they used (the pool's workers are the fork server's children, so RUSAGE_CHILDREN does not see
them), polled while a run goes on (the CPU of a descendant as last seen: at most one interval of it is missed)."""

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
    """`with WorkerPeak() as peak: ...`, then `peak.mb`: the largest worker VmHWM seen (MB); `peak.cpu_s`: the
    user + sys seconds of every descendant seen, and `peak.own_cpu_s`: this process's, inside the block."""

    def __init__(self, interval: float = 0.01):
        self.mb, self.interval, self._stop = 0.0, interval, threading.Event()
        self._cpu: dict[int, float] = {}
        self._tick = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._poll, daemon=True)

    @property
    def cpu_s(self) -> float:
        return sum(self._cpu.values())

    def _poll(self) -> None:
        while not self._stop.is_set():
            self._look()
            time.sleep(self.interval)

    def _look(self) -> None:
        for pid in descendants(os.getpid()):
            try:
                status = Path(f"/proc/{pid}/status").read_text()
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            self._cpu[pid] = (int(fields[11]) + int(fields[12])) / self._tick  # utime, stime (stat 14, 15)
            hwm = [line for line in status.splitlines() if line.startswith("VmHWM")]
            if hwm:
                self.mb = max(self.mb, int(hwm[0].split()[1]) / 1024)

    def __enter__(self) -> "WorkerPeak":
        own = os.times()
        self._own_start = own.user + own.system
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._look()
        own = os.times()
        self.own_cpu_s = own.user + own.system - self._own_start
