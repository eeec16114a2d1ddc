"""Benchmark: `handdata export hamer` of a 100,000-image dataset against the floor, writing the same image bytes into
tars with `tarfile` (TarFile.addfile per image, from memory), in the same process, interleaved, medians.

The dataset: tests/evaluation_fixture.write_folder (the frame schema, H2O-like two-hand frames with 2D and 3D, 250
rows per shard and row group), its images smooth textured JPEGs (q75) of each row's size, a few per size, stored in turn
(about 15 to 60 KB: 100,000 of them make a 4 GB dataset, and the disk holds it and two tar copies). The export streams the rows a row group at a time: its peak memory above the process's
before the run is sampled (VmRSS, every 10 ms) and printed with the rates.
Run: python benchmarks/export_hamer.py [--frames 100000] [--repeat 3] [--small: 2,000 frames, CI's size]
"""

from __future__ import annotations

import argparse
import io
import shutil
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from evaluation_fixture import SIZES, write_folder  # noqa: E402
from floors import load, median, ratio  # noqa: E402

from handdata.tools.hamer import export_hamer  # noqa: E402


def _jpegs(per_size: int = 3) -> dict:
    rng = np.random.default_rng(0)
    pool = {}
    for w, h in SIZES:
        images = []
        for _ in range(per_size):
            small = rng.integers(0, 256, (h // 96, w // 96, 3), dtype=np.uint8)
            image = cv2.GaussianBlur(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 3)
            images.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 75])[1].tobytes())
        pool[(int(w), int(h))] = images
    return pool


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


class _Peak:
    """The largest VmRSS seen while the block runs."""

    def __enter__(self):
        self.start, self.peak, self._run = _rss(), _rss(), True
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _watch(self):
        while self._run:
            self.peak = max(self.peak, _rss())
            time.sleep(0.01)

    def __exit__(self, *exc):
        self._run = False
        self._thread.join()


def floor(images: list[bytes], out: Path, shard_size: int) -> tuple[float, float]:
    """(wall, CPU) seconds to write `images` into tars of shard_size members with TarFile.addfile."""
    out.mkdir(parents=True)
    start, cpu = time.perf_counter(), time.process_time()
    for s in range(0, len(images), shard_size):
        with tarfile.open(out / f"{s // shard_size:06d}.tar", "w") as tar:
            for k, data in enumerate(images[s:s + shard_size]):
                info = tarfile.TarInfo(f"{s + k:09d}.jpg")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return time.perf_counter() - start, time.process_time() - cpu


def cpu_floor(values: list[float]) -> float:
    return values[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--shard-size", type=int, default=1000)
    parser.add_argument("--small", action="store_true", help="CI's size: 2,000 frames")
    args = parser.parse_args()
    if args.small:
        args.frames = 2000
    with tempfile.TemporaryDirectory(prefix="handdata-bench-") as tmp:
        tmp = Path(tmp)
        pool = _jpegs()
        t = time.perf_counter()
        dataset, _, arrays = write_folder(tmp / "data", args.frames, chunk=250, images=pool, predictions=False)
        sizes = np.concatenate([a["size"] for a in arrays])
        images = []
        for w, h in sizes:  # the bytes each row stores, in row order (what write_folder picked)
            images.append(pool[(int(w), int(h))][len(images) % len(pool[(int(w), int(h))])])
        total = sum(len(b) for b in images)
        print(f"dataset: {args.frames} rows, {total / 1e9:.2f} GB of JPEG ({total / args.frames / 1e3:.0f} KB each), "
              f"written in {time.perf_counter() - t:.0f} s; medians of {args.repeat}, interleaved; {load()}")
        floors, exports, peaks, floor_cpu, export_cpu = [], [], [], [], []
        for r in range(args.repeat):
            seconds, cpu = floor(images, tmp / f"floor{r}", args.shard_size)
            floors.append(seconds)
            floor_cpu.append(cpu)
            shutil.rmtree(tmp / f"floor{r}")
            with _Peak() as peak:
                start, cpu = time.perf_counter(), time.process_time()
                result = export_hamer([dataset], tmp / f"export{r}", shard_size=args.shard_size)
                exports.append(time.perf_counter() - start)
                export_cpu.append(time.process_time() - cpu)
            peaks.append(peak.peak - peak.start)
            hands = result.exports[0].hands_total
            shutil.rmtree(tmp / f"export{r}")
            print(f"  run {r}: floor {args.frames / seconds:,.0f} images/s ({args.frames / cpu_floor(floor_cpu):,.0f} per "
                  f"CPU s), export {args.frames / exports[-1]:,.0f} images/s ({args.frames / export_cpu[-1]:,.0f} per "
                  f"CPU s; {hands} hands), peak memory +{peaks[-1] / 1e6:.0f} MB")
        f, e = median(floors), median(exports)
        fc, ec = median(floor_cpu), median(export_cpu)
        print(f"median: floor {args.frames / f:,.0f} images/s ({total / f / 1e6:.0f} MB/s), export "
              f"{args.frames / e:,.0f} images/s ({total / e / 1e6:.0f} MB/s); peak memory +{max(peaks) / 1e6:.0f} MB")
        ratio(f"tarfile of the same bytes / export hamer of {args.frames:,} frames (wall)", f / e, 0.5,
              f"CPU {fc / ec:.2f}")


if __name__ == "__main__":
    main()
