"""`handdata export hamer DATASET... --out DIR`: webdataset tar shards HaMeR's (and WiLoR's) reader takes unchanged.

Layout (HaMeR's: hamer_training_data/dataset_tars/<name>/{000000..NNNNNN}.tar):
    DIR/<name>/000000.tar ...     samples: KEY.jpg (or KEY.png) + KEY.data.pyd (handdata.tools.hamer.hands)
    DIR/<name>/export.json        what was exported from what (resume, re-runs, the entries below)
    DIR/datasets_tar.yaml         one entry per export in DIR (handdata.tools.hamer.configs)
    DIR/mix_<base>.yaml           with --mix: a Hydra data config mixing the exports with HaMeR's or WiLoR's sets
One sample per stored image, holding every valid hand of it that can be written (a hand without any box, or with
a box under 1 px, is counted by its reason instead); a pinhole row's image bytes are the row's, verbatim. A fisheye
row gives one sample per hand, its own pinhole view (handdata.tools.hamer.views). Rows are read one row group at a
time (bounded memory). A shard is placed when whole and recorded in export.json: a killed run resumes after the
last recorded shard; a run whose inputs and options match a finished export changes nothing. <name> is
`{dataset}-{split}` of the dataset's manifest unless given; its YAML key is the name upper-cased (ARCTIC-TRAIN).
"""

from __future__ import annotations

import hashlib
import json
import logging
import mmap
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from handdata import __version__
from handdata.core.schema import SIDES
from handdata.dataset.manifest import MANIFEST, Manifest, read_manifest
from handdata.dataset.open import Dataset
from handdata.dataset.outdir import OutputLock
from handdata.io.atomic import json_bytes, make_folder, output_folder, write_atomic
from handdata.io.errors import HanddataError
from handdata.io.media import probe_buffer
from handdata.io.paths import open_regular
from handdata.loaders.crops import check_size
from handdata.tools.export import safe_name
from handdata.tools.hamer import configs, mano, pyd, views
from handdata.tools.hamer.hands import BOX_SCALE, FILTERS, HAND_COLUMNS, filter_flags, hamer_hands, record, side_arrays
from handdata.tools.hamer.tars import SHARD_NAME, ShardWriter, brace_pattern

log = logging.getLogger(__name__)

FORMAT = "handdata-hamer-export"
FORMAT_VERSION = 1  # bump when the bytes written for the same inputs change
EXPORT_FILE = "export.json"
TAR_CONFIG = "datasets_tar.yaml"
MIN_KEYPOINTS = 4  # HaMeR keeps a hand with more than FILTER_NUM_KP (low1: 4) keypoints of confidence > 0
SHARD_SIZE = 1000  # samples per shard: HaMeR's shards hold about 1,000
EXTENSIONS = {"jpeg": "jpg", "png": "png"}
_NAME = re.compile(r"^[a-z0-9][a-z0-9-]*$")
_CLEAN_PART = re.compile(r"^[A-Za-z0-9-]+(?:_[A-Za-z0-9-]+)*$")
_SHARD_FILE = re.compile(r"^\d{6}\.tar$")
_ROW_COLUMNS = ["sample_id", "image", "image_width", "image_height", "intrinsics", "camera_model", "camera_params"]


def sample_key(sample_id: str) -> str:
    """A webdataset key for a sample id: its export-images name (`safe_name`: '/' -> '__', no dots) when that
    reads back unambiguously (each part of [A-Za-z0-9-] words joined by single '_'), else that name, '__', 16 hex
    digits of its SHA-256 and '_' (a clean key never ends in '_'): distinct ids give distinct keys, row by row."""
    name = safe_name(sample_id)
    if all(_CLEAN_PART.match(part) for part in sample_id.split("/")):
        return name
    return f"{name}__{hashlib.sha256(sample_id.encode()).hexdigest()[:16]}_"


@dataclass
class DatasetExport:
    """What one dataset's export holds (export.json's counts), and whether this run wrote it."""

    dataset: str
    name: str
    key: str
    folder: Path
    images: int = 0  # rows read
    samples: int = 0
    hands: dict = field(default_factory=lambda: {s: 0 for s in SIDES})
    valid_hands: int = 0
    dropped: dict = field(default_factory=dict)  # export-time reason -> hands
    filters: dict = field(default_factory=lambda: {k: 0 for k in FILTERS})  # HaMeR's read-time filters
    images_without_hands: int = 0
    shards: list = field(default_factory=list)  # {path, bytes, samples, hands, next_row}
    status: str = "exported"  # or "resumed", "unchanged"

    @property
    def hands_total(self) -> int:
        return sum(self.hands.values())

    @property
    def bytes(self) -> int:
        return sum(s["bytes"] for s in self.shards)

    def entry(self) -> dict:
        return {"key": self.key, "urls": brace_pattern(str(self.folder.resolve()), len(self.shards)),
                "epoch_size": self.hands_total}


@dataclass
class HamerExport:
    out: Path
    exports: list[DatasetExport]
    tar_config: Path
    mix: Path | None = None
    weights: dict | None = None


def _default_name(manifest: Manifest) -> str:
    source = manifest.source
    name = f"{source.dataset}-{source.split}" if source.split else source.dataset
    return re.sub(r"[^a-z0-9-]+", "-", name.lower()).strip("-") or "dataset"


def _fingerprint(manifest_bytes: bytes, options: dict) -> str:
    digest = hashlib.sha256(json.dumps({"format": FORMAT_VERSION, "options": options}, sort_keys=True).encode())
    digest.update(manifest_bytes)
    return digest.hexdigest()


def export_hamer(datasets: Sequence[str | Path], out: str | Path, *, names: Sequence[str] | None = None,
                 shard_size: int = SHARD_SIZE, mano_dir: str | Path | None = None, box_scale: float = BOX_SCALE,
                 mix: str | None = None, weight: float | None = None, view_size: int = views.VIEW_SIZE,
                 limit: int | None = None) -> HamerExport:
    """Export handdata datasets as HaMeR tar shards into `out` (see the module); returns what each export holds.

    Args:
        datasets: handdata dataset folders.
        out: the export folder (new, empty, or one this command wrote).
        names: one folder name per dataset ([a-z0-9-]); default `{dataset}-{split}`.
        shard_size: samples (images) per tar shard.
        mano_dir: the folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl: writes hand_pose and betas (without it
            has_hand_pose and has_betas are 0 and HaMeR trains on the keypoints).
        box_scale: HaMeR's `scale` is this times the hand box (2.0: HaMeR's demo and HInt evaluation crop).
        mix: "hamer", "wilor" or "exports": also write DIR/mix_<mix>.yaml (the exports at `weight` each).
        view_size: the pixel size of fisheye rows' pinhole views.
        limit: export only each dataset's first `limit` rows (a quick look).
    """
    datasets = [Path(d) for d in datasets]
    out = Path(out)
    if not datasets:
        raise HanddataError(None, None, "give at least one dataset to export")
    if shard_size < 1:
        raise HanddataError(None, None, f"--shard-size must be at least 1, got {shard_size}")
    if limit is not None and limit < 1:
        raise HanddataError(None, None, f"--limit must be at least 1, got {limit}")
    if not box_scale > 0:
        raise HanddataError(None, None, f"--box-scale must be positive, got {box_scale}")
    if mix is not None and mix not in configs.BASES:
        raise HanddataError(None, None, f"--mix {mix!r}: expected one of {', '.join(configs.BASES)}")
    if names is not None and len(names) != len(datasets):
        raise HanddataError(None, None, f"{len(names)} --name for {len(datasets)} datasets: give one per dataset")
    manifests = [read_manifest(d) for d in datasets]
    chosen = list(names) if names is not None else [_default_name(m) for m in manifests]
    for name in chosen:
        if not _NAME.match(name):
            raise HanddataError(None, None, f"--name {name!r}: use lower-case letters, digits and '-'")
    if len(set(chosen)) != len(chosen):
        twice = sorted({n for n in chosen if chosen.count(n) > 1})[0]
        raise HanddataError(None, None, f"two datasets would both be exported as {twice!r}: give --name for each")
    means = mano.hands_means(mano_dir) if mano_dir is not None else None
    options = {"shard_size": shard_size, "box_scale": float(box_scale), "view_size": int(view_size),
               "view_scale": views.VIEW_SCALE, "limit": limit,
               "mano": None if means is None else hashlib.sha256(b"".join(means[s].tobytes() for s in SIDES)).hexdigest()}
    _prepare(out)
    with OutputLock(out):
        exports = [_export_one(d, n, out, options, means) for d, n in zip(datasets, chosen)]
        entries = [e.entry() for e in _exports_in(out)]
        tar_config = _write_if_changed(out / TAR_CONFIG, configs.datasets_tar(entries))
        result = HamerExport(out, exports, tar_config)
        if mix is not None:
            text, result.weights = configs.mix(mix, [e.key for e in exports], weight)
            result.mix = _write_if_changed(out / f"mix_{mix}.yaml", text)
    return result


def _prepare(out: Path) -> None:
    """The export folder: new or empty, or one holding only what this command writes there (io.atomic's rule)."""
    output_folder(out, _written_here, "an export of handdata export hamer")
    make_folder(out)


def _written_here(out: Path) -> set[str]:
    """The names in `out` this command writes: the configs, its work folder and each dataset's export folder."""
    names = {TAR_CONFIG, "_work"} | {p.name for p in out.glob("mix_*.yaml")}
    return names | {p.name for p in out.iterdir() if p.is_dir() and not p.is_symlink() and _is_export_folder(p)}


def _is_export_folder(folder: Path) -> bool:
    listing = folder / EXPORT_FILE
    if not listing.is_file() or listing.is_symlink():
        return not any(folder.iterdir())  # an empty folder: a run killed before its first shard
    return _read_export(listing) is not None


def _read_export(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_bytes())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    ok = isinstance(value, dict) and value.get("format") == FORMAT and isinstance(value.get("shards"), list)
    return value if ok else None


def _exports_in(out: Path) -> list[DatasetExport]:
    """Every finished export in `out`, by name."""
    found = []
    for folder in sorted(p for p in out.iterdir() if p.is_dir() and not p.is_symlink()):
        record = _read_export(folder / EXPORT_FILE)
        if record is not None and record.get("complete"):
            found.append(_from_record(record, folder))
    return found


def _from_record(record: dict, folder: Path) -> DatasetExport:
    export = DatasetExport(record["dataset"], folder.name, record["key"], folder)
    for name in ("images", "samples", "hands", "valid_hands", "dropped", "filters", "images_without_hands", "shards"):
        setattr(export, name, record[name])
    return export


def _write_if_changed(path: Path, text: str) -> Path:
    data = text.encode()
    if not (path.is_file() and not path.is_symlink() and path.read_bytes() == data):
        write_atomic(path, data)
    return path


def _shards_whole(folder: Path, shards: list[dict]) -> bool:
    for shard in shards:
        path = folder / shard["path"]
        if path.is_symlink() or not path.is_file() or path.stat().st_size != shard["bytes"]:
            return False
    return True


def _export_one(dataset: Path, name: str, out: Path, options: dict, means) -> DatasetExport:
    manifest_bytes = (dataset / MANIFEST).read_bytes()
    fingerprint = _fingerprint(manifest_bytes, options)
    folder = out / name
    folder.mkdir(exist_ok=True)
    manifest = read_manifest(dataset)
    export = DatasetExport(str(dataset.resolve()), name, name.upper(), folder)
    previous = _read_export(folder / EXPORT_FILE)
    start = 0
    if previous is not None and previous.get("fingerprint") == fingerprint and _shards_whole(folder, previous["shards"]):
        export = _from_record(previous, folder)
        export.dataset = str(dataset.resolve())
        if previous.get("complete"):
            export.status = "unchanged"
            return export
        export.status = "resumed"
        start = previous["shards"][-1]["next_row"] if previous["shards"] else 0
    elif previous is not None:  # another export (other inputs or options): its shards go
        for shard in previous["shards"]:
            (folder / shard["path"]).unlink(missing_ok=True)
    for stale in folder.glob(".*.partial"):
        stale.unlink()

    def save(complete: bool) -> None:
        state = {"format": FORMAT, "handdata_version": __version__, "fingerprint": fingerprint,
                 "dataset": export.dataset, "source": asdict(manifest.source), "options": options, "key": export.key,
                 "complete": complete, "images": export.images, "samples": export.samples, "hands": export.hands,
                 "valid_hands": export.valid_hands, "dropped": export.dropped, "filters": export.filters,
                 "images_without_hands": export.images_without_hands, "shards": export.shards}
        write_atomic(folder / EXPORT_FILE, json_bytes(state))

    def placed(shard: dict) -> None:  # counts then hold exactly the rows before shard["next_row"]
        export.shards.append(shard)
        save(False)

    ds = Dataset(dataset, decode=False)
    columns = [c for c in _ROW_COLUMNS if c in ds.column_names] + [
        f"{s}_{c}" for s in SIDES for c in HAND_COLUMNS if f"{s}_{c}" in ds.column_names]
    rows = ds
    total = len(rows) if options["limit"] is None else min(len(rows), options["limit"])
    if start == 0:
        _check_trainable(ds.slice(0, total), dataset)
    writer = _Writer(folder, len(export.shards), options["shard_size"], placed)
    row = start
    images = _Images(ds)
    try:
        labels = [c for c in columns if c != "image"] + ["image.path"]
        for batch, path, places in (rows.slice(start, total).iter_image_places(labels) if start < total else ()):
            images.use(path, places, row)
            _write_batch(batch, row, images, export, writer, options, means)
            row += batch.num_rows
        writer.close(row)
    except BaseException:
        writer.discard()
        raise
    finally:
        images.close()
    listed = {s["path"] for s in export.shards}
    for stray in folder.iterdir():  # shards of an earlier, longer export that a killed run left unlisted
        if _SHARD_FILE.match(stray.name) and stray.name not in listed:
            stray.unlink()
    if export.valid_hands != export.hands_total + sum(export.dropped.values()):
        raise AssertionError(f"{name}: {export.valid_hands} valid hands, {export.hands_total} written and "
                             f"{sum(export.dropped.values())} dropped")
    save(True)
    return export


def _check_trainable(ds: Dataset, path: Path) -> None:
    """HanddataError unless some valid hand has more than MIN_KEYPOINTS labelled 2D joints: HaMeR's filter_numkp
    drops every other hand, and its resampled reader then waits forever for a sample of this dataset."""
    columns = [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_2d", "joints_valid", "joints_2d_valid")
               if f"{s}_{c}" in ds.column_names]
    hands = 0
    for batch in ds.iter_batches(columns):
        for side in SIDES:
            arrays = side_arrays(batch, side)
            if (arrays.valid_2d.sum(1) > MIN_KEYPOINTS).any():
                return
            hands += int(arrays.present.sum())
    raise HanddataError(path, None, f"none of its {hands} hands has more than {MIN_KEYPOINTS} labelled 2D joints: "
                        "HaMeR's reader (filter_numkp) would drop them all, and a training mix holding the dataset "
                        "would wait forever for a sample; leave it out")


class _Writer:
    """The current shard of an export: opened on its first sample, placed (and `placed(record)` told) every
    `shard_size` samples and at the end."""

    def __init__(self, folder: Path, index: int, shard_size: int, placed):
        self.folder, self.index, self.shard_size, self.placed = folder, index, shard_size, placed
        self.shard: ShardWriter | None = None
        self.hands = 0

    def add(self, key: str, extension: str, image, hands: list[dict], next_row: int) -> None:
        if self.shard is None:
            self.shard = ShardWriter(self.folder / SHARD_NAME.format(self.index))
            self.hands = 0
        self.shard.add(f"{key}.{extension}", image)
        self.shard.add(f"{key}.data.pyd", pyd.dumps(hands))
        self.shard.samples += 1
        self.hands += len(hands)
        if self.shard.samples >= self.shard_size:
            self.close(next_row)

    def close(self, next_row: int) -> None:
        if self.shard is None:
            return
        shard = self.shard
        size = shard.close()
        self.shard = None
        self.index += 1
        self.placed({"path": shard.path.name, "bytes": size, "samples": shard.samples,
                     "hands": self.hands, "next_row": next_row})

    def discard(self) -> None:
        if self.shard is not None:
            self.shard.discard()
            self.shard = None


def _count(export: DatasetExport, reason: str = "", flags: list | None = None) -> None:
    """One valid hand: dropped for `reason`, or written with HaMeR's read-time filter `flags` (FILTERS order)."""
    export.valid_hands += 1
    if reason:
        export.dropped[reason] = export.dropped.get(reason, 0) + 1
        return
    for name, hit in zip(FILTERS, flags):
        if hit:
            export.filters[name] += 1


def _write_batch(batch, first_row: int, images: "_Images", export: DatasetExport, writer: _Writer, options: dict,
                 means) -> None:
    """Write the samples of one record batch (dataset rows first_row ...), counting row by row (a shard placed
    mid-batch is recorded with the counts of the rows before it)."""
    n = batch.num_rows
    ids = batch.column("sample_id").to_pylist()
    widths, heights = batch.column("image_width").to_pylist(), batch.column("image_height").to_pylist()
    models = batch.column("camera_model").to_pylist() if "camera_model" in batch.schema.names else ["pinhole"] * n
    sides = {side: side_arrays(batch, side) for side in SIDES}
    converted = {}
    for side, arrays in sides.items():
        h = hamer_hands(arrays, None if means is None else means[side], options["box_scale"])
        converted[side] = (h, filter_flags(h).tolist())  # Python bools: counted row by row
    for i in range(n):
        where = ids[i]
        export.images += 1
        if (models[i] or "pinhole") != "pinhole":
            _write_views(i, batch, sides, images, export, writer, options, means, first_row + i + 1)
            continue
        hands = []
        for side in SIDES:
            if not sides[side].present[i]:
                continue
            h, flags = converted[side]
            _count(export, h.dropped[i], flags[i])
            if not h.dropped[i]:
                hands.append(record(h, i, side == "right", {"sample_id": where, "side": side}))
                export.hands[side] += 1
        if not hands:
            export.images_without_hands += 1
            continue
        image = images.get(i)
        info = probe_buffer(image, where)
        check_size(info, (widths[i], heights[i]), where)
        export.samples += 1
        writer.add(sample_key(where), EXTENSIONS[info.format], image, hands, first_row + i + 1)


class _Images:
    """The image bytes of the current batch's rows: where the shard stores them verbatim (DESIGN §4), slices of a
    read-only memory map of a window of consecutive images (up to WINDOW_BYTES, at least one image; unmapped when
    the last slice of it is dropped: the tar writer holds slices only until it has written them; the next window
    read ahead); else (a --images reference dataset, a file written without plain pages) the bytes themselves,
    read through the dataset."""

    WINDOW_BYTES = 16 << 20

    def __init__(self, ds: Dataset):
        self.ds, self.images = ds, ds.select_columns(["image"])
        self.path: Path | None = None
        self.file, self.fd, self.size = None, -1, 0
        self._clear()

    def _clear(self) -> None:
        self.window, self.window_start, self.window_end = memoryview(b""), 0, 0

    def use(self, path: Path, places: np.ndarray | None, first_row: int) -> None:
        if path != self.path:
            self.close()
            try:
                self.file = open_regular(path)  # the one open rule (no link out, no FIFO)
            except OSError as exc:
                raise HanddataError(path, None, f"cannot be read ({exc.strerror})") from None
            self.path, self.fd = path, self.file.fileno()
            self.size = os.fstat(self.fd).st_size
        self.places, self.first_row = places, first_row
        self.place_list = None if places is None else places.tolist()  # (offset, length) per row, as ints
        self._clear()

    def get(self, i: int) -> memoryview:
        """Row i's image bytes (a slice of the window holding them, or the bytes read through the dataset)."""
        if self.places is None:
            return memoryview(self.ds.image_bytes(self.images.raw_row(self.first_row + i, decode=False)["image"]))
        offset, length = self.place_list[i]
        if length == 0:
            return memoryview(b"")  # probe says what it is (no empty map)
        if not (self.window_start <= offset and offset + length <= self.window_end):
            ends = self.places[i:, 0] + self.places[i:, 1]
            last = max(int(np.searchsorted(ends, offset + self.WINDOW_BYTES, side="right")), 1) - 1
            end = max(int(ends[last]), offset + length)
            if end > self.size:
                raise HanddataError(self.path, None, "ends before the images its pages place in it")
            start = offset - offset % mmap.ALLOCATIONGRANULARITY
            try:
                mapped = mmap.mmap(self.fd, end - start, offset=start, access=mmap.ACCESS_READ)
            except (OSError, ValueError) as exc:
                raise HanddataError(self.path, None, f"cannot be read ({exc})") from None
            self.window, self.window_start, self.window_end = memoryview(mapped), start, end
            if hasattr(os, "posix_fadvise"):  # this window and the next read from disk while this one is written
                os.posix_fadvise(self.fd, start, end - start + self.WINDOW_BYTES, os.POSIX_FADV_WILLNEED)
        return self.window[offset - self.window_start:offset - self.window_start + length]

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        self.file, self.fd, self.path = None, -1, None
        self._clear()


def _write_views(i: int, batch, sides: dict, images: _Images, export: DatasetExport, writer: _Writer,
                 options: dict, means, next_row: int) -> None:
    """A fisheye row: one sample per valid hand, its own pinhole view (the row's counts before its samples)."""
    row = {name: batch.column(name)[i].as_py() for name in ("sample_id", "image_width", "image_height",
                                                            "camera_model", "camera_params")}
    data = None
    samples = []
    for side in SIDES:
        arrays = sides[side]
        if not arrays.present[i]:
            continue
        if data is None:
            data = bytes(images.get(i))
        view = views.hand_view(arrays, i, row, data, row["sample_id"], options["view_size"])
        if view is None:
            _count(export, views.NO_VIEW)
            continue
        h = hamer_hands(view.hands, None if means is None else means[side], options["box_scale"])
        _count(export, h.dropped[0], filter_flags(h)[0].tolist())
        if not h.dropped[0]:
            hand = record(h, 0, side == "right", {"sample_id": row["sample_id"], "side": side, **view.extra_info})
            samples.append((f"{sample_key(row['sample_id'])}__{side}", view.jpeg, hand))
            export.hands[side] += 1
    if not samples:
        export.images_without_hands += 1
    for key, jpeg, hand in samples:
        export.samples += 1
        writer.add(key, "jpg", jpeg, [hand], next_row)
