"""Benchmark: random rows through `handdata.open(...)[i]` against loose JPEG files read in the same order.

Writes an ARCTIC p2 tree of 6,000 cropped ego frames (840x600 textured JPEGs at quality 75, ~73 KB, PIL's
default quality, as ARCTIC's crop_images.py saves them), converts it with the default shard layout, warms the
page cache, then reads 2,000 random rows (a) as bytes and (b) decoded to RGB, and the same 2,000 JPEGs as loose
files (read; read + cv2.imdecode + BGR->RGB). It also times the same random rows with the image places unknown
(the whole image column of the row group read instead: what a plain Parquet reader does), and streaming every
row with `iter_batches` against reading every loose file in order. Run: python benchmarks/random_access.py
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def write_tree(root: Path, frames: int) -> list[Path]:
    from handdata.samples.arctic import write_arctic_sample

    per_sequence = 300
    splits = {"train": [f"s01/box_grab_{i:02d}" for i in range(-(-frames // per_sequence))], "val": [], "test": []}
    write_arctic_sample(root, num_frames=per_sequence + 20, splits=splits, protocols=("p2",), image_sets=("cropped",),
                        texture=True, jpeg_quality=75, seed=1)
    return sorted((root / "cropped_images").rglob("*.jpg"))


def rate(n: int, fn) -> float:
    start = time.perf_counter()
    fn()
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--rows", type=int, default=2000)
    parser.add_argument("--row-group-bytes", type=int, default=None, help="override the shard layout")
    args = parser.parse_args()
    import handdata
    from handdata.dataset import open as dataset_module
    from handdata.converters.arctic import Options
    from handdata.converters import convert
    from handdata.dataset.shards import ROW_GROUP_BYTES

    with tempfile.TemporaryDirectory(prefix="handdata-bench-") as tmp:
        root = Path(tmp) / "arctic_data" / "data"
        files = write_tree(root, args.frames)
        out = Path(tmp) / "out"
        layout = args.row_group_bytes or ROW_GROUP_BYTES
        convert("arctic", root, out, Options(), workers=2, row_group_bytes=layout)
        ds = handdata.open(out)
        groups = sum(len(s.row_groups) for s in ds.metadata.shards)
        size_kb = np.mean([f.stat().st_size for f in files]) / 1e3
        print(f"{len(ds)} rows of {size_kb:.0f} KB JPEGs in {len(ds.metadata.shards)} files, {groups} row groups "
              f"(target {layout >> 20} MB, {len(ds) / groups:.0f} rows each)")
        by_path = {str(f.relative_to(root)): f for f in files}
        paths = ds.select_columns(["image"]).to_table(columns=["image"]).column("image").combine_chunks().field("path").to_pylist()
        order = np.random.default_rng(0).permutation(len(ds))[: args.rows].tolist()
        loose = [by_path[paths[i]] for i in order]
        for f in files:  # warm the page cache for both
            f.read_bytes()
        for batch in ds.iter_batches():
            pass

        def read_loose():
            for f in loose:
                f.read_bytes()

        def decode_loose():
            for f in loose:
                cv2.cvtColor(cv2.imdecode(np.frombuffer(f.read_bytes(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

        def read_rows(dataset, decode):
            def run():
                for i in order:
                    dataset.raw_row(i, decode=decode)
            return run

        loose_bytes, loose_decoded = rate(len(order), read_loose), rate(len(order), decode_loose)
        fresh = handdata.open(out)
        rows_bytes = rate(len(order), read_rows(fresh, False))
        rows_decoded = rate(len(order), read_rows(handdata.open(out), True))
        images_only = rate(len(order), read_rows(handdata.open(out).select_columns(["image"]), False))
        real_offsets = dataset_module.image_offsets
        dataset_module.image_offsets = lambda *a: None  # a reader that does not know where the images are
        column_read = rate(len(order), read_rows(handdata.open(out), False))
        dataset_module.image_offsets = real_offsets
        stream = rate(len(ds), lambda: sum(b.num_rows for b in handdata.open(out).iter_batches()))
        def read_in_order():
            for f in files:
                f.read_bytes()

        sequential = rate(len(files), read_in_order)
        print(f"(a) bytes:   ds[i] {rows_bytes:7.0f} rows/s (all 31 columns; image only {images_only:.0f}/s) | loose "
              f"read {loose_bytes:7.0f}/s | ratio {rows_bytes / loose_bytes:.2f}")
        print(f"(b) decoded: ds[i] {rows_decoded:7.0f} rows/s | loose read + decode {loose_decoded:7.0f}/s | ratio "
              f"{rows_decoded / loose_decoded:.2f} (target >= 0.8)")
        print(f"    without image places (column read per row): {column_read:.0f} rows/s, "
              f"{rows_bytes / column_read:.1f}x slower than ds[i]")
        print(f"stream:      iter_batches {stream:7.0f} rows/s | loose files in order {sequential:7.0f}/s | ratio "
              f"{stream / sequential:.2f} (target >= 1)")


if __name__ == "__main__":
    main()
