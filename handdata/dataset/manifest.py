"""manifest.json, in one place: the `Manifest` type reads, builds, checks and writes it (DESIGN.md §4).

A manifest is a JSON object: `format` ("handdata"), `schema_version`, `joint_convention`, `handdata_version`,
`source` (dataset, root, options, images, limit), `shards` (path, rows, bytes, sha256, row_groups), `layers`
(name -> stage, options, inputs, counts, errors, shards), `card`, `counts` (frames, per side valid / with_3d /
with_mask, skipped, observed), `units` (each unit's shards, counts and errors, for resume) and `errors`.
`Manifest` is that dict, with the operations on it: `read` from a folder, a URI or a store; `build` from a run's
unit records; `check` of its structure; `with_layer`; `write` through a store (so a layer is recorded on a URI
OUT as on a folder). It is written last, atomically: a folder with a manifest is a finished dataset.

It is also the typed metadata a Dataset gives (`ds.metadata`, as LeRobot's `LeRobotDatasetMetadata`): named
properties (`source`, `counts`, `total_frames`, `total_bytes`, `splits`, `layers`, `provenance`, `shards`,
`units`, `card`, ...) returning frozen records, read from the same JSON (nothing on disk changes). Readers use
these; only this module reads the JSON by key (the code that builds or edits a manifest works on the dict).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from handdata.dataset.layout import MANIFEST, WORK_DIR, dataset_file, listed_path  # noqa: F401 (the names' home)
from handdata.core.schema import SIDES
from handdata.io.errors import HanddataError
from handdata.io.fields import AnyOf, Choice, Int, ListOf, MapOf, Optional, Record, Spec, Str, check
from handdata.io.provenance import EMBEDDED, HEADERS

FORMAT = "handdata"
LAYER_NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")  # a layer's name is its folder's, labels/<name>: never a path


class _Any(Spec):
    def __call__(self, value, path=""):
        return value


COUNT = Int(0, 1 << 48)  # rows, bytes: far beyond any dataset, within what numpy and Arrow index
SHA256 = Str(r"[0-9a-f]{64}")
SIDE_COUNTS = Record(valid=COUNT, with_3d=COUNT, with_mask=COUNT)
SHARD = Record(path=Str(), rows=COUNT, bytes=COUNT, sha256=SHA256, row_groups=Optional(ListOf(COUNT)))
INPUT = Record(size=COUNT, mtime_ns=Int(), sha256=Optional(SHA256))  # a source file read (handdata.io.provenance)
IMAGES = AnyOf((  # a unit's images, summarised: their content embedded in its rows, or a digest of it
    Record(count=COUNT, stat_digest=SHA256, content=Choice((EMBEDDED, HEADERS)), content_digest=Optional(SHA256)),
    Record(count=COUNT, stat_digest=SHA256, content_digest=SHA256)),
    f"an object with count, stat_digest and content_digest, or content {EMBEDDED!r} or {HEADERS!r}")
INPUTS = Record(files=Optional(MapOf(Str(), INPUT)), images=Optional(IMAGES))
FIELDS = Record(
    format=Str(), schema_version=Int(0, 1 << 20), source=Record(root=Str(), dataset=Str()),
    shards=ListOf(SHARD),
    counts=Record(frames=COUNT, right=SIDE_COUNTS, left=SIDE_COUNTS), errors=ListOf(_Any()),
    layers=Optional(MapOf(Str(), Record(shards=ListOf(SHARD), schema=Optional(Str(r"[a-z][a-z0-9_]{0,39}")),
                                        schema_version=Optional(Int(0, 1 << 20))))),
    units=Optional(ListOf(Record(id=Str(), shards=ListOf(SHARD), inputs=Optional(INPUTS)))),
    provenance=Optional(Record(discovery=Optional(INPUTS))),
)
EMPTY = {"layers": {}, "units": []}  # what a manifest without them (or with null) has: none


def empty_counts() -> dict:
    return {"frames": 0, **{s: {"valid": 0, "with_3d": 0, "with_mask": 0} for s in SIDES}}


def count_batch(batch, counts: dict) -> None:
    """Add a batch's frames and per-side hands (valid; valid with 3D joints; valid with a mask) to `counts`."""
    import pyarrow.compute as pc

    from handdata.core.schema import given

    counts["frames"] += batch.num_rows
    for side in SIDES:
        valid = batch.column(f"{side}_valid").fill_null(False)
        has_3d = valid.to_numpy(zero_copy_only=False) & given(batch.column(f"{side}_joints_3d"))
        counts[side]["valid"] += pc.sum(valid).as_py() or 0
        counts[side]["with_3d"] += int(has_3d.sum())
        has_mask = pc.and_(valid, pc.is_valid(batch.column(f"{side}_mask")))
        counts[side]["with_mask"] += pc.sum(has_mask).as_py() or 0


def add_counts(total: dict, part: dict) -> None:
    for key, value in part.items():
        if isinstance(value, dict):
            add_counts(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value


@dataclass(frozen=True)
class ShardInfo:
    """A manifest `shards` entry; `path` is relative to the dataset folder."""

    path: str
    rows: int
    bytes: int
    sha256: str
    unit: str
    row_groups: list[int] = field(default_factory=list)  # rows of each row group, in order: the random-access index


@dataclass(frozen=True)
class SourceInfo:
    """What a dataset was converted from: the source dataset's name, ROOT, its converter options (split,
    protocol, ...), the image mode (embed | reference) and the --limit."""

    dataset: str
    root: str
    options: dict = field(default_factory=dict)
    images: str = "embed"
    limit: int | None = None

    @property
    def split(self) -> str | None:
        return self.options.get("split")

    @property
    def protocol(self) -> str | None:
        return self.options.get("protocol")


@dataclass(frozen=True)
class SideCounts:
    valid: int
    with_3d: int
    with_mask: int


@dataclass(frozen=True)
class Counts:
    """The conversion's counts: frames, per side the valid hands (with 3D, with a mask), what was skipped by
    reason and what was observed."""

    frames: int
    right: SideCounts
    left: SideCounts
    skipped: dict = field(default_factory=dict)
    observed: dict = field(default_factory=dict)

    def side(self, side: str) -> SideCounts:
        return {"right": self.right, "left": self.left}[side]


@dataclass(frozen=True)
class LayerInfo:
    """A label layer: its stage, schema and version, the options and input files (with checksums) it was made
    from, its counts, the items it skipped and its files (one per frame shard, in order, under labels/<name>/)."""

    name: str
    stage: str | None
    schema: str
    schema_version: int | None
    options: dict
    inputs: list
    counts: dict
    errors: list
    shards: list[ShardInfo] = field(default_factory=list)


@dataclass(frozen=True)
class Provenance:
    """The source files discovery read (path under ROOT -> size, mtime, sha256) and the source's version where it
    states one; each unit's own inputs are in `Manifest.units`. `recorded` is False for a manifest written before
    handdata recorded provenance."""

    files: dict
    version: Any = None
    recorded: bool = True


@dataclass(frozen=True)
class UnitInfo:
    """A unit of the conversion (a sequence and camera, a video): its id, its shard files, its counts and errors,
    and the source files it read (`inputs`: files, path under ROOT -> size, mtime_ns, sha256; images, the count, the
    stat digest and the content of the images it read, `content` "embedded" where their bytes are its rows' own,
    else a `content_digest`: handdata.io.provenance)."""

    id: str
    shards: list[ShardInfo]
    counts: dict
    errors: list
    input_files: dict
    input_images: dict | None


def _mapping(value) -> dict:
    return dict(value) if isinstance(value, dict) else {}


def _shard_infos(entries) -> list[ShardInfo]:
    return [ShardInfo(s["path"], s["rows"], s["bytes"], s["sha256"], s.get("unit", ""), list(s.get("row_groups") or []))
            for s in entries or []]


class Manifest(dict):
    """A dataset's manifest.json (module docstring): the dict as written, and its typed properties."""

    # ------------------------------------------------------------------------------ typed properties
    @property
    def source(self) -> SourceInfo:
        source = _mapping(self.get("source"))
        return SourceInfo(source.get("dataset", ""), source.get("root", ""), _mapping(source.get("options")),
                          source.get("images", "embed"), source.get("limit"))

    @property
    def counts(self) -> Counts:
        counts = _mapping(self.get("counts"))

        def side(name: str) -> SideCounts:
            found = _mapping(counts.get(name))
            return SideCounts(found.get("valid", 0), found.get("with_3d", 0), found.get("with_mask", 0))

        return Counts(counts.get("frames", 0), side("right"), side("left"), _mapping(counts.get("skipped")),
                      _mapping(counts.get("observed")))

    @property
    def total_frames(self) -> int:
        """Rows over the shards (LeRobot's name)."""
        return sum(s["rows"] for s in self.get("shards") or [])

    @property
    def total_units(self) -> int:
        """The conversion's units (sequences and cameras, videos: each source's unit of work)."""
        return len(self.get("units") or [])

    @property
    def splits(self) -> dict[str, int]:
        """Frames per split: the source's split (its converter's `split` option) and all the rows."""
        split = self.source.split
        return {split: self.total_frames} if split else {}

    @property
    def layer_names(self) -> list[str]:
        return list(_mapping(self.get("layers")))

    @property
    def layers(self) -> dict[str, LayerInfo]:
        out = {}
        for name, entry in _mapping(self.get("layers")).items():
            entry = _mapping(entry)
            out[name] = LayerInfo(name, entry.get("stage"), entry.get("schema", "labels"),
                                  entry.get("schema_version"), _mapping(entry.get("options")),
                                  list(entry.get("inputs") or []), _mapping(entry.get("counts")),
                                  list(entry.get("errors") or []), _shard_infos(entry.get("shards")))
        return out

    @property
    def provenance(self) -> Provenance:
        found = _mapping(self.get("provenance"))
        return Provenance(_mapping(_mapping(found.get("discovery")).get("files")), found.get("version"),
                          "provenance" in self)

    @property
    def shards(self) -> list[ShardInfo]:
        """The frame shard files, in row order (ShardInfo: path, rows, bytes, sha256, unit, row_groups)."""
        return _shard_infos(self.get("shards"))

    @property
    def total_bytes(self) -> int:
        """Bytes of the frame shard files (label layers not included)."""
        return sum(s["bytes"] for s in self.get("shards") or [])

    @property
    def card(self) -> str | None:
        """The dataset card's path in the folder (README.md), None when the manifest names none."""
        return self.get("card")

    @property
    def schema_version(self) -> int | None:
        return self.get("schema_version")

    @property
    def handdata_version(self) -> str | None:
        return self.get("handdata_version")

    @property
    def joint_convention(self) -> str:
        return self.get("joint_convention", "mano21")

    @property
    def errors(self) -> list:
        return list(self.get("errors") or [])

    @property
    def units(self) -> list[UnitInfo]:
        out = []
        for unit in self.get("units") or []:
            inputs = _mapping(unit.get("inputs"))
            out.append(UnitInfo(unit["id"], _shard_infos(unit.get("shards")), _mapping(unit.get("counts")),
                                list(unit.get("errors") or []), _mapping(inputs.get("files")), inputs.get("images")))
        return out

    def unit_records(self) -> dict[str, dict]:
        """The units' records as written, by id: what a resumed conversion takes back into `build`."""
        return {u["id"]: u for u in self.get("units") or [] if isinstance(u, dict) and "id" in u}

    def summary(self) -> dict:
        """What `handdata info` shows: the source, schema and handdata versions, rows, shards and bytes of the frame
        shards, the counts and the layers as written, and the number of errors recorded."""
        return {
            "source": self["source"],
            "schema_version": self["schema_version"],
            "handdata_version": self.get("handdata_version"),
            "rows": self.total_frames,
            "shards": len(self["shards"]),
            "bytes": self.total_bytes,
            "counts": self["counts"],
            "layers": self.get("layers") or {},
            "errors": len(self["errors"]),
        }

    def __repr__(self) -> str:
        source = self.source
        return (f"Manifest(dataset={source.dataset!r}, split={source.split!r}, total_frames={self.total_frames}, "
                f"shards={len(self.get('shards') or [])}, layers={self.layer_names})")

    # ------------------------------------------------------------------------------------ operations

    @classmethod
    def read(cls, location) -> "Manifest":
        """From a dataset folder, a pyarrow.fs URI, or a store; HanddataError when it is missing or not a handdata
        manifest."""
        from handdata.dataset.store import open_store

        store = location if hasattr(location, "read_bytes") and hasattr(location, "display") else open_store(location)
        where = f"{store.display}/{MANIFEST}"
        data = store.read_bytes(MANIFEST)
        if data is None:
            hint = " (the conversion has not finished: re-run it to resume)" if store.kind(WORK_DIR) == "dir" else ""
            raise HanddataError(where, None, f"no manifest: not a handdata dataset{hint}")
        manifest = cls.parse(data, where)
        manifest.check(where)  # every reader gets the keys it reads, of the types it expects
        for key, empty in EMPTY.items():
            if manifest.get(key) is None:
                manifest[key] = type(empty)()
        return manifest

    @classmethod
    def parse(cls, data: bytes, where: str | Path) -> "Manifest":
        from handdata.io.jsonfiles import parse

        value = parse(data, where)
        if not isinstance(value, dict) or value.get("format") != FORMAT:
            found = value.get("format") if isinstance(value, dict) else type(value).__name__
            raise HanddataError(where, None, f"format is {found!r}, expected {FORMAT!r}")
        manifest = cls(value)
        for rel in manifest.listed_files():  # every file it names stays inside the dataset folder, for every reader
            listed_path(rel, where)
        layers = manifest.get("layers")
        for name in layers if isinstance(layers, dict) else ():  # a name that is a path would leave labels/
            if not isinstance(name, str) or not LAYER_NAME.fullmatch(name):
                raise HanddataError(where, f"layer {str(name)[:60]!r}", "a layer name is lowercase letters, digits "
                                    "and _ (it names the folder labels/<name>)")
        return manifest

    def listed_files(self) -> list:
        """The paths of every file the manifest names (shards, layer files, the card), as written in it."""
        shards = self.get("shards") if isinstance(self.get("shards"), list) else []
        paths = [s.get("path") for s in shards if isinstance(s, dict)]
        layers = self.get("layers") if isinstance(self.get("layers"), dict) else {}
        for layer in layers.values():
            listed = layer.get("shards") if isinstance(layer, dict) else None
            paths += [s.get("path") for s in listed if isinstance(s, dict)] if isinstance(listed, list) else []
        if self.get("card") is not None:
            paths.append(self["card"])
        return paths

    @classmethod
    def build(cls, source: dict, records: Iterable[dict], errors: list[dict], skipped: Counter,
              observed: Counter, provenance: dict | None = None) -> "Manifest":
        """A conversion's manifest from its units' records (in unit order), its errors, what discovery skipped
        and observed, and the provenance of discovery's own reads (the source files every unit depends on) and
        the source's version where it states one."""
        from handdata import __version__
        from handdata.core.schema import frame_schema

        records = list(records)
        counts = empty_counts()
        skipped, observed = Counter(skipped), Counter(observed)
        shards: list[dict] = []
        for record in records:
            add_counts(counts, record["counts"])
            skipped.update(record["skipped"])
            observed.update(record.get("observed", {}))
            shards.extend(record["shards"])
        counts["skipped"] = dict(sorted(skipped.items()))
        counts["observed"] = dict(sorted(observed.items()))
        return cls({
            "format": FORMAT,
            "schema_version": frame_schema().version,
            "joint_convention": "mano21",
            "handdata_version": __version__,
            "source": source,
            "shards": sorted(shards, key=lambda s: s["path"]),
            "layers": {},
            "card": "README.md",
            "counts": counts,
            "units": [{"id": r["id"], "shards": r["shards"], "counts": r["counts"], "skipped": r["skipped"],
                       "observed": r.get("observed", {}), "errors": r["errors"], "inputs": r.get("inputs", {})}
                      for r in records],
            "errors": errors,
            "provenance": provenance or {},
        })

    def check(self, where: str | Path) -> None:
        """HanddataError naming the first key that is missing or of the wrong type."""
        check(FIELDS, dict(self), where)

    def with_layer(self, name: str, entry: dict) -> "Manifest":
        """A copy with layer `name` recorded (layers kept sorted by name)."""
        layers = dict(self.get("layers") or {})
        layers[name] = entry
        return Manifest({**self, "layers": dict(sorted(layers.items()))})

    def write(self, store) -> None:
        """manifest.json through `store` (a local folder or a URI), atomically."""
        store.write_json(MANIFEST, dict(self))


def read_manifest(location) -> Manifest:
    """The manifest of a dataset folder, URI or store (Manifest.read)."""
    return Manifest.read(location)
