"""Benchmark: a dataset read from an S3 endpoint (moto's server on 127.0.0.1) against the same folder on disk.

Writes an ARCTIC p2 tree of full-resolution ego frames (benchmarks/loader.py's), converts it, uploads the folder
as it is to a bucket of a moto_server started here on loopback, and times, in this process, interleaved over
--rounds rounds (medians reported, as the machine is shared):
- floor: every shard object's bytes read whole (one stream each), against reading the local files;
- scan: `to_table()` of the label columns (no image bytes), rows/s;
- random access: `ds[i]` (image bytes, not decoded) of --random rows in a random order: the row group's label
  columns once, then one ranged read of the page that holds the image;
- streaming: FrameStream hand crops (224 px, reduced decode) with prefetch 0 and 16, samples/s;
with the bytes the process read from S3 where pyarrow says (the objects' sizes for the floor). Loopback has no
network latency: an S3 region adds ~10-30 ms per request, which prefetch is there to hide.
Run: python benchmarks/stream_s3.py [--frames 300] [--rounds 3] [--random 200]
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
BUCKET = "handdata-bench"


def start_moto(log: Path):
    server = shutil.which("moto_server") or str(Path(sys.executable).parent / "moto_server")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([server, "-H", "127.0.0.1", "-p", str(port)], stdout=open(log, "wb"),
                            stderr=subprocess.STDOUT)
    os.environ.update({"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench",
                       "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"})
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc, port
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("moto_server did not start")
            time.sleep(0.2)


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--random", type=int, default=200)
    args = parser.parse_args()
    import pyarrow.fs as pafs

    import handdata
    from handdata.loaders.torch import FrameStream
    from loader import write_dataset

    work = Path(tempfile.mkdtemp(prefix="handdata-s3-bench-"))
    proc, port = start_moto(work / "moto.log")
    try:
        local = write_dataset(work, args.frames)
        query = f"endpoint_override=127.0.0.1:{port}&scheme=http&region=us-east-1"
        fs = pafs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http", region="us-east-1",
                               allow_bucket_creation=True)
        fs.create_dir(BUCKET)
        pafs.copy_files(str(local), f"{BUCKET}/arctic", source_filesystem=pafs.LocalFileSystem(),
                        destination_filesystem=fs)
        uri = f"s3://{BUCKET}/arctic?{query}"
        sizes = sum(s["bytes"] for s in handdata.open(local).shards)
        rows = len(handdata.open(local))
        order = np.random.default_rng(0).permutation(rows)[: args.random]
        print(f"{rows} frames, {sizes / 1e6:.1f} MB in {len(handdata.open(local).shards)} shards; "
              f"moto_server on 127.0.0.1:{port}")

        def floor_local():
            for s in handdata.open(local).shards:
                (local / s["path"]).read_bytes()

        def floor_s3():
            for s in handdata.open(local).shards:
                with fs.open_input_stream(f"{BUCKET}/arctic/{s['path']}") as f:
                    f.read()

        def scan(where):
            return lambda: handdata.open(where).remove_columns("image").to_table()

        def random_rows(where):
            def run():
                ds = handdata.open(where, decode=False)
                for i in order:
                    ds[int(i)]["image"]["bytes"]
            return run

        def stream(where, prefetch):
            def run():
                for _ in FrameStream(where, batch_size=16, seed=0, prefetch=prefetch):
                    pass
            return run

        hands = len(FrameStream(local, batch_size=16, seed=0, prefetch=0))
        cases = {
            "floor: read every shard whole": (floor_local, floor_s3, sizes / 1e6, "MB/s"),
            "scan: label columns (to_table)": (scan(local), scan(uri), rows, "rows/s"),
            f"random access: {len(order)} rows, image bytes": (random_rows(local), random_rows(uri), len(order), "rows/s"),
            "stream: FrameStream crops, prefetch 0": (stream(local, 0), stream(uri, 0), hands, "samples/s"),
            "stream: FrameStream crops, prefetch 16": (stream(local, 16), stream(uri, 16), hands, "samples/s"),
        }
        times = {name: ([], []) for name in cases}
        for _ in range(args.rounds):
            for name, (here, there, _, _) in cases.items():
                times[name][0].append(timed(here))
                times[name][1].append(timed(there))
        print(f"{'':44} {'local':>12} {'S3 (loopback)':>14} {'S3 / local':>10}")
        for name, (_, _, amount, unit) in cases.items():
            a, b = (statistics.median(t) for t in times[name])
            print(f"{name:44} {amount / a:>9.1f} {unit:<3}{amount / b:>11.1f} {unit:<3} {a / b:>9.2f}")
        import resource

        print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
              f"medians of {args.rounds} interleaved rounds")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
