"""Benchmark: `handdata convert arctic` on generated trees of realistic shape, against `cp -r` of the same images.

For each size it writes an ARCTIC tree (p2 split file, 840x600 textured JPEGs at quality 75, PIL's default,
which ARCTIC's crop_images.py saves with),
then, with the page cache warm for both, times `cp -r cropped_images` (the baseline) and a conversion with
--images embed, each in its own process: with the local process pool, and with --executor ray (a local Ray head on
the same CPUs, started by the run: its start-up is in the total, not in the conversion phase), and from the same
images packed as the release ships them (cropped_images_zips/, read without extracting). It prints frames/s,
MB/s of JPEG bytes, the ratio to cp, Ray's time over the local pool's, and the peak RSS of the main process and of
the largest worker. Run: python benchmarks/convert_arctic.py [--sizes ...] [--no-ray]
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
                      "frames": summary.manifest["counts"]["frames"], "main_rss_mb": int(hwm.split()[1]) / 1024,
                      "worker_rss_mb": peak.mb}))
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 6000], help="frames per tree")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per size (best is reported)")
    parser.add_argument("--no-ray", action="store_true", help="skip the --executor ray column")
    args = parser.parse_args()
    executors = ["local"] + ([] if args.no_ray else ["ray"])
    rows = []
    with tempfile.TemporaryDirectory(prefix="handdata-bench-") as tmp:
        for size in args.sizes:
            root = Path(tmp) / f"arctic_{size}" / "arctic_data" / "data"
            t = time.perf_counter()
            jpeg_bytes = write_tree(root, size)
            print(f"[{size}] wrote the tree in {time.perf_counter() - t:.1f} s: {jpeg_bytes / 1e6:.0f} MB of JPEG")
            from handdata.samples.arctic import zip_images

            zipped = Path(tmp) / f"arctic_{size}_zips" / "arctic_data" / "data"  # the release's zips, not extracted
            shutil.copytree(root, zipped)
            zip_images(zipped)
            read_all(root / "cropped_images")
            read_all(zipped / "cropped_images_zips")
            best_cp, bests = float("inf"), {e: None for e in executors}
            bests["zips"] = None
            for i in range(args.repeat):
                best_cp = min(best_cp, time_cp(root / "cropped_images", Path(tmp) / f"cp_{size}_{i}"))
                shutil.rmtree(Path(tmp) / f"cp_{size}_{i}")
                for executor in executors + ["zips"]:
                    out = Path(tmp) / f"out_{size}_{i}_{executor}"
                    os.sync()
                    proc = subprocess.run([sys.executable, "-c", MEASURE, str(zipped if executor == "zips" else root),
                                           str(out), str(args.workers), "local" if executor == "zips" else executor,
                                           str(Path(__file__).resolve().parent)],
                                          check=True, capture_output=True, text=True)
                    run = json.loads(proc.stdout.strip().splitlines()[-1])
                    shutil.rmtree(out)
                    if bests[executor] is None or run["seconds"] < bests[executor]["seconds"]:
                        bests[executor] = run
            best, ray_run = bests["local"], bests.get("ray")
            mb = jpeg_bytes / 1e6
            row = {"frames": best["frames"], "MB": mb, "convert_s": best["seconds"], "pool_s": best["conversion_s"],
                   "cp_s": best_cp, "frames_per_s": best["frames"] / best["seconds"], "MB_per_s": mb / best["seconds"],
                   "pool_MB_per_s": mb / best["conversion_s"], "cp_MB_per_s": mb / best_cp,
                   "ratio": best_cp / best["seconds"], "pool_ratio": best_cp / best["conversion_s"],
                   "main_rss_mb": best["main_rss_mb"], "worker_rss_mb": best["worker_rss_mb"]}
            if ray_run is not None:
                row.update(ray_s=ray_run["seconds"], ray_pool_s=ray_run["conversion_s"],
                           ray_overhead=ray_run["seconds"] / best["seconds"],
                           ray_phase_overhead=ray_run["conversion_s"] / best["conversion_s"])
            rows.append(row)
            print(f"[{size}] {row['frames']} frames, {mb:.0f} MB: convert {row['convert_s']:.2f} s "
                  f"({row['frames_per_s']:.0f} frames/s, {row['MB_per_s']:.0f} MB/s; conversion phase "
                  f"{row['pool_s']:.2f} s, {row['pool_MB_per_s']:.0f} MB/s) | cp -r {best_cp:.2f} s "
                  f"({row['cp_MB_per_s']:.0f} MB/s) | ratio {row['ratio']:.2f} of cp ({row['pool_ratio']:.2f} for the "
                  f"conversion phase) | peak RSS main {row['main_rss_mb']:.0f} MB, worker {row['worker_rss_mb']:.0f} MB")
            zips = bests["zips"]
            print(f"[{size}] from the release zips (cropped_images_zips/<sid>/<seq>.zip, not extracted): "
                  f"{zips['seconds']:.2f} s ({best['frames'] / zips['seconds']:.0f} frames/s) | zips / extracted "
                  f"{best['seconds'] / zips['seconds']:.2f} in frames/s")
            if ray_run is not None:
                print(f"[{size}] --executor ray: {row['ray_s']:.2f} s ({row['frames'] / row['ray_s']:.0f} frames/s; "
                      f"conversion phase {row['ray_pool_s']:.2f} s) | ray / local {row['ray_overhead']:.2f} "
                      f"({row['ray_phase_overhead']:.2f} for the conversion phase)")
    print("\nsummary (workers=%d; 'phase' excludes discovery and worker start-up)" % args.workers)
    print(f"{'frames':>7} {'MB':>6} {'frames/s':>9} {'MB/s':>6} {'phase MB/s':>11} {'cp MB/s':>8} {'ratio':>6} "
          f"{'phase ratio':>12} {'RSS main':>9} {'RSS worker':>11} {'ray s':>7} {'ray/local':>10} {'phase':>6}")
    for r in rows:
        ray_cells = (f"{r['ray_s']:>7.2f} {r['ray_overhead']:>10.2f} {r['ray_phase_overhead']:>6.2f}" if "ray_s" in r
                     else f"{'-':>7} {'-':>10} {'-':>6}")
        print(f"{r['frames']:>7} {r['MB']:>6.0f} {r['frames_per_s']:>9.0f} {r['MB_per_s']:>6.0f} "
              f"{r['pool_MB_per_s']:>11.0f} {r['cp_MB_per_s']:>8.0f} {r['ratio']:>6.2f} {r['pool_ratio']:>12.2f} "
              f"{r['main_rss_mb']:>8.0f}M {r['worker_rss_mb']:>10.0f}M {ray_cells}")
    if len(rows) >= 2:  # the difference between two sizes cancels fixed costs (worker start-up, manifest)
        a, b = rows[0], rows[-1]
        if b["convert_s"] > a["convert_s"] and b["cp_s"] > a["cp_s"]:
            marginal = (b["MB"] - a["MB"]) / (b["convert_s"] - a["convert_s"])
            marginal_cp = (b["MB"] - a["MB"]) / (b["cp_s"] - a["cp_s"])
            print(f"marginal ({a['frames']} -> {b['frames']} frames): convert {marginal:.0f} MB/s, cp "
                  f"{marginal_cp:.0f} MB/s, ratio {marginal / marginal_cp:.2f}")
        else:
            print("marginal: n/a (a larger tree was not slower: timing noise; rerun)")
        print(f"peak RSS growth: main {b['main_rss_mb'] - a['main_rss_mb']:+.0f} MB, "
              f"worker {b['worker_rss_mb'] - a['worker_rss_mb']:+.0f} MB")
    print("targets: ratio >= 0.5 with 2 workers; peak RSS < 1 GB and flat across sizes")


if __name__ == "__main__":
    main()
