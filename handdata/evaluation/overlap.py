"""`handdata overlap`: the frames training datasets share with evaluation datasets. A zero-shot number is only as
good as this check.

Three kinds of sharing, each counted per (training, evaluation) pair:
- identity: the same source frame under each source's naming. EPIC-KITCHENS frames are named alike by VISOR,
  EpicHands (built on VISOR val) and HInt's EPIC images: `epic-kitchens/<video>/<frame>`; HInt's Ego4D images are
  the Ego4D video frame `ego4d/<video_uid>/0/<frame>` (where ego4d.json mapped their clip); every other source names a frame
  `<dataset>/<sequence>/<camera>/<frame>` (its sample_id);
- bytes: identical encoded images (SHA-256);
- perceptual: the same picture re-encoded (another JPEG quality, another format): a 64-bit DCT hash of a small
  greyscale decode (pHash: 32x32, the 8x8 lowest frequencies against their median) within `max_hamming` bits,
  confirmed by 16x16 thumbnails that differ nowhere by more than `max_thumb_diff` grey levels (two frames of
  one scene can share a hash where a hand moved; a re-encoded copy differs by a level or two everywhere). Candidates come from hash bands
  (5 bands: two hashes within 4 bits agree on at least one), so the comparison is not all pairs.
Pairs found by bytes are not repeated as perceptual. The shared ids go to a Parquet file
(train_dataset, train_sample_id, eval_dataset, eval_sample_id, kind, hamming).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.core.options import RunOptions
from handdata.execution.jobs import run_jobs
from handdata.dataset.manifest import listed_path
from handdata.dataset.shards import row_groups
from handdata.io.atomic import check_output, write_atomic
from handdata.io.errors import HanddataError
from handdata.io.media import decode

log = logging.getLogger(__name__)
EPIC_KITCHENS = ("visor", "epichands")  # sources that name EPIC-KITCHENS frames by video and frame number
HASH_SIDE, THUMB_SIDE = 32, 16
BANDS = ((0, 13), (13, 26), (26, 39), (39, 52), (52, 64))  # bit ranges of the 64-bit hash
MAX_BUCKET_PAIRS = 1_000_000  # a hash band shared by more pairs than this (blank frames) is not expanded
KINDS = ("identity", "bytes", "perceptual")
COLUMNS = ["sample_id", "dataset", "sequence", "camera", "frame", "image"]


@dataclass
class Fingerprints:
    """Per row of a dataset: sample_id, identity key, SHA-256, 64-bit pHash, 16x16 thumbnail (uint8), whether the
    image decoded (the hash and thumbnail are meaningless where it did not)."""

    path: str
    sample_id: np.ndarray
    identity: np.ndarray
    sha256: np.ndarray
    phash: np.ndarray
    thumb: np.ndarray
    decoded: np.ndarray

    @property
    def undecodable(self) -> int:
        return int((~self.decoded).sum())


@dataclass
class PairResult:
    train: str
    eval: str
    train_rows: int
    eval_rows: int
    counts: dict[str, int]
    eval_rows_shared: int
    bucket_pairs_not_compared: int = 0

    @property
    def overlaps(self) -> bool:
        return any(self.counts.values())


@dataclass
class OverlapReport:
    pairs: list[PairResult]
    out: Path | None
    shared: pa.Table = field(repr=False, default=None)

    @property
    def overlaps(self) -> bool:
        return any(p.overlaps for p in self.pairs)


def identity_key(dataset: str, sequence: str, camera: str, frame: int) -> str:
    if dataset in EPIC_KITCHENS:
        return f"epic-kitchens/{sequence}/{frame}"
    if dataset == "hint":  # HInt's rows carry their source frame: camera `<source>-...` (converters/hint.py)
        from handdata.converters.hint import frame_source

        source = frame_source(camera)
        if source == "epick":
            return f"epic-kitchens/{sequence}/{frame}"
        if source == "ego4d":  # the canonical video's frame, as the Ego4D converter names it (camera "0")
            return f"ego4d/{sequence}/0/{frame}"
        return f"hint-{source}/{sequence}/{frame}"  # New Days, and Ego4D clips not mapped to their video
    return f"{dataset}/{sequence}/{camera}/{frame}"


def perceptual_hash(grey: np.ndarray) -> tuple[int, np.ndarray]:
    """(pHash as an int, the 16x16 thumbnail) of a greyscale image."""
    small = cv2.resize(grey, (HASH_SIDE, HASH_SIDE), interpolation=cv2.INTER_AREA).astype(np.float32)
    low = cv2.dct(small)[:8, :8].reshape(-1)
    bits = low > np.median(low)
    value = int(np.packbits(bits).view(">u8")[0])
    thumb = cv2.resize(grey, (THUMB_SIDE, THUMB_SIDE), interpolation=cv2.INTER_AREA)
    return value, thumb


def _reduce_for(data: bytes) -> int:
    return 8 if data[:2] == b"\xff\xd8" else 1  # JPEG: decode at 1/8 directly; others decode whole


def fingerprint_shard(dataset: str, shard: str) -> dict:
    """The fingerprints of one shard's rows (a worker's job; streamed in batches of 64 rows)."""
    from handdata.dataset.open import Dataset

    data = Dataset(dataset, decode=False)
    ids, keys, shas, hashes, thumbs, decoded = [], [], [], [], [], []
    rel = listed_path(shard, None)
    for batch in (b for _, batches in row_groups(data.store.source(rel), COLUMNS, 64, f"{data.store.display}/{rel}")
                  for b in batches):
        for row in batch.to_pylist():
            image = data.image_bytes(row["image"])
            ids.append(row["sample_id"])
            keys.append(identity_key(row["dataset"], row["sequence"], row["camera"], row["frame"]))
            shas.append(hashlib.sha256(image).digest())
            grey = decode(bytes(image), reduce=_reduce_for(image), color=False)
            ok = grey is not None and grey.size > 0
            value, thumb = perceptual_hash(grey) if ok else (0, np.zeros((THUMB_SIDE, THUMB_SIDE), np.uint8))
            hashes.append(value)
            thumbs.append(thumb)
            decoded.append(ok)
    return {"ids": ids, "keys": keys, "shas": shas, "hashes": np.array(hashes, np.uint64),
            "thumbs": np.array(thumbs, np.uint8).reshape(-1, THUMB_SIDE, THUMB_SIDE), "decoded": np.array(decoded, bool)}


class _Fingerprint:
    """One shard's fingerprints, as a job of the runner."""

    def __call__(self, job: tuple[str, str], folder) -> tuple[dict, list[str]]:
        return fingerprint_shard(*job), []

    @staticmethod
    def failure(job: tuple[str, str], message: str) -> dict:
        raise HanddataError(job[0], job[1], f"fingerprinting it, {message}")


def fingerprints(dataset: str | Path, run: RunOptions | None = None) -> Fingerprints:
    from handdata.dataset.open import Dataset

    data = Dataset(dataset, decode=False)
    jobs = [(str(dataset), s.path) for s in data.metadata.shards]
    done = {id(job): part for job, part in run_jobs(_Fingerprint(), jobs, run or RunOptions(), name=lambda j: j[1],
                                                    bar=f"fingerprints {str(dataset).rstrip('/').rsplit('/', 1)[-1].split('?')[0]}", total=len(jobs))}
    parts = [done[id(job)] for job in jobs]
    join = lambda key: [x for p in parts for x in p[key]]  # noqa: E731
    thumbs = [p["thumbs"] for p in parts if len(p["thumbs"])]
    result = Fingerprints(str(dataset), np.array(join("ids"), dtype=object), np.array(join("keys"), dtype=object),
                          np.array(join("shas"), dtype=object),
                          np.concatenate([p["hashes"] for p in parts]) if parts else np.zeros(0, np.uint64),
                          np.concatenate(thumbs) if thumbs else np.zeros((0, THUMB_SIDE, THUMB_SIDE), np.uint8),
                          np.concatenate([p["decoded"] for p in parts]) if parts else np.zeros(0, bool))
    if result.undecodable:
        log.warning("%s: %d images do not decode; they are compared by identity and bytes only", dataset,
                    result.undecodable)
    return result


def _popcount(x: np.ndarray) -> np.ndarray:
    return np.unpackbits(x.astype(">u8").view(np.uint8).reshape(-1, 8), axis=1).sum(1)


def _band(hashes: np.ndarray, bits: tuple[int, int]) -> np.ndarray:
    lo, hi = bits
    return (hashes >> np.uint64(64 - hi)) & np.uint64((1 << (hi - lo)) - 1)


def _candidates(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Index pairs (i into a, j into b) sharing a hash band, and the number of pairs in buckets too large to expand."""
    pairs_i, pairs_j, skipped = [], [], 0
    for bits in BANDS:
        band_a, band_b = _band(a, bits), _band(b, bits)
        order_a, order_b = np.argsort(band_a, kind="stable"), np.argsort(band_b, kind="stable")
        sorted_a, sorted_b = band_a[order_a], band_b[order_b]
        shared = np.intersect1d(sorted_a, sorted_b)
        starts_a, ends_a = np.searchsorted(sorted_a, shared, "left"), np.searchsorted(sorted_a, shared, "right")
        starts_b, ends_b = np.searchsorted(sorted_b, shared, "left"), np.searchsorted(sorted_b, shared, "right")
        for sa, ea, sb, eb in zip(starts_a, ends_a, starts_b, ends_b):
            rows_a, rows_b = order_a[sa:ea], order_b[sb:eb]
            if len(rows_a) * len(rows_b) > MAX_BUCKET_PAIRS:
                skipped += len(rows_a) * len(rows_b)
                continue
            pairs_i.append(np.repeat(rows_a, len(rows_b)))
            pairs_j.append(np.tile(rows_b, len(rows_a)))
    if not pairs_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), skipped
    pairs = np.unique(np.stack([np.concatenate(pairs_i), np.concatenate(pairs_j)], 1), axis=0)
    return pairs[:, 0], pairs[:, 1], skipped


def compare(train: Fingerprints, evaluation: Fingerprints, max_hamming: int = 4,
            max_thumb_diff: int = 12) -> tuple[PairResult, pa.Table]:
    rows: dict[str, list] = {"train_sample_id": [], "eval_sample_id": [], "kind": [], "hamming": []}

    def add(i: np.ndarray, j: np.ndarray, kind: str, hamming=None) -> None:
        rows["train_sample_id"] += train.sample_id[i].tolist()
        rows["eval_sample_id"] += evaluation.sample_id[j].tolist()
        rows["kind"] += [kind] * len(i)
        rows["hamming"] += [None] * len(i) if hamming is None else [int(h) for h in hamming]

    for kind, attr in (("identity", "identity"), ("bytes", "sha256")):
        index = {}
        for j, value in enumerate(getattr(evaluation, attr)):
            index.setdefault(value, []).append(j)
        i_found, j_found = [], []
        for i, value in enumerate(getattr(train, attr)):
            for j in index.get(value, ()):
                i_found.append(i)
                j_found.append(j)
        add(np.array(i_found, np.int64), np.array(j_found, np.int64), kind)
    i, j, skipped = _candidates(train.phash, evaluation.phash)
    if len(i):
        decodable = train.decoded[i] & evaluation.decoded[j]
        i, j = i[decodable], j[decodable]
        distance = _popcount(train.phash[i] ^ evaluation.phash[j])
        thumb_diff = np.abs(train.thumb[i].astype(np.int16) - evaluation.thumb[j]).max((1, 2))
        same_bytes = train.sha256[i] == evaluation.sha256[j]
        keep = (distance <= max_hamming) & (thumb_diff <= max_thumb_diff) & ~same_bytes
        add(i[keep], j[keep], "perceptual", distance[keep])
    table = pa.table({"train_dataset": pa.array([train.path] * len(rows["kind"]), pa.string()),
                      "train_sample_id": pa.array(rows["train_sample_id"], pa.string()),
                      "eval_dataset": pa.array([evaluation.path] * len(rows["kind"]), pa.string()),
                      "eval_sample_id": pa.array(rows["eval_sample_id"], pa.string()),
                      "kind": pa.array(rows["kind"], pa.string()), "hamming": pa.array(rows["hamming"], pa.int32())})
    counts = {kind: rows["kind"].count(kind) for kind in KINDS}
    if skipped:
        log.warning("%s vs %s: %d candidate pairs in oversized hash buckets (near-blank frames) not compared",
                    train.path, evaluation.path, skipped)
    result = PairResult(train.path, evaluation.path, len(train.sample_id), len(evaluation.sample_id), counts,
                        len(set(rows["eval_sample_id"])), skipped)
    return result, table


def overlap(datasets: list[str | Path], against: list[str | Path], out: str | Path | None = None,
            max_hamming: int = 4, max_thumb_diff: int = 12, run: RunOptions | None = None,
            **run_options) -> OverlapReport:
    """Every training dataset compared with every evaluation dataset; the shared ids written to `out` (Parquet)."""
    if not datasets or not against:
        raise HanddataError(None, None, "overlap needs at least one dataset and one --against dataset")
    run = RunOptions.of(run, run_options)
    if out is not None:
        out = check_output(out)  # before the work: a link, a folder or a file on the way is refused
    prints = {str(d): fingerprints(d, run) for d in dict.fromkeys(map(str, [*datasets, *against]))}
    pairs, tables = [], []
    for train in map(str, datasets):
        for evaluation in map(str, against):
            result, table = compare(prints[train], prints[evaluation], max_hamming, max_thumb_diff)
            pairs.append(result)
            tables.append(table)
    shared = pa.concat_tables(tables)
    if out is not None:
        write_atomic(out, lambda f: pq.write_table(shared, f), parents=True)
    return OverlapReport(pairs, Path(out) if out is not None else None, shared)
