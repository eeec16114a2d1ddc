"""Benchmark: `handdata convert hot3d` on 150-frame HOT3D-Clips tars (Aria: RGB + two mono streams per frame).

Writes `--clips` Aria clips of 150 frames in the release's layout (handdata.samples.hot3d) and converts them with 2
workers, then with half as many clips, and prints rows/s, the ratio to the floor of reading every member of the
same tars (tarfile, one process), and the peak RSS of the workers for both runs: memory must not grow with the
number of clips (one clip's images are held FRAMES_PER_BATCH frames at a time). A first, untimed conversion
takes the one-off start-up (imports, the worker pool's fork server) out of the figures.
Run: python benchmarks/convert_hot3d.py [--clips 6]
"""

from __future__ import annotations

import argparse
import shutil
import tarfile
import tempfile
import time
from pathlib import Path

from workers import WorkerPeak

from handdata.converters import convert
from handdata.samples.hot3d import write_hot3d_sample


def read_floor(root: Path) -> tuple[int, float]:
    start, members = time.perf_counter(), 0
    for path in sorted(root.glob("*_*/clip-*.tar")):
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                if member.isfile():
                    tar.extractfile(member).read()
                    members += 1
    return members, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=6)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="handdata-bench-hot3d-") as tmp:
        tmp = Path(tmp)
        started = time.perf_counter()
        write_hot3d_sample(tmp / "all", frames=150, clips=tuple(("train", "aria", i + 1) for i in range(args.clips)))
        half = tmp / "half" / "train_aria"
        half.mkdir(parents=True)
        for path in sorted((tmp / "all" / "train_aria").glob("*.tar"))[: max(1, args.clips // 2)]:
            shutil.copy(path, half / path.name)
        size = sum(p.stat().st_size for p in (tmp / "all").rglob("*.tar")) / 1e6
        print(f"{args.clips} clips x 150 frames x 3 streams written in {time.perf_counter() - started:.0f} s "
              f"({size:.0f} MB of tars)")
        convert("hot3d", tmp / "half", tmp / "warm", workers=2)  # start-up out of the figures
        members, floor_s = read_floor(tmp / "all")
        results = {}
        for name in ("half", "all"):
            with WorkerPeak() as peak:
                start = time.perf_counter()
                summary = convert("hot3d", tmp / name, tmp / f"out_{name}", workers=2)
                seconds = time.perf_counter() - start
            results[name] = (summary.manifest.counts.frames, seconds, peak.mb)
        print(f"floor: reading every member of the same tars, one process: {members / floor_s:.0f} members/s "
              f"({floor_s:.2f} s)")
        for name, (rows, seconds, peak) in results.items():
            print(f"  {name:>4}: {rows} rows in {seconds:.2f} s = {rows / seconds:.0f} rows/s "
                  f"({rows / 3 / seconds:.0f} frames/s of 3 streams); workers' peak RSS {peak:.0f} MB")
        print(f"  conversion / read floor (2 workers): {floor_s / results['all'][1]:.2f}")


if __name__ == "__main__":
    main()
