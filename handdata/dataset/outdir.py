"""The output folder of a run: what it holds, the lock, resume records, and what may be deleted.

A folder is one of: new (absent or empty); a finished handdata dataset (a readable manifest.json); an
unfinished run (OUT/_work/run.json written by handdata). Anything else is not ours and is refused before
anything in it changes: nothing is created (not even the lock), nothing deleted. `--overwrite` deletes only
what handdata wrote there: the files the old manifest lists (shards, label layers, the card), or, for an
unfinished run, its shard files and scratch space; a file handdata did not write is never touched.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import parse
from handdata.dataset.layout import CARD, LABELS_DIR, MANIFEST, SHARDS_DIR, WORK_DIR, listed_path
from handdata.dataset.manifest import Manifest
from handdata.dataset.store import OutputLock  # noqa: F401 (OUT's lock, taken through store.lock())

RUN_FILE = "run.json"
RUN_FORMAT = "handdata-run"
WORK_ENTRIES = {"lock", RUN_FILE, f".{RUN_FILE}.tmp", "scratch", "tmp", "units"}


@dataclass
class OutState:
    kind: str  # "new", "dataset" or "unfinished"
    manifest: Manifest | None = None  # a finished dataset's, checked
    run: dict | None = None


def inspect_out(store) -> OutState:
    """What OUT (a handdata.dataset.store Store) holds, read without changing anything; HanddataError when not ours."""
    out = store.display
    kind = store.kind()
    if kind == "file":
        raise HanddataError(out, None, "is a file, not a folder: give a folder for the dataset")
    if kind == "missing":
        return OutState("new")
    children = set(store.listdir())
    if not children:
        return OutState("new")
    refuse_links(store)
    if MANIFEST in children:
        manifest = Manifest.parse(store.read_bytes(MANIFEST), f"{out}/{MANIFEST}")
        manifest.check(f"{out}/{MANIFEST}")  # what --overwrite deletes is read from it: of the types it expects
        stray = _stray_shards(store, manifest)
        if stray:
            raise HanddataError(f"{out}/{SHARDS_DIR}", None, f"holds files the manifest does not list "
                                f"({', '.join(stray[:3])}{' ...' if len(stray) > 3 else ''}); remove them (readers "
                                "of shards/*.parquet would take them for rows)")
        return OutState("dataset", manifest=manifest)
    data = store.read_bytes(f"{WORK_DIR}/{RUN_FILE}")
    if data is not None:
        try:
            run = parse(data, f"{out}/{WORK_DIR}/{RUN_FILE}")
        except HanddataError:
            run = None
        if isinstance(run, dict) and run.get("format") == RUN_FORMAT and isinstance(run.get("source"), dict):
            return OutState("unfinished", run=run)
    if children == {WORK_DIR} and set(store.listdir(WORK_DIR)) <= WORK_ENTRIES:
        return OutState("new")  # a run whose discovery failed: only its own scratch space is there
    shown = ", ".join(sorted(children)[:3]) + (" ..." if len(children) > 3 else "")
    raise HanddataError(out, None, f"not empty and not a handdata dataset (holds {shown}); use an empty or new "
                        "folder (nothing here was changed)")


def refuse_links(store, also: tuple[str, ...] = ()) -> None:
    """HanddataError when a name handdata writes or deletes in OUT (shards/, labels/, _work/, manifest.json, the
    card, and `also`) is a symbolic link: what it wrote there would land in the link's target."""
    linked = [name for name in (SHARDS_DIR, LABELS_DIR, WORK_DIR, MANIFEST, CARD, *also) if store.is_link(name)]
    if linked:
        raise HanddataError(f"{store.display}/{linked[0]}", None, "is a symbolic link: handdata writes and deletes "
                            "only in folders it made; give OUT as the real folder")


def _stray_shards(store, manifest: Manifest) -> list[str]:
    listed = {Path(s.path).name for s in manifest.shards}
    return [name for name in store.listdir(SHARDS_DIR) if name not in listed]


def clear(store, state: OutState) -> None:
    """--overwrite: delete what handdata wrote in OUT (under the lock), leaving OUT as a new folder would be."""
    manifest_path = f"{store.display}/{MANIFEST}"
    if state.kind == "dataset":
        for shard in state.manifest.shards:
            rel = listed_path(shard.path, manifest_path)
            if PurePosixPath(rel).parent == PurePosixPath(SHARDS_DIR):
                store.delete(rel)
        for name, layer in state.manifest.layers.items():
            for shard in layer.shards:
                rel = listed_path(shard.path, manifest_path)
                if PurePosixPath(rel).parent == PurePosixPath(LABELS_DIR) / name:
                    store.delete(rel)
            store.remove_if_empty(f"{LABELS_DIR}/{name}")
        if state.manifest.card:
            store.delete(CARD)
        store.delete(MANIFEST)
    elif state.kind == "unfinished":  # the run file proves these are ours
        for name in store.listdir(SHARDS_DIR):
            if name.endswith(".parquet"):
                store.delete(f"{SHARDS_DIR}/{name}")
        store.delete(CARD)
    for name in (SHARDS_DIR, LABELS_DIR):
        store.remove_if_empty(name)
    clear_work(store)


def clear_work(store) -> None:
    """Empty OUT/_work but for the lock (scratch space, unit records, the run file)."""
    for name in store.listdir(WORK_DIR):
        if name != "lock":
            rel = f"{WORK_DIR}/{name}"
            store.remove_tree(rel) if store.kind(rel) == "dir" else store.delete(rel)
    shutil.rmtree(store.tmp_dir, ignore_errors=True)
    shutil.rmtree(store.scratch_dir, ignore_errors=True)


def write_run_file(store, source: dict) -> None:
    store.write_json(f"{WORK_DIR}/{RUN_FILE}", {"format": RUN_FORMAT, "source": source})


def unit_records(store, state: OutState) -> dict[str, dict]:
    """Finished units of earlier runs (the manifest's and OUT/_work/units/), each kept only while every shard it
    names is there with its size."""
    records: dict[str, dict] = {}
    if state.manifest is not None:
        records.update(state.manifest.unit_records())
    for name in store.listdir(f"{WORK_DIR}/units"):
        if not name.endswith(".json"):
            continue
        try:
            record = parse(store.read_bytes(f"{WORK_DIR}/units/{name}"), name)
            records[record["id"]] = record
        except (HanddataError, KeyError, TypeError, OSError):
            continue  # a torn or foreign record: that unit is converted again
    return {uid: r for uid, r in records.items() if _shards_present(store, r)}


def _shards_present(store, record: dict) -> bool:
    try:
        return all(store.size(listed_path(s["path"], None)) == s["bytes"] for s in record["shards"])
    except (HanddataError, KeyError, TypeError, OSError):
        return False


def discard_unfinished(store, created: bool) -> None:
    """After a failed run in a folder that was new: when no unit finished (nothing to resume), remove the scratch
    space, and OUT itself when this run created it and it is empty again. Finished units stay for a resume."""
    if store.listdir(f"{WORK_DIR}/units") or store.listdir(SHARDS_DIR):
        return
    store.remove_tree(WORK_DIR)
    store.remove_if_empty(SHARDS_DIR)
    if created:
        store.remove_if_empty()
