"""What the benchmarks of converters that read large JSON annotation files share (convert_interhand.py,
convert_assemblyhands.py): the floor (the peak RSS of a plain `json.load` of the files, what a loader that reads
them whole holds), the measured conversion (convert_arctic.py's child, for another source), and the summary table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from convert_arctic import MEASURE, run_child

JSON_LOAD = r"""
import json, sys
from pathlib import Path
files = [json.load(open(p, "rb")) for p in sys.argv[1:]]
hwm = [l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM")][0]
print(json.dumps({"rss_mb": int(hwm.split()[1]) / 1024}))
"""


def json_load_rss_mb(files: list[Path]) -> float:
    """The floor: peak RSS (MB) of a child that only `json.load`s the files."""
    proc = subprocess.run([sys.executable, "-c", JSON_LOAD, *map(str, files)], check=True, capture_output=True,
                          text=True)
    return json.loads(proc.stdout)["rss_mb"]


def convert_in_child(source: str, root: Path, out: Path, workers: int) -> dict:
    """`convert(source, root, out)` with the local pool in a child: seconds, frames, main and worker peak RSS."""
    measure = MEASURE.replace("from handdata.converters.arctic import Options",
                              f"from handdata.converters.{source} import Options").replace(
        'convert("arctic"', f'convert("{source}"')
    return run_child(measure, root, out, workers, "local", Path(__file__).resolve().parent)


def print_summary(rows: list[dict], workers: int) -> None:
    print(f"\nsummary (workers={workers})")
    print(f"{'images':>7} {'JSON MB':>8} {'json.load RSS':>14} {'main RSS':>9} {'ratio':>6} {'worker RSS':>11} {'frames/s':>9}")
    for r in rows:
        print(f"{r['images']:>7} {r['json_mb']:>8.0f} {r['json_load_mb']:>13.0f}M {r['main_mb']:>8.0f}M "
              f"{r['main_mb'] / r['json_load_mb']:>6.2f} {r['worker_mb']:>10.0f}M {r['frames_per_s']:>9.0f}")
