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


def write_annotations(folder: Path, values: dict[str, object], name: str) -> dict[str, int]:
    """Each value as a JSON file `name.format(kind=kind)` in `folder`; their sizes in bytes, by kind."""
    folder.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for kind, value in values.items():
        path = folder / name.format(kind=kind)
        path.write_text(json.dumps(value))
        sizes[kind] = path.stat().st_size
    return sizes


def measure(source: str, root: Path, out: Path, workers: int, sizes: dict[str, int]) -> dict:
    """The floor (json.load of root/annotations/train/*.json) and the conversion, each in a child: a summary row."""
    json_load_mb = json_load_rss_mb(sorted((root / "annotations" / "train").glob("*.json")))
    run = convert_in_child(source, root, out, workers)
    return {"images": run["frames"], "json_mb": sum(sizes.values()) / 1e6, "json_load_mb": json_load_mb,
            "main_mb": run["main_rss_mb"], "worker_mb": run["worker_rss_mb"],
            "frames_per_s": run["frames"] / run["seconds"], "seconds": run["seconds"]}


def print_summary(rows: list[dict], workers: int) -> None:
    print(f"\nsummary (workers={workers})")
    print(f"{'images':>7} {'JSON MB':>8} {'json.load RSS':>14} {'main RSS':>9} {'ratio':>6} {'worker RSS':>11} {'frames/s':>9}")
    for r in rows:
        print(f"{r['images']:>7} {r['json_mb']:>8.0f} {r['json_load_mb']:>13.0f}M {r['main_mb']:>8.0f}M "
              f"{r['main_mb'] / r['json_load_mb']:>6.2f} {r['worker_mb']:>10.0f}M {r['frames_per_s']:>9.0f}")
