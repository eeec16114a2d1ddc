"""Benchmark: every `handdata eval` protocol on 100,000 hands (50,000 two-hand frames with 3D and 2D predictions, the
arrays of tests/evaluation_fixture.py at scale), through the real scoring path (`align`, then `score` reading the
GT columns batch by batch from Arrow), against a per-hand loop written the way the official scripts score
(Ego-Exo4D's evaluate.py: one hand at a time, MPJPE and a Procrustes SVD each), run in the same process on a
tenth of the hands and scaled. No Parquet is read: the time is the metric code's. Then `--folder-rows N` (default
1,000,000): a dataset folder of N rows in the shard layout (tests/evaluation_fixture.write_folder: the frame
schema, tiny JPEGs, 65,536-row shards) and predictions for every hand (handdata.write_predictions), scored by
`handdata eval` end to end in a fresh process, with the workers it starts: wall time, CPU, the main process's
peak memory and the largest worker's (VmHWM), against its floor run interleaved with it: the decode of the columns
eval reads (of the shards and of the predictions, to numpy) in as many processes. `--small`: CI's size. The first
part on one core:
OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/evaluate.py
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from evaluation_fixture import hands as fixture_hands, write_folder  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parent))
from floors import load, median, ratio  # noqa: E402

from handdata.evaluation import PROTOCOLS  # noqa: E402
from handdata.evaluation.predictions import align  # noqa: E402
from handdata.evaluation.protocol import score  # noqa: E402

SIDES = ("right", "left")
DATASET_OF = {"wildhands": "egoexo4d", "arctic": "arctic", "egoexo4d": "egoexo4d", "assemblyhands": "assemblyhands",
              "freihand": "h2o", "hamer": "h2o", "handdata": "h2o"}


def _fixed(values: np.ndarray, mask: np.ndarray | None = None) -> pa.Array:
    array = pa.array(values.reshape(-1))
    for k, size in enumerate(reversed(values.shape[1:])):
        last = k == len(values.shape) - 2
        array = pa.FixedSizeListArray.from_arrays(array, size, mask=pa.array(mask) if last and mask is not None else None)
    return array


class TableDataset:
    """What the scorer reads of a dataset (column names, record batches), over an in-memory Arrow table."""

    def __init__(self, table: pa.Table):
        self.table, self.column_names = table, table.column_names

    def iter_batches(self, columns):
        yield from self.table.select(columns).to_batches(max_chunksize=65_536)


def tables(fx: dict, dataset: str) -> tuple[TableDataset, pa.Table]:
    n = len(fx["size"])
    ids = [f"{dataset}/seq{i // 1000}/cam/{i}" for i in range(n)]
    gt = {"sample_id": pa.array(ids), "dataset": pa.array([dataset] * n), "sequence": pa.array([i.split("/")[1] for i in ids]),
          "camera": pa.array(["cam"] * n), "frame": pa.array(np.arange(n)), "image_width": pa.array(fx["size"][:, 0]),
          "image_height": pa.array(fx["size"][:, 1]), "intrinsics": _fixed(fx["intrinsics"]), "meta": pa.array(["{}"] * n)}
    pred = {"sample_id": pa.array(ids)}
    for side in SIDES:
        h = fx[side]
        gt[f"{side}_valid"] = pa.array(h["present"])
        for name in ("joints_3d", "joints_2d", "bbox"):
            gt[f"{side}_{name}"] = _fixed(h[name])
        gt[f"{side}_joints_valid"] = _fixed(h["joints_valid"])
        gt[f"{side}_joints_2d_valid"] = _fixed(h["joints_2d_valid"] & h["present"][:, None])
        gt[f"{side}_joints_occluded"] = _fixed(h["occluded"])
        for kind in ("3d", "2d"):
            values = h[f"pred_{kind}"]
            pred[f"{side}_joints_{kind}"] = _fixed(np.nan_to_num(values), ~np.isfinite(values).all((1, 2)))
    return TableDataset(pa.table(gt)), pa.table(pred)


def loop_baseline(fx: dict, hands: int) -> float:
    """MPJPE and PA-MPJPE hand by hand (the official scripts' shape of computation); seconds for `hands` hands."""
    start, done = time.perf_counter(), 0
    for i in range(len(fx["size"])):
        for side in SIDES:
            h = fx[side]
            v = h["joints_valid"][i]
            if v.sum() < 3 or not np.isfinite(h["pred_3d"][i]).all():
                continue
            g, p = h["joints_3d"][i][v] * 1000, h["pred_3d"][i][v] * 1000
            np.linalg.norm(p - g, axis=1).mean()
            g0, p0 = g - g.mean(0), p - p.mean(0)
            u, s, vt = np.linalg.svd(g0.T @ p0)
            d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
            scale = (s * np.diag(d)).sum() / (p0 ** 2).sum()
            np.linalg.norm(scale * p0 @ (u @ d @ vt).T + g.mean(0) - g, axis=1).mean()
            done += 1
            if done == hands:
                return time.perf_counter() - start
    return time.perf_counter() - start


SCORE_IN_A_CHILD = """
import sys, time
sys.path.insert(0, sys.argv[4])
from workers import WorkerPeak
from handdata.core.options import RunOptions
from handdata.evaluation import evaluate
if __name__ == "__main__":
    with WorkerPeak() as peak:
        start = time.perf_counter()
        evaluate(sys.argv[1], sys.argv[2], protocol=sys.argv[3], run=RunOptions(workers=int(sys.argv[5])))
        took = time.perf_counter() - start
    cpu = peak.own_cpu_s + peak.cpu_s
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss across exec, so it would be the benchmark's own peak
    hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM")][0].split()[1]
    print(took, int(hwm) / 1024, peak.mb, cpu)
"""


DECODE_IN_A_CHILD = """
import sys, time
from multiprocessing import get_context
from pathlib import Path
import pyarrow as pa
import pyarrow.parquet as pq
sys.path.insert(0, sys.argv[4])
from workers import WorkerPeak

def to_numpy(column):  # a column as numpy values: fixed-size lists flattened to their leaf values
    for chunk in column.chunks:
        while pa.types.is_fixed_size_list(chunk.type) or pa.types.is_list(chunk.type):
            chunk = chunk.flatten()
        chunk.to_numpy(zero_copy_only=False)

def decode(job):  # one shard's columns that eval reads, and the predictions' columns for its rows
    shard, columns, predictions = job
    table = pq.read_table(shard, columns=[c for c in columns if c in pq.read_schema(shard).names])
    for name in table.column_names:
        to_numpy(table.column(name))
    pred = pq.read_table(predictions)
    for name in pred.column_names:
        to_numpy(pred.column(name))
    return table.num_rows

if __name__ == "__main__":
    folder, predictions, columns, workers = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3].split(","), int(sys.argv[5])
    with WorkerPeak() as peak:
        start = time.perf_counter()
        jobs = [(str(s), columns, str(p)) for s, p in zip(sorted((folder / "shards").glob("*.parquet")),
                                                           sorted(predictions.glob("*.parquet")))]
        if workers > 1:
            with get_context("fork").Pool(workers) as pool:
                rows = sum(pool.imap_unordered(decode, jobs))
        else:
            rows = sum(map(decode, jobs))
        took = time.perf_counter() - start
    print(took, peak.own_cpu_s + peak.cpu_s)
"""


def folder_benchmark(rows: int, repeat: int, protocols: tuple[str, ...]) -> None:
    import subprocess
    import tempfile

    from handdata.evaluation.inputs import columns_for
    from handdata.evaluation.protocol import PARALLEL_MIN_ROWS

    with tempfile.TemporaryDirectory() as tmp:
        made = time.perf_counter()
        folder, predictions, _ = write_folder(Path(tmp) / "dataset", rows)
        size = sum(p.stat().st_size for p in folder.rglob("*.parquet")) / 1e6
        workers = 2 if rows >= PARALLEL_MIN_ROWS else 1  # below, eval scores in its own process
        print(f"{rows:,} rows in the shard layout ({size:.0f} MB, predictions "
              f"{sum(p.stat().st_size for p in predictions.iterdir()) / 1e6:.0f} MB; written in "
              f"{time.perf_counter() - made:.0f} s), {workers} process(es); medians of {repeat}, interleaved; {load()}")
        script, floor_script = Path(tmp) / "score.py", Path(tmp) / "decode.py"  # files, not -c: the fork server
        script.write_text(SCORE_IN_A_CHILD)                                    # re-imports the main module
        floor_script.write_text(DECODE_IN_A_CHILD)
        here = str(Path(__file__).parent)
        for protocol in protocols:
            columns = columns_for(PROTOCOLS[protocol].reads | {"joints_valid"})
            evals, floors = [], []
            for _ in range(repeat):
                proc = subprocess.run([sys.executable, str(script), str(folder), str(predictions), protocol, here,
                                       str(workers)], capture_output=True, text=True, check=True)
                evals.append(list(map(float, proc.stdout.split()[-4:])))
                proc = subprocess.run([sys.executable, str(floor_script), str(folder), str(predictions),
                                       ",".join(columns), here, str(workers)], capture_output=True, text=True, check=True)
                floors.append(list(map(float, proc.stdout.split()[-2:])))
            seconds, main_mb, worker_mb, cpu = (median(v) for v in zip(*evals))
            floor_s, floor_cpu = (median(v) for v in zip(*floors))
            print(f"  handdata eval --protocol {protocol:<10} --workers {workers}: {seconds:6.2f} s ({cpu:.2f} s CPU), "
                  f"peak {main_mb:5.0f} MB (main process), {worker_mb:5.0f} MB (largest worker) | decode floor (the "
                  f"{len(columns)} columns it reads and the predictions, to numpy): {floor_s:6.2f} s ({floor_cpu:.2f} s CPU)")
            ratio(f"eval --protocol {protocol} on {rows:,} rows / decode of its columns ({workers} processes, wall)",
                  floor_s / seconds, 0.5, f"CPU {floor_cpu / cpu:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=66_000)
    parser.add_argument("--folder-rows", type=int, default=1_000_000, help="0: skip the dataset-folder run")
    parser.add_argument("--repeat", type=int, default=5, help="runs of eval and of its decode floor, interleaved")
    parser.add_argument("--small", action="store_true", help="CI's size: only the folder run, on one 16,384-row "
                        "shard (scored in one process: a pool starts from PARALLEL_MIN_ROWS), the handdata protocol, 3 runs")
    args = parser.parse_args()
    if args.small:
        folder_benchmark(1 << 14, 3, ("handdata",))
        return
    made = time.perf_counter()
    fx = fixture_hands(0, n=args.frames, missing=False)  # egoexo4d refuses a scored hand without a prediction
    hands = int(fx["right"]["present"].sum() + fx["left"]["present"].sum())
    print(f"{args.frames:,} frames, {hands:,} GT hands, 3D + 2D predictions, one core "
          f"(arrays made in {time.perf_counter() - made:.1f} s)")
    loop = loop_baseline(fx, hands // 10) * 10
    print(f"  per-hand loop (MPJPE + PA only, timed on a tenth, scaled): {loop:6.2f} s")
    for name, protocol in PROTOCOLS.items():
        if name not in DATASET_OF:  # hot3d scores the frames its meta names (HOT3D's own rows)
            print(f"  {name:<14} not here: it scores the frames a HOT3D conversion's meta names")
            continue
        dataset, predictions = tables(fx, DATASET_OF[name])
        start = time.perf_counter()
        aligned = align(predictions, dataset.table.column("sample_id").combine_chunks(), "<bench>")
        result = score(dataset, aligned, [protocol])[name]
        took = time.perf_counter() - start
        label, path = protocol.headline[0]
        value = result["metrics"]
        for key in path:
            value = value[key]
        print(f"  {name:<14} on {DATASET_OF[name]:<14} {took:6.2f} s  ({hands / took:9,.0f} hands/s, "
              f"{loop / took:5.1f}x the loop)  {label} {value:.3f}")
    if args.folder_rows:
        folder_benchmark(args.folder_rows, args.repeat, ("handdata", "wildhands"))


if __name__ == "__main__":
    main()
