"""What every protocol scores: the dataset's ground truth and the predictions, aligned row for row, in batches.

The ground truth is read from the dataset's columns in batches of `BATCH_ROWS` rows, only the columns scoring
needs; the predictions (handdata.evaluation.predictions) are read alongside, in the dataset's order, so memory stays
bounded by a batch of each.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Iterator

import numpy as np
import pyarrow as pa

from handdata.core.joints import NUM_JOINTS
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import parse
from handdata.core.schema import SIDES, fixed_list_to_numpy, given
from handdata.evaluation.predictions import PREDICTION_COLUMNS, PredictionPart, Predictions, joints

log = logging.getLogger(__name__)
BATCH_ROWS = 1 << 14  # rows scored at a time: small enough for the arrays to stay in the cache
FIELD_COLUMNS = {  # what a protocol reads of a batch (Protocol.reads) -> the columns that field is made of
    "joints_3d": ("{side}_joints_3d",), "joints_2d": ("{side}_joints_2d",),
    "joints_valid": ("{side}_joints_valid",), "annotated": ("{side}_joints_valid",),
    "joints_2d_valid": ("{side}_joints_2d_valid", "{side}_joints_valid"),
    "occluded": ("{side}_joints_occluded",), "has_occlusion": ("{side}_joints_occluded",),
    "bbox": ("{side}_bbox",), "eval_box": ("{side}_eval_box",),
    "size": ("image_width", "image_height"), "frame": ("frame",), "intrinsics": ("intrinsics",), "meta": ("meta",),
    "groups": ("sequence", "camera"),
}
ALWAYS = ("sample_id", "dataset", "{side}_valid", "{side}_audit_flags")  # ids, and which hands there are
GROUPS = ("sequence", "camera", "dataset", "source")
"""--by: an identity column, or `source`: where the frame comes from (HInt: ego4d, epick, newdays, from its camera
`<source>-...`; other datasets: the dataset)."""


def columns_for(fields) -> list[str]:
    """The dataset columns the batch fields `fields` are made of (all of them for None)."""
    names = [c for f in (FIELD_COLUMNS if fields is None else fields) for c in FIELD_COLUMNS[f]]
    out = []
    for name in list(ALWAYS) + names:
        for column in ([name.format(side=side) for side in SIDES] if "{side}" in name else [name]):
            if column not in out:
                out.append(column)
    return out


@dataclass
class Hands:
    """One side of a batch of rows, as arrays. NaN where the dataset has no value."""

    present: np.ndarray  # (n,) the source gives this hand (`{side}_valid`)
    joints_3d: np.ndarray  # (n, 21, 3) metres, camera frame
    joints_2d: np.ndarray  # (n, 21, 2) stored-image pixels
    joints_valid: np.ndarray  # (n, 21) the joint's validity (3D where the row has 3D), and the hand present
    joints_2d_valid: np.ndarray  # (n, 21) 2D validity: `{side}_joints_2d_valid`, else joints_valid
    occluded: np.ndarray  # (n, 21) HInt's occlusion label is 1 (False where it is 0 or there is none)
    has_occlusion: np.ndarray  # (n,) the row has occlusion labels
    bbox: np.ndarray  # (n, 4)
    eval_box: np.ndarray  # (n, 4)
    annotated: np.ndarray  # (n, 21) the source's own per-joint validity, the hand's presence left out
    excluded: np.ndarray  # (n,) left out by --exclude-flags (then not `present`)


@dataclass
class Batch:
    """Rows `start .. start + n` of the dataset with their predictions."""

    start: int
    sample_id: np.ndarray
    dataset: np.ndarray
    groups: dict[str, np.ndarray]
    frame: np.ndarray
    size: np.ndarray  # (n, 2) width, height
    intrinsics: np.ndarray  # (n, 4), NaN where unknown
    meta: pa.Array  # JSON strings, parsed on demand (meta_of)
    hands: dict[str, Hands]
    pred: dict[tuple[str, str], np.ndarray]  # (side, "3d" | "2d") -> (n, 21, k), NaN rows: no prediction

    def __len__(self) -> int:
        return len(self.sample_id)

    def meta_of(self, i: int) -> dict:
        value = self.meta[i].as_py()
        return parse(value, "the dataset's meta column", f"row {i}") if value else {}


def batches(dataset, predictions: Predictions | PredictionPart, batch_rows: int = BATCH_ROWS,
            exclude_flags=(), fields=None) -> Iterator[Batch]:
    """The dataset's rows in order, `batch_rows` at a time, with their predictions (NaN where none); hands the
    audit flagged for a reason in `exclude_flags` are absent. `fields`: the batch fields to fill (FIELD_COLUMNS;
    None for all): only their columns are read, the others are left as a dataset without them would give them.
    With a PredictionPart (rows a..b), `dataset` holds exactly those rows."""
    part = predictions if isinstance(predictions, PredictionPart) else predictions.part()
    columns = [c for c in columns_for(fields) if c in dataset.column_names]
    cursor = _Cursor(part)
    start = part.a
    for record in dataset.iter_batches(columns):
        table = pa.Table.from_batches([record])
        for lo in range(0, table.num_rows, batch_rows):
            rows = table.slice(lo, batch_rows)
            yield _batch(rows, start, cursor.take(start, rows.num_rows), set(exclude_flags))
            start += rows.num_rows


class _Cursor:
    """The prediction values of consecutive ranges of dataset rows, from a part's pieces (each read once)."""

    def __init__(self, part: PredictionPart):
        self.part, self.pieces, self.buffer = part, part.pieces(), []

    def _next(self) -> bool:
        for rows, id_of, table in self.pieces:
            if len(rows):
                values = {name: joints(table.column(name), PREDICTION_COLUMNS[name][1], self.part.source, name, id_of)
                          for name in self.part.columns}
                self.buffer.append((rows, values))
                return True
        return False

    def take(self, start: int, n: int) -> dict[tuple[str, str], np.ndarray]:
        """{(side, kind): (n, 21, dims)} for dataset rows start..start + n, NaN where there is no prediction."""
        end = start + n
        while (not self.buffer or self.buffer[-1][0][-1] < end - 1) and self._next():  # every row < end read
            pass
        rows, values = self.buffer[0] if self.buffer else (np.zeros(0, np.int64), {})
        if len(rows) >= n and rows[0] == start and rows[n - 1] == end - 1:  # a prediction for every row, in order
            self.buffer[0] = (rows[n:], {name: v[n:] for name, v in values.items()})
            if not len(self.buffer[0][0]):
                self.buffer.pop(0)
            out = {PREDICTION_COLUMNS[name]: values[name][:n] for name in self.part.columns}
            return {**_no_predictions(n, [k for k in PREDICTION_COLUMNS.values() if k not in out]), **out}
        out = _no_predictions(n, PREDICTION_COLUMNS.values())
        kept = []
        for rows, values in self.buffer:
            k = int(np.searchsorted(rows, end))
            if k:
                for name in self.part.columns:
                    out[PREDICTION_COLUMNS[name]][rows[:k] - start] = values[name][:k]
            if k < len(rows):
                kept.append((rows[k:], {name: v[k:] for name, v in values.items()}))
        self.buffer = kept
        return out


def _no_predictions(n: int, keys) -> dict[tuple[str, str], np.ndarray]:
    return {(side, kind): np.full((n, NUM_JOINTS, 3 if kind == "3d" else 2), np.nan) for side, kind in keys}


def _batch(table: pa.Table, start: int, pred: dict, exclude: set[str] = frozenset()) -> Batch:
    n = table.num_rows

    def arr(name, shape):
        if name not in table.column_names:
            return np.full((n, *shape), np.nan)
        return fixed_list_to_numpy(table.column(name)).astype(np.float64, copy=False).reshape(n, *shape)

    def bools(name, fallback):  # a null row (another writer's files) is the fallback's
        if name not in table.column_names:
            return fallback
        column = table.column(name)
        values = fixed_list_to_numpy(column).astype(bool, copy=False).reshape(n, NUM_JOINTS)
        valid = column.is_valid().to_numpy(zero_copy_only=False)
        return np.where(valid[:, None], values, fallback) if not valid.all() else values

    def numbers(name):
        return table.column(name).to_numpy() if name in table.column_names else np.full(n, -1)

    hands = {}
    for side in SIDES:
        present = table.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        excluded = np.zeros(n, bool)
        if exclude and f"{side}_audit_flags" in table.column_names:  # flagged by the audit: left out
            excluded = np.array([bool(set(f or ()) & exclude) for f in table.column(f"{side}_audit_flags").to_pylist()],
                                dtype=bool)
            present &= ~excluded
        annotated = bools(f"{side}_joints_valid", np.zeros((n, NUM_JOINTS), bool))
        valid = annotated & present[:, None]
        occluded_column = f"{side}_joints_occluded"  # int8: 1 occluded, 0 not, -1 no label
        labels = (fixed_list_to_numpy(table.column(occluded_column)).reshape(n, NUM_JOINTS)
                  if occluded_column in table.column_names else np.full((n, NUM_JOINTS), -1, np.int8))
        has_occlusion = given(table.column(occluded_column), labels) if occluded_column in table.column_names \
            else np.zeros(n, bool)
        hands[side] = Hands(present=present, joints_3d=arr(f"{side}_joints_3d", (NUM_JOINTS, 3)),
                            joints_2d=arr(f"{side}_joints_2d", (NUM_JOINTS, 2)), joints_valid=valid,
                            joints_2d_valid=bools(f"{side}_joints_2d_valid", annotated) & present[:, None],
                            occluded=labels == 1,
                            has_occlusion=has_occlusion, bbox=arr(f"{side}_bbox", (4,)),
                            eval_box=arr(f"{side}_eval_box", (4,)), annotated=annotated, excluded=excluded)
    meta = table.column("meta").combine_chunks() if "meta" in table.column_names else pa.nulls(n, pa.string())
    return Batch(start=start, sample_id=table.column("sample_id").to_numpy(zero_copy_only=False),
                 dataset=table.column("dataset").to_numpy(zero_copy_only=False),
                 groups=_Groups(table), frame=numbers("frame"),
                 size=np.stack([numbers("image_width"), numbers("image_height")], 1),
                 intrinsics=arr("intrinsics", (4,)), meta=meta, hands=hands, pred=pred)


class _Groups(Mapping):
    """A batch's identity columns as object arrays, each made when first asked for; `source` (GROUPS)."""

    def __init__(self, table: pa.Table):
        self.table, self.made = table, {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.made:
            if name == "source":
                from handdata.converters.hint import subset

                self.made[name] = np.array([subset(c) if d == "hint" else d for d, c in
                                            zip(self["dataset"], self["camera"])], dtype=object)
            elif name in GROUPS:
                if name not in self.table.column_names:
                    raise KeyError(f"{name} was not read: the protocol's `reads` must name groups")
                self.made[name] = self.table.column(name).to_numpy(zero_copy_only=False)
            else:
                raise KeyError(name)
        return self.made[name]

    def __iter__(self):
        return iter(GROUPS)

    def __len__(self) -> int:
        return len(GROUPS)


UNITS_FACTOR = 10.0  # a prediction's hands this many times larger or smaller than the GT's: the wrong unit
UNITS_HANDS = 50  # hands per prediction column the check wants before it decides


class UnitsCheck:
    """Predictions in another unit than the GT's (mm for m; normalised coordinates for pixels) are refused, column
    by column: the median ratio of predicted to GT hand size (the joints' extent) over the first predicted hands.
    Fed batch by batch (`add`) where scoring reads them, so a units error comes after the first batch, not after
    the whole dataset; `check()` decides on what it has when the rows run out first."""

    def __init__(self, source: str):
        self.source, self.ratios, self.decided = source, {}, False

    def add(self, batch: Batch) -> None:
        if self.decided:
            return
        for (side, kind), values in batch.pred.items():
            gt = batch.hands[side].joints_3d if kind == "3d" else batch.hands[side].joints_2d
            valid = batch.hands[side].joints_valid
            given = ~np.isnan(values[:, 0, 0]) & (valid.sum(1) >= 2)
            found = self.ratios.setdefault((side, kind), [])
            for i in np.flatnonzero(given)[: 4 * UNITS_HANDS]:
                g, p = gt[i][valid[i]], values[i][valid[i]]
                if np.isfinite(g).all() and np.ptp(g, 0).max() > 0:
                    found.append(float(np.ptp(p, 0).max() / np.ptp(g, 0).max()))
        if any(self.ratios.values()) and all(len(r) >= UNITS_HANDS for r in self.ratios.values() if r):
            self.check()

    def check(self) -> None:
        self.decided = True
        for (side, kind), values in self.ratios.items():
            if len(values) >= 3:
                factor = float(np.median(values))
                if factor > UNITS_FACTOR or factor < 1 / UNITS_FACTOR:
                    unit = "metres in the camera frame" if kind == "3d" else "pixels of the stored image"
                    raise HanddataError(self.source, f"{side}_joints_{kind}", f"its hands are {factor:.3g}x the size "
                                        f"of the ground truth's: a units error? ({kind.upper()} joints are {unit})")
