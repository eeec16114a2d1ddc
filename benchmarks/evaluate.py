"""Benchmark: `handdata.evaluate.score` on 100,000 hands (50,000 two-hand frames, 3D and 2D predictions), against
a per-hand loop written the way the official scripts score (Ego-Exo4D's handpose/evaluation/evaluate.py: one
hand at a time, MPJPE and a Procrustes SVD each), run in the same process on a tenth of the hands and scaled.
The ground truth is synthetic (no dataset is read): the time is the metric code's. Run on one core:
OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/evaluate.py
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from handdata.evaluate import GroundTruth, align_predictions, score  # noqa: E402


def ground_truth(frames: int, rng: np.random.Generator) -> GroundTruth:
    j3, j2, valid, bbox = {}, {}, {}, {}
    for side, x in (("right", 0.1), ("left", -0.1)):
        j3[side] = np.array([x, 0.0, 0.5]) + rng.normal(0, 0.03, (frames, 21, 3))
        j2[side] = 600 * j3[side][..., :2] / j3[side][..., 2:] + 400
        valid[side] = rng.random((frames, 21)) > 0.1
        bbox[side] = np.concatenate([j2[side].min(1), j2[side].max(1)], 1)
    ids = np.array([f"bench/seq{i // 1000}/cam/{i}" for i in range(frames)], dtype=object)
    return GroundTruth(sample_id=ids, groups={"sequence": np.array([i.split("/")[1] for i in ids], dtype=object),
                                              "camera": np.full(frames, "cam", dtype=object)},
                       joints_3d=j3, joints_2d=j2, joints_valid=valid, present={s: np.ones(frames, bool) for s in j3},
                       bbox=bbox, eval_box={s: np.full((frames, 4), np.nan) for s in j3}, meta=[], frame=np.arange(frames))


def loop_baseline(gt: GroundTruth, pred: dict, hands: int) -> tuple[float, float]:
    """MPJPE and PA-MPJPE hand by hand (the official scripts' shape of computation)."""
    mpjpe, pa = [], []
    done = 0
    for i in range(len(gt.sample_id)):
        for side in ("right", "left"):
            if done == hands:
                return float(np.mean(mpjpe)), float(np.mean(pa))
            v = gt.joints_valid[side][i]
            g = (gt.joints_3d[side][i] - gt.joints_3d[side][i, 0])[v] * 1000
            p = (pred[side][i] - pred[side][i, 0])[v] * 1000
            mpjpe.append(np.linalg.norm(p - g, axis=1).mean())
            mu_g, mu_p = g.mean(0), p.mean(0)
            g0, p0 = g - mu_g, p - mu_p
            u, s, vt = np.linalg.svd(g0.T @ p0)
            d = np.sign(np.linalg.det(u @ vt))
            D = np.diag([1, 1, d])
            R = u @ D @ vt
            scale = (s * np.diag(D)).sum() / (p0 ** 2).sum()
            pa.append(np.linalg.norm(scale * p0 @ R.T + mu_g - g, axis=1).mean())
            done += 1
    return float(np.mean(mpjpe)), float(np.mean(pa))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    gt = ground_truth(args.frames, rng)
    pred3 = {s: gt.joints_3d[s] + rng.normal(0, 0.01, gt.joints_3d[s].shape) for s in ("right", "left")}
    pred2 = {s: gt.joints_2d[s] + rng.normal(0, 4, gt.joints_2d[s].shape) for s in ("right", "left")}
    table = pa.table({"sample_id": gt.sample_id.tolist(),
                      **{f"{s}_joints_3d": pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(
                          pa.array(pred3[s].reshape(-1)), 3), 21) for s in pred3},
                      **{f"{s}_joints_2d": pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(
                          pa.array(pred2[s].reshape(-1)), 2), 21) for s in pred2}})
    hands = 2 * args.frames
    start = time.perf_counter()
    pred = align_predictions(table, gt, "<bench>")
    aligned = time.perf_counter()
    report = score(gt, pred)
    scored = time.perf_counter()
    sample = hands // 10
    start_loop = time.perf_counter()
    loop_mpjpe, loop_pa = loop_baseline(gt, pred3, sample)
    loop = (time.perf_counter() - start_loop) * hands / sample
    m = report["metrics"]
    print(f"{hands:,} hands, 3D + 2D predictions, one core")
    print(f"  align predictions to the GT rows: {aligned - start:6.2f} s")
    print(f"  score (all metrics):              {scored - aligned:6.2f} s  ({hands / (scored - aligned):,.0f} hands/s)")
    print(f"  per-hand loop, MPJPE + PA only:   {loop:6.2f} s  (timed on {sample:,} hands, scaled)")
    print(f"  ratio loop / handdata (total):    {loop / (scored - start):6.1f}x")
    print(f"  MPJPE {m['mpjpe_mm']['all']:.3f} mm (loop on its subset {loop_mpjpe:.3f}), PA-MPJPE "
          f"{m['pa_mpjpe_mm']['all']:.3f} mm (loop {loop_pa:.3f}), MRRPE {m['mrrpe_mm']:.3f} mm, "
          f"2D L2 {m['l2_224_px']['all']:.3f} px at 224")


if __name__ == "__main__":
    main()
