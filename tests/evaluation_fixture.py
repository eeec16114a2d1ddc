"""Fixed arrays for the evaluation protocols' parity tests: a few hundred hands, the same ones the official scorers
were run on out of tree (tests/test_protocols.py holds the numbers they gave).

`hands(seed, n, size)` gives per side: GT 3D joints (metres, camera frame, mano21), their projection (pixels),
joint validity (a few joints invalid, a few hands with under 10 valid joints), presence (missing hands, frames
with one hand), boxes, and predictions (GT plus noise, some hands without one); image sizes vary (non-square).
Everything is drawn from numpy's seeded generator: anyone gets the same arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SIDES = ("right", "left")
# A right hand at rest, mano21 order (metres, wrist at the origin; fingers along +x)
BASE = np.array([
    [0.0, 0.0, 0.0], [0.095, 0.022, 0.0], [0.125, 0.025, 0.0], [0.150, 0.027, 0.0],
    [0.095, 0.0, 0.0], [0.128, 0.0, 0.0], [0.155, 0.0, 0.0], [0.080, -0.040, 0.0], [0.100, -0.045, 0.0],
    [0.115, -0.048, 0.0], [0.090, -0.020, 0.0], [0.120, -0.022, 0.0], [0.145, -0.024, 0.0], [0.025, 0.030, 0.0],
    [0.045, 0.050, 0.0], [0.065, 0.065, 0.0], [0.085, 0.078, 0.0], [0.172, 0.028, 0.0], [0.180, 0.0, 0.0],
    [0.168, -0.025, 0.0], [0.130, -0.050, 0.0]])
SIZES = np.array([[1920, 1080], [1280, 720], [636, 480], [512, 512], [840, 600]])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def hands(seed: int = 0, n: int = 160, missing: bool = True, all_valid: bool = False) -> dict:
    """`missing`: some present hands get no prediction; `all_valid`: every joint of a present hand is valid (as
    FreiHAND's ground truth is)."""
    rng = np.random.default_rng(seed)
    size = SIZES[rng.integers(len(SIZES), size=n)].astype(np.int32)
    f = rng.uniform(0.6, 1.1, n) * size.max(1)
    k = np.stack([f, f * rng.uniform(0.98, 1.02, n), size[:, 0] / 2 + rng.normal(0, 6, n),
                  size[:, 1] / 2 + rng.normal(0, 6, n)], 1)
    out = {"size": size, "intrinsics": k}
    for s, side in enumerate(SIDES):
        mirror = np.array([1.0, 1.0, 1.0]) if side == "right" else np.array([-1.0, 1.0, 1.0])
        j3 = np.zeros((n, 21, 3))
        for i in range(n):
            scale = rng.uniform(0.8, 1.15)
            centre = np.array([(-0.12 if side == "right" else 0.12) + rng.normal(0, 0.05),
                               rng.normal(0.05, 0.04), rng.uniform(0.3, 0.7)])
            j3[i] = (BASE * mirror * scale) @ _rotation(rng).T + centre
        uv = j3[..., :2] / j3[..., 2:] * k[:, None, :2] + k[:, None, 2:]
        present = rng.random(n) < 0.85
        present[rng.random(n) < 0.1] = False  # more one-hand frames
        valid = rng.random((n, 21)) < 0.93
        few = rng.random(n) < 0.06  # hands with under 10 valid joints (AssemblyHands' toolkit skips them)
        valid[few] = rng.random((few.sum(), 21)) < 0.3
        valid &= present[:, None]
        if all_valid:
            valid = np.repeat(present[:, None], 21, 1)
        valid_2d = valid | ((rng.random((n, 21)) < 0.15) & present[:, None])  # Ego-Exo4D: 2D annotated, 3D not
        occluded = (rng.random((n, 21)) < 0.25) & present[:, None]
        box = np.concatenate([uv.min(1) - rng.uniform(5, 25, (n, 2)), uv.max(1) + rng.uniform(5, 25, (n, 2))], 1)
        noise3 = rng.normal(0, 0.012, (n, 21, 3)) + rng.normal(0, 0.02, (n, 1, 3))
        p3 = j3 + noise3
        p2 = uv + rng.normal(0, 6, (n, 21, 2)) + rng.normal(0, 4, (n, 1, 2))
        predicted = present & ((rng.random(n) < 0.95) | (not missing))
        p3[~predicted], p2[~predicted] = np.nan, np.nan
        gt3 = np.where(present[:, None, None], j3, np.nan)
        gt2 = np.where(present[:, None, None], uv, np.nan)
        out[side] = {"present": present, "joints_3d": gt3, "joints_2d": gt2, "joints_valid": valid,
                     "joints_2d_valid": valid_2d, "occluded": occluded, "bbox": np.where(present[:, None], box, np.nan),
                     "pred_3d": p3, "pred_2d": p2}
    return out


def batch(fixture: dict, dataset: str, with_occlusion: bool = False):
    """The fixture as the protocols read a dataset: one `handdata.evaluation.inputs.Batch`."""
    from handdata.evaluation.inputs import Batch, Hands
    import pyarrow as pa

    n = len(fixture["size"])
    hand = {}
    for side in SIDES:
        h = fixture[side]
        hand[side] = Hands(present=h["present"], joints_3d=h["joints_3d"], joints_2d=h["joints_2d"],
                           joints_valid=h["joints_valid"], joints_2d_valid=h["joints_2d_valid"] & h["present"][:, None],
                           occluded=h["occluded"] if with_occlusion else np.zeros((n, 21), bool),
                           has_occlusion=h["present"] & with_occlusion, bbox=h["bbox"], eval_box=np.full((n, 4), np.nan),
                           annotated=h["joints_valid"], excluded=np.zeros(n, bool))
    pred = {(side, kind): fixture[side][f"pred_{kind}"] for side in SIDES for kind in ("3d", "2d")}
    ids = np.array([f"{dataset}/s/0/{i}" for i in range(n)], dtype=object)
    return Batch(start=0, sample_id=ids, dataset=np.array([dataset] * n, dtype=object),
                 groups={"sequence": np.array(["s"] * n, dtype=object), "camera": np.array(["0"] * n, dtype=object),
                         "dataset": np.array([dataset] * n, dtype=object)},
                 frame=np.arange(n), size=fixture["size"], intrinsics=fixture["intrinsics"],
                 meta=pa.array(["{}"] * n), hands=hand, pred=pred)


def write_folder(folder: Path, rows: int, chunk: int = 1 << 16, missing: bool = False,
                 images: dict | None = None, predictions: bool = True) -> tuple[Path, Path, list]:
    """(dataset folder, predictions folder, the arrays of each shard): a converted H2O-like dataset of `rows`
    two-hand frames in the shard layout (the frame schema, tiny JPEGs, `chunk` rows per shard, the arrays of
    `hands(seed=shard index)`) and its predictions (handdata.write_predictions, one file per shard). An absent
    hand's values are NaN, as the H2O and Ego-Exo4D converters write them. `images`: (width, height) -> JPEGs of that
    size (one of SIZES each), stored in turn (default: one 8 x 8 JPEG for all); `predictions=False` writes none."""
    import json

    import cv2
    import pyarrow.parquet as pq

    from handdata.core.schema import frame_schema
    from handdata.dataset.manifest import Manifest
    from handdata.dataset.shards import writer_options
    from handdata.evaluation import write_predictions
    from handdata.io.atomic import file_digest

    schema = frame_schema()
    parts = folder.parent / "predictions"  # a folder of Parquet files, one per shard
    parts.mkdir(parents=True, exist_ok=True)
    tiny = [cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()]
    (folder / "shards").mkdir(parents=True, exist_ok=True)
    shards, arrays = [], []
    for k, start in enumerate(range(0, rows, chunk)):
        n = min(chunk, rows - start)
        fx = hands(k, n=n, missing=missing)
        arrays.append(fx)
        ids = [f"bench/seq{(start + i) // 1000}/cam/{start + i}" for i in range(n)]
        columns = {"sample_id": ids, "dataset": ["h2o"] * n, "split": ["val"] * n,
                   "sequence": [i.split("/")[1] for i in ids], "camera": ["cam"] * n,
                   "frame": np.arange(start, start + n),
                   "image": [{"bytes": _pick(images, fx["size"][j], start + j, tiny), "path": f"{i}.jpg"}
                             for j, i in enumerate(ids)],
                   "image_width": fx["size"][:n, 0], "image_height": fx["size"][:n, 1],
                   "intrinsics": fx["intrinsics"][:n].astype(np.float32), "meta": ["{}"] * n,
                   "camera_model": ["pinhole"] * n}
        for side in SIDES:
            h = fx[side]
            columns[f"{side}_valid"] = h["present"][:n]
            columns[f"{side}_joints_2d"] = h["joints_2d"][:n].astype(np.float32)
            columns[f"{side}_joints_3d"] = h["joints_3d"][:n].astype(np.float32)
            columns[f"{side}_joints_valid"] = h["joints_valid"][:n]
            columns[f"{side}_joints_2d_valid"] = h["joints_valid"][:n]  # v4: the copy, as converters write it
            columns[f"{side}_bbox"] = h["bbox"][:n].astype(np.float32)
        batch = schema.batch(columns, n)
        path = folder / "shards" / f"bench-{k:05d}.parquet"
        with pq.ParquetWriter(path, schema.arrow, **writer_options(schema.arrow)) as writer:
            writer.write_batch(batch)
        shards.append({"path": f"shards/{path.name}", "rows": n, "bytes": path.stat().st_size,
                       "sha256": file_digest(path), "row_groups": [n]})
        if predictions:
            predicted = {f"{side}_joints_{kind}": fx[side][f"pred_{kind}"][:n] for side in SIDES for kind in ("3d", "2d")}
            write_predictions(parts / f"{k:05d}.parquet", ids, **predicted)  # float32, as a user's file is
    record = {"id": "bench", "shards": shards, "skipped": {}, "errors": [],
              "counts": {"frames": rows, **{s: {"valid": 0, "with_3d": 0, "with_mask": 0} for s in SIDES}}}
    manifest = Manifest.build({"dataset": "h2o", "root": str(folder), "options": {}, "images": "embed", "limit": None},
                              [record], [], {}, {})
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return folder, parts, arrays


def interhand(seed: int = 0) -> tuple[dict, np.ndarray]:
    """`hands(seed, missing=False)` with InterHand2.6M's extras: hand_type_valid (false where i % 9 == 4), and on
    one-hand rows where i % 7 == 3 a prediction for the absent hand too (the other's, mirrored in x): a handedness
    error no joint error sees. Returns (fixture, hand_type_valid)."""
    fx = hands(seed, missing=False)
    n = len(fx["size"])
    for side, other in (("right", "left"), ("left", "right")):
        extra = ~fx[side]["present"] & fx[other]["present"] & (np.arange(n) % 7 == 3)
        fx[side]["pred_3d"][extra] = fx[other]["pred_3d"][extra] * np.array([-1.0, 1.0, 1.0])
    return fx, np.arange(n) % 9 != 4


def _pick(images: dict | None, size, k: int, default: list) -> bytes:
    pool = default if images is None else images[(int(size[0]), int(size[1]))]
    return pool[k % len(pool)]
