"""Benchmark: `handdata verify` on 10,000 files (4 KB each) with a sha256 list, first run and second run (the cache:
a stat per file), against hashing the same files with hashlib in one loop (the baseline, same process).
Run: python benchmarks/verify.py [--files 10000]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

from handdata.quality.verify import verify


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=10_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="handdata-bench-verify-") as tmp:
        tmp = Path(tmp)
        os.environ["XDG_CACHE_HOME"] = str(tmp / "cache")
        listed = {}
        for i in range(args.files):
            path = tmp / "dl" / f"part{i // 1000:02d}" / f"file{i:05d}.bin"
            path.parent.mkdir(parents=True, exist_ok=True)
            data = os.urandom(4096)
            path.write_bytes(data)
            listed["/" + path.relative_to(tmp / "dl").as_posix()] = hashlib.sha256(data).hexdigest()
        (tmp / "checksum.json").write_text(json.dumps(listed))
        start = time.perf_counter()
        for key in listed:
            hashlib.sha256((tmp / "dl" / key.lstrip("/")).read_bytes()).hexdigest()
        baseline = time.perf_counter() - start
        timings = []
        for _ in range(2):
            start = time.perf_counter()
            report = verify("arctic", tmp / "dl", tmp / "checksum.json")
            timings.append(time.perf_counter() - start)
            assert report.ok
        print(f"{args.files} files: hashlib loop {baseline:.2f} s; verify first run {timings[0]:.2f} s "
              f"({timings[0] / baseline:.2f}x the loop, extra-file scan and cache write included), second run "
              f"{timings[1]:.2f} s ({report.cached} from the cache; target < 1 s)")


if __name__ == "__main__":
    main()
