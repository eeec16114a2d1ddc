"""Benchmark: `handdata convert arctic` on generated trees of realistic shape, against the floor pipeline and `cp -r`.

For each size it writes an ARCTIC tree (p2 split file, 840x600 textured JPEGs at quality 75, PIL's default,
which ARCTIC's crop_images.py saves with), then, with the page cache warm for all, times, interleaved and each in
its own process:
- the floor pipeline (the baseline): the same number of processes, each taking whole sequences, reads each JPEG,
  sha256es it and writes it with pyarrow (image bytes uncompressed, as the shards hold them), nothing else;
- `cp -r cropped_images` (a second line: the file system's own speed);
- a conversion with --images embed with the local process pool, with --executor ray (a local Ray head on the same
  CPUs, started by the run: its start-up is in the total, not in the conversion phase), and from the same images
  packed as the release ships them (cropped_images_zips/, read without extracting).
Medians of --repeat runs. It prints frames/s, MB/s of JPEG bytes, the ratios to the floor and to cp (floor time
over conversion time), Ray's time over the local pool's, the peak RSS of the main process and of the largest
worker, and the CPU seconds (user + sys, every process) of the floor and the conversion.
Run: python benchmarks/convert_arctic.py [--sizes ...] [--no-ray] [--small]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from floors import load, median, ratio

MEASURE = r"""
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[5])  # benchmarks/: the worker-memory poller
from workers import WorkerPeak
from handdata.converters.arctic import Options
from handdata.converters import convert

if __name__ == "__main__":
    root, out, workers, executor = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    with WorkerPeak(interval=0.02) as peak:
        start = time.perf_counter()
        summary = convert("arctic", root, out, Options(), workers=workers, executor=executor)
        seconds = time.perf_counter() - start
    # VmHWM, not ru_maxrss: Linux keeps ru_maxrss across execve, so a child would report its parent's peak.
    hwm = [l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM")][0]
    print(json.dumps({"seconds": seconds, "conversion_s": summary.seconds["conversion"],
                      "frames": summary.manifest.counts.frames, "main_rss_mb": int(hwm.split()[1]) / 1024,
                      "worker_rss_mb": peak.mb, "cpu_s": peak.own_cpu_s + peak.cpu_s}))
"""

FLOOR = r"""
import hashlib, json, sys, time
from multiprocessing import get_context
from pathlib import Path
import pyarrow as pa
import pyarrow.parquet as pq
sys.path.insert(0, sys.argv[4])
from workers import WorkerPeak

SCHEMA = pa.schema([("image", pa.struct([("bytes", pa.binary()), ("path", pa.string())])), ("sha256", pa.string())])


def unit(job):  # one sequence: read each JPEG, sha256 it, write it with pyarrow (in ~32 MB row groups); no more
    folder, out, root = job
    files = sorted(Path(folder).rglob("*.jpg"))
    with pq.ParquetWriter(out, SCHEMA, compression={"image.bytes": "NONE", "image.path": "ZSTD", "sha256": "ZSTD"},
                          use_dictionary=False, write_statistics=False) as writer:
        datas, rels, digests, size = [], [], [], 0
        for i, path in enumerate(files):
            with open(path, "rb") as f:
                data = f.read()
            datas.append(data)
            rels.append(str(path.relative_to(root)))
            digests.append(hashlib.sha256(data).hexdigest())
            size += len(data)
            if size >= 32 << 20 or i == len(files) - 1:
                image = pa.StructArray.from_arrays([pa.array(datas, pa.binary()), pa.array(rels)], ["bytes", "path"])
                writer.write_table(pa.table({"image": image, "sha256": digests}, schema=SCHEMA))
                datas, rels, digests, size = [], [], [], 0
    return len(files)


if __name__ == "__main__":
    root, out, workers = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    out.mkdir()
    with WorkerPeak(interval=0.02) as peak:
        start = time.perf_counter()
        folders = sorted(p for p in (root / "cropped_images").glob("*/*") if p.is_dir())  # a sequence each
        jobs = [(str(f), str(out / f"{i:05d}.parquet"), str(root)) for i, f in enumerate(folders)]
        with get_context("fork").Pool(workers) as pool:
            frames = sum(pool.imap_unordered(unit, jobs))
        seconds = time.perf_counter() - start
    print(json.dumps({"seconds": seconds, "frames": frames, "cpu_s": peak.own_cpu_s + peak.cpu_s}))
"""


def write_tree(root: Path, frames: int) -> int:
    from handdata.samples.arctic import write_arctic_sample

    per_sequence = 300
    count = -(-frames // per_sequence)
    splits = {"train": [f"s01/box_grab_{i:02d}" for i in range(count)], "val": [], "test": []}
    write_arctic_sample(root, num_frames=per_sequence + 20, splits=splits, protocols=("p2",),
                        image_sets=("cropped",), texture=True, jpeg_quality=75, seed=1)
    return sum(p.stat().st_size for p in (root / "cropped_images").rglob("*.jpg"))


def read_all(folder: Path) -> None:
    for path in folder.rglob("*.jpg"):  # warm the page cache, as for the conversion
        path.read_bytes()


def time_cp(src: Path, dst: Path) -> float:
    os.sync()  # neither run pays for the other's write-back
    start = time.perf_counter()
    subprocess.run(["cp", "-r", str(src), str(dst)], check=True)
    return time.perf_counter() - start


def run_child(script: str, *args) -> dict:
    os.sync()
    proc = subprocess.run([sys.executable, "-c", script, *map(str, args)], check=True, capture_output=True, text=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 6000], help="frames per tree")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=5, help="timed runs of each, interleaved (medians reported)")
    parser.add_argument("--no-ray", action="store_true", help="skip the --executor ray column")
    parser.add_argument("--no-zips", action="store_true", help="skip the release-zips column")
    parser.add_argument("--small", action="store_true", help="CI's size: 300 frames, 3 runs, no Ray, no zips")
    args = parser.parse_args()
    if args.small:
        args.sizes, args.repeat, args.no_ray, args.no_zips = [300], 3, True, True
    executors = ["local"] + ([] if args.no_ray else ["ray"]) + ([] if args.no_zips else ["zips"])
    here = str(Path(__file__).resolve().parent)
    print(load())
    rows = []
    with tempfile.TemporaryDirectory(prefix="handdata-bench-") as tmp:
        for size in args.sizes:
            root = Path(tmp) / f"arctic_{size}" / "arctic_data" / "data"
            t = time.perf_counter()
            jpeg_bytes = write_tree(root, size)
            print(f"[{size}] wrote the tree in {time.perf_counter() - t:.1f} s: {jpeg_bytes / 1e6:.0f} MB of JPEG")
            zipped = Path(tmp) / f"arctic_{size}_zips" / "arctic_data" / "data"  # the release's zips, not extracted
            if "zips" in executors:
                from handdata.samples.arctic import zip_images

                shutil.copytree(root, zipped)
                zip_images(zipped)
                read_all(zipped / "cropped_images_zips")
            read_all(root / "cropped_images")
            cps, floors, runs = [], [], {e: [] for e in executors}
            for i in range(args.repeat):  # interleaved: the machine's load falls on every column alike
                cps.append(time_cp(root / "cropped_images", Path(tmp) / f"cp_{size}_{i}"))
                shutil.rmtree(Path(tmp) / f"cp_{size}_{i}")
                out = Path(tmp) / f"floor_{size}_{i}"
                floors.append(run_child(FLOOR, root, out, args.workers, here))
                shutil.rmtree(out)
                for executor in executors:
                    out = Path(tmp) / f"out_{size}_{i}_{executor}"
                    runs[executor].append(run_child(MEASURE, zipped if executor == "zips" else root, out, args.workers,
                                                    "local" if executor == "zips" else executor, here))
                    shutil.rmtree(out)
            med = {e: {k: median([r[k] for r in rs]) for k in rs[0]} for e, rs in runs.items()}
            floor = {k: median([r[k] for r in floors]) for k in floors[0]}
            best, ray_run, cp_s = med["local"], med.get("ray"), median(cps)
            mb = jpeg_bytes / 1e6
            row = {"frames": best["frames"], "MB": mb, "convert_s": best["seconds"], "pool_s": best["conversion_s"],
                   "cp_s": cp_s, "floor_s": floor["seconds"], "frames_per_s": best["frames"] / best["seconds"],
                   "MB_per_s": mb / best["seconds"], "pool_MB_per_s": mb / best["conversion_s"],
                   "cp_MB_per_s": mb / cp_s, "floor_MB_per_s": mb / floor["seconds"],
                   "ratio": cp_s / best["seconds"], "pool_ratio": cp_s / best["conversion_s"],
                   "floor_ratio": floor["seconds"] / best["seconds"], "floor_cpu_ratio": floor["cpu_s"] / best["cpu_s"],
                   "cpu_s": best["cpu_s"], "floor_cpu_s": floor["cpu_s"],
                   "main_rss_mb": best["main_rss_mb"], "worker_rss_mb": best["worker_rss_mb"]}
            if ray_run is not None:
                row.update(ray_s=ray_run["seconds"], ray_pool_s=ray_run["conversion_s"],
                           ray_overhead=ray_run["seconds"] / best["seconds"],
                           ray_phase_overhead=ray_run["conversion_s"] / best["conversion_s"])
            rows.append(row)
            print(f"[{size}] {row['frames']} frames, {mb:.0f} MB, medians of {args.repeat}: convert {row['convert_s']:.2f} s "
                  f"({row['frames_per_s']:.0f} frames/s, {row['MB_per_s']:.0f} MB/s; conversion phase "
                  f"{row['pool_s']:.2f} s, {row['pool_MB_per_s']:.0f} MB/s; {row['cpu_s']:.2f} s CPU) | floor pipeline "
                  f"{row['floor_s']:.2f} s ({row['floor_MB_per_s']:.0f} MB/s; {row['floor_cpu_s']:.2f} s CPU) | cp -r "
                  f"{cp_s:.2f} s ({row['cp_MB_per_s']:.0f} MB/s) | peak RSS main {row['main_rss_mb']:.0f} MB, worker "
                  f"{row['worker_rss_mb']:.0f} MB")
            if "zips" in med:
                zips = med["zips"]
                print(f"[{size}] from the release zips (cropped_images_zips/<sid>/<seq>.zip, not extracted): "
                      f"{zips['seconds']:.2f} s ({best['frames'] / zips['seconds']:.0f} frames/s) | zips / extracted "
                      f"{best['seconds'] / zips['seconds']:.2f} in frames/s")
            if ray_run is not None:
                print(f"[{size}] --executor ray: {row['ray_s']:.2f} s ({row['frames'] / row['ray_s']:.0f} frames/s; "
                      f"conversion phase {row['ray_pool_s']:.2f} s) | ray / local {row['ray_overhead']:.2f} "
                      f"({row['ray_phase_overhead']:.2f} for the conversion phase)")
            ratio(f"convert arctic {size} frames / floor pipeline ({args.workers} processes, wall)", row["floor_ratio"],
                  0.9, f"CPU {row['floor_cpu_ratio']:.2f}")
            ratio(f"convert arctic {size} frames / cp -r (wall)", row["ratio"], 0.25)
    print(f"\nsummary (workers={args.workers}, medians of {args.repeat}; 'phase' excludes discovery and worker start-up)")
    print(f"{'frames':>7} {'MB':>6} {'frames/s':>9} {'MB/s':>6} {'phase MB/s':>11} {'floor MB/s':>11} {'/floor':>7} "
          f"{'cp MB/s':>8} {'/cp':>5} {'RSS main':>9} {'RSS worker':>11} {'ray s':>7} {'ray/local':>10} {'phase':>6}")
    for r in rows:
        ray_cells = (f"{r['ray_s']:>7.2f} {r['ray_overhead']:>10.2f} {r['ray_phase_overhead']:>6.2f}" if "ray_s" in r
                     else f"{'-':>7} {'-':>10} {'-':>6}")
        print(f"{r['frames']:>7} {r['MB']:>6.0f} {r['frames_per_s']:>9.0f} {r['MB_per_s']:>6.0f} "
              f"{r['pool_MB_per_s']:>11.0f} {r['floor_MB_per_s']:>11.0f} {r['floor_ratio']:>7.2f} "
              f"{r['cp_MB_per_s']:>8.0f} {r['ratio']:>5.2f} "
              f"{r['main_rss_mb']:>8.0f}M {r['worker_rss_mb']:>10.0f}M {ray_cells}")
    if len(rows) >= 2:  # the difference between two sizes cancels fixed costs (worker start-up, manifest)
        a, b = rows[0], rows[-1]
        if b["convert_s"] > a["convert_s"] and b["cp_s"] > a["cp_s"] and b["floor_s"] > a["floor_s"]:
            marginal = (b["MB"] - a["MB"]) / (b["convert_s"] - a["convert_s"])
            marginal_cp = (b["MB"] - a["MB"]) / (b["cp_s"] - a["cp_s"])
            marginal_floor = (b["MB"] - a["MB"]) / (b["floor_s"] - a["floor_s"])
            print(f"marginal ({a['frames']} -> {b['frames']} frames): convert {marginal:.0f} MB/s, floor "
                  f"{marginal_floor:.0f} MB/s (ratio {marginal / marginal_floor:.2f}), cp {marginal_cp:.0f} MB/s "
                  f"(ratio {marginal / marginal_cp:.2f})")
        else:
            print("marginal: n/a (a larger tree was not slower: timing noise; rerun)")
        print(f"peak RSS growth: main {b['main_rss_mb'] - a['main_rss_mb']:+.0f} MB, "
              f"worker {b['worker_rss_mb'] - a['worker_rss_mb']:+.0f} MB")
    print("targets: >= 0.9 of the floor pipeline and >= 0.25 of cp with 2 workers; peak RSS < 1 GB and flat across "
          f"sizes ({load()})")


if __name__ == "__main__":
    main()
