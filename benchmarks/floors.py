"""How every benchmark states a ratio to its floor: one `ratio` line, and a `WARNING:` line under the stated floor.

The floor is a baseline run in the same process (or the same number of processes), interleaved with the measured
run and taken as a median; a ratio is floor time over measured time (1.0: as fast as the floor). A ratio below its
stated floor is only a warning: timings are noisy on shared machines, and CI (`.ci/run`) never fails on one.
"""

from __future__ import annotations

import os
import statistics


def median(values) -> float:
    return statistics.median(values)


def load() -> str:
    """The machine's load averages (1, 5, 15 min) and its cores, for the record of a timing."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def ratio(name: str, value: float, floor: float, detail: str = "") -> None:
    """Print `ratio NAME: VALUE (stated floor FLOOR)`, and a WARNING line when VALUE is below FLOOR."""
    print(f"ratio {name}: {value:.2f} (stated floor {floor:.2f}){f'; {detail}' if detail else ''}")
    if value < floor:
        print(f"WARNING: {name} at {value:.2f}, below its stated floor {floor:.2f} ({load()})")
