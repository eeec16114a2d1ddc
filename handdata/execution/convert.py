"""Runs a converter's units into a dataset folder: process pool, lock, resume, error policy, progress.

Written once for every source. A run:
1. takes an exclusive lock on OUT (flock on OUT/_work/lock, released by the kernel if the process dies);
2. checks that OUT is empty, or holds a run of the same source and options (which it resumes);
3. discovers units, drops the ones already finished (their records in OUT/_work/units/ or the manifest);
4. converts the rest in worker processes; each unit's shards are placed atomically, then its record is written;
5. writes manifest.json last (os.replace) and removes OUT/_work.
Same inputs and options give byte-identical shards: units and rows are sorted, and no file holds a timestamp.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterator

from tqdm import tqdm

from handdata.core.converter import Unit
from handdata.core.context import Context
from handdata.io import paths, provenance
from handdata.io.errors import EnvironmentFailure, HanddataError
from handdata.core.options import ImageMode, OnError
from handdata.dataset.card import write_card
from handdata.core.frames import assemble
from handdata.core.options import Executor, RunOptions, SourceOptions
from handdata.execution.jobs import report_progress, run_jobs, start_workers
from handdata.core.schema import frame_schema
from handdata.dataset.outdir import (OutState, clear, clear_work, discard_unfinished, inspect_out,  # noqa: F401
                             unit_records, write_run_file)
from handdata.dataset.shards import FILE_BYTES, ROW_GROUP_BYTES, ShardInfo, ShardWriter, place_shards
from handdata.dataset.manifest import WORK_DIR, Manifest, count_batch, empty_counts
from handdata.dataset.store import local_root, open_store

log = logging.getLogger(__name__)
EXECUTORS = ("local", "ray")  # a process pool on this machine; Ray tasks on a cluster (handdata.execution.cluster)


@dataclass
class RunSummary:
    out: Path | str  # a folder, or the URI of OUT on another file system
    manifest: Manifest
    converted: int  # units converted by this call (the rest were already done)
    resumed: int  # units found finished by an earlier call
    seconds: dict = field(default_factory=dict)  # wall time: discovery, conversion (pool), total

    @property
    def errors(self) -> list[dict]:
        return self.manifest.errors

    @property
    def counts(self) -> dict:
        """The manifest's counts as written (frames, per side valid / with_3d / with_mask, skipped, observed);
        typed: `manifest.counts`."""
        return asdict(self.manifest.counts)


@dataclass
class UnitResult:
    unit: str
    shards: list[ShardInfo] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    observed: dict = field(default_factory=dict)
    errors: list[dict] = field(default_factory=list)
    failure: HanddataError | None = None
    inputs: dict = field(default_factory=dict)  # the source files read (handdata.io.provenance), absolute paths

    def record(self, root: Path | None = None) -> dict:
        out = {"id": self.unit, "shards": [asdict(s) for s in self.shards], "counts": self.counts,
               "skipped": self.skipped, "observed": self.observed, "errors": self.errors}
        if root is not None:
            out["inputs"] = provenance.summarise(self.inputs, root)
        return out


@dataclass(frozen=True)
class _Job:
    dataset: str  # the converter's DATASET, for messages
    convert: Callable[[Unit, Context], Iterator]  # the converter's convert (pickled by reference: module, name)
    unit: Unit
    on_error: OnError
    images: ImageMode
    row_group_bytes: int
    file_bytes: int
    root: str  # the source ROOT: every file read under it stays inside it (handdata.io.paths.confined)


# ---------------------------------------------------------------------------------------------- one unit


def run_unit(job: _Job, folder: Path, on_rows: Callable[[int], None] = report_progress) -> UnitResult:
    """Convert one unit into its shard files in `folder`. Bad input comes back as `failure`, never half-written
    output. What the converter reads is recorded (`inputs`, handdata.io.provenance)."""
    schema = frame_schema()
    ctx = Context(job.on_error, job.images, unit=job.unit.id)
    result = UnitResult(job.unit.id, counts=empty_counts())
    writer = ShardWriter(folder, job.unit.id, schema, row_group_bytes=job.row_group_bytes,
                         file_bytes=job.file_bytes)
    seen: set[str] = set()
    try:
        with paths.confined(job.root), provenance.recording() as inputs:
            for frames in job.convert(job.unit, ctx):
                for batch in assemble(frames, ctx):
                    schema.check(batch, f"converter {job.dataset}, unit {job.unit.id}")
                    _refuse_repeated_ids(batch, seen, job)
                    count_batch(batch, result.counts)
                    writer.write(batch)
                    on_rows(batch.num_rows)
        result.inputs = inputs
        result.shards = writer.close()
    except HanddataError as exc:
        writer.abort()
        result.failure = exc
    except OSError as exc:  # converters turn read errors into HanddataErrors: this is the output side
        writer.abort()
        result.failure = EnvironmentFailure.from_os_error(exc, folder)
    except BaseException:
        writer.abort()
        raise
    result.skipped = dict(ctx.skipped)
    result.observed = dict(ctx.observed)
    result.errors = ctx.errors
    return result


# ------------------------------------------------------------------------------------------ the run state


def _prepare_out(store, source: dict, overwrite: bool) -> tuple[dict[str, dict], Manifest | None]:
    """Under the lock: check OUT against this run (--overwrite first clears what handdata wrote there); return
    the unit records of earlier finished work, keyed by unit id, and the finished dataset's manifest (or None)."""
    out = store.display
    state = inspect_out(store)
    if overwrite and state.kind != "new":
        clear(store, state)
        state = OutState("new")
    # the source record (dataset, root, options, images, limit) of the finished dataset, else of the unfinished run
    previous = asdict(state.manifest.source) if state.manifest is not None else state.run and state.run["source"]
    if previous is not None and _comparable(previous) != _comparable(source):
        diff = _describe_difference(_comparable(previous), _comparable(source))
        raise HanddataError(out, None, f"holds a conversion with other options ({diff}); "
                            "use --overwrite to replace it, or another OUT")
    shutil.rmtree(store.tmp_dir, ignore_errors=True)
    store.makedirs(f"{WORK_DIR}/units")
    for folder in (store.tmp_dir, store.scratch_dir):
        folder.mkdir(parents=True, exist_ok=True)
    return unit_records(store, state), state.manifest


def _comparable(source: dict | None) -> dict | None:
    """What a resumed run must share with the earlier one: all but --limit (a quick look, then the whole run)."""
    return None if source is None else {k: v for k, v in source.items() if k != "limit"}


def _describe_difference(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    parts = []
    for key in keys:
        if isinstance(old.get(key), dict) and isinstance(new.get(key), dict):
            inner = _describe_difference(old[key], new[key])
            if inner:
                parts.append(inner)
        elif old.get(key) != new.get(key):
            parts.append(f"{key}: {old.get(key)!r} there, {new.get(key)!r} now")
    return "; ".join(parts)


# ------------------------------------------------------------------------------------------------ convert


def convert(converter: ModuleType, root: str | Path, out: str | Path, options: SourceOptions | None = None,
            run: RunOptions | None = None, *, row_group_bytes: int = ROW_GROUP_BYTES, file_bytes: int = FILE_BYTES,
            **run_options) -> RunSummary:
    """Convert a source dataset at `root` with `converter` (a module of handdata.converters, or any module that
    follows handdata/core/converter.py's protocol) into a handdata dataset at `out` (see DESIGN.md §3, §4, §8).
    `run` is how (RunOptions); its fields may instead be given as keywords (workers=2, on_error="skip", ...).
    By source name: handdata.converters.convert.

    Raises HanddataError for bad input (under on_error="fail") or an unusable OUT. Under on_error="skip",
    bad items and units are listed in the manifest's `errors` and the run completes.
    """
    if isinstance(converter, str):
        raise TypeError(f"convert() takes the converter module; by name: "
                        f"handdata.converters.convert({converter!r}, ...)")
    source = converter.DATASET
    options = options if options is not None else converter.Options()
    if not isinstance(options, converter.Options):
        raise TypeError(f"options for {source} must be {converter.__name__}.Options, got {type(options).__name__}")
    run = RunOptions.of(run, run_options)
    if run.executor is Executor.ray:
        from handdata.execution.cluster import require_ray

        require_ray()
    root, store = local_root(root), open_store(out)
    if not root.is_dir():
        raise HanddataError(root, None, "dataset root is not a folder")
    _check_root_level(converter, root)
    source_record = {"dataset": converter.DATASET, "root": str(root.resolve()),
                     "options": options.record(), "images": run.images.value, "limit": run.limit}
    was_new = inspect_out(store).kind == "new"  # a folder that is not ours is refused before anything changes
    created = store.kind() == "missing"
    try:
        store.makedirs()
    except OSError as exc:
        raise HanddataError(store.display, None, f"cannot create the output folder ({exc.strerror})") from None
    if run.worker_count() > 1 and run.executor is Executor.local:
        start_workers(converter.__name__)  # the fork server imports handdata and the converter while discovery runs
    try:
        manifest, summary_args = _run_locked(store, source, root, converter, options, source_record, run,
                                             row_group_bytes, file_bytes, discard_on_failure=was_new, created=created)
        store.remove_tree(WORK_DIR)
    finally:
        store.close()
    log.info("%s: %d frames in %d shards, %d errors", source, manifest.counts.frames,
             len(manifest.shards), len(manifest.errors))
    return RunSummary(store.display, manifest, **summary_args)


def _run_locked(store, source: str, root: Path, converter, options: SourceOptions, source_record: dict,
                run: RunOptions, row_group_bytes: int, file_bytes: int, discard_on_failure: bool,
                created: bool) -> tuple[Manifest, dict]:
    """Discovery, conversion and the manifest, under the lock; returns the manifest and the summary's figures.
    A failure in a folder that was new, before any unit finished, leaves nothing behind (discard_unfinished)."""
    with store.lock():
        try:
            done, finished = _prepare_out(store, source_record, run.overwrite)
            selection = _Selection(done, run.limit)
            ctx = Context(run.on_error, run.images, scratch=store.scratch_dir, select=selection)
            started = time.perf_counter()
            with paths.confined(root), provenance.recording() as discovery_inputs:
                units = converter.units(root, options, ctx)
            discovered = time.perf_counter()
            write_run_file(store, source_record)  # only after a discovery that worked (a failed one locks no options)
            units, todo = selection.apply(units)
            if not units and not ctx.errors:
                raise _nothing_found(converter, root, options, "no unit of work (sequence, video, take) found")
            if finished is not None and not todo and {u.id for u in units} <= {u.id for u in finished.units}:
                # a finished dataset and nothing to convert (a re-run, or --limit on it): it stays as it is,
                # manifest, label layers and card included
                log.info("%s: %s is finished and this run has nothing to convert: unchanged", source, store.display)
                clear_work(store)
                seconds = {"discovery": time.perf_counter() - started, "conversion": 0.0,
                           "total": time.perf_counter() - started}
                return finished, {"converted": 0, "resumed": finished.total_units, "seconds": seconds}
            if finished is not None and finished.layer_names:
                log.warning("%s: new units change the frame shards; the label layers %s are dropped (run the label "
                            "stages again)", store.display, ", ".join(finished.layer_names))
            log.info("%s: %d units, %d already done, %d to convert", source, len(units), len(units) - len(todo), len(todo))
            jobs = [_Job(source, converter.convert, u, run.on_error, run.images, row_group_bytes, file_bytes,
                         str(root))
                    for u in todo]
            failures: list[dict] = []
            bar = tqdm(total=sum(u.frames for u in todo) or None, unit="frame", desc=f"{source} units 0/{len(todo)}",
                       disable=None if run.progress else True, dynamic_ncols=True)
            finished = 0
            ray_progress = (lambda r: bar.update(r.counts.get("frames", 0))) if run.executor is Executor.ray else None
            try:
                for _, result in run_jobs(_UnitTask(), jobs, run, name=lambda j: j.unit.id, folder=store.tmp_dir,
                                          scratch=ctx.scratch, on_progress=bar.update, on_done=ray_progress):
                    finished += 1
                    bar.set_description(f"{source} units {finished}/{len(todo)}")
                    if result.failure is not None:
                        if run.on_error is OnError.fail or isinstance(result.failure, EnvironmentFailure):
                            raise result.failure
                        failures.append(result.failure.record(result.unit))
                        continue
                    place_shards(store, result.shards)  # here, under the lock: a worker never places a file
                    record = result.record(root)
                    store.write_json(f"{WORK_DIR}/units/{result.unit}.json", record)
                    done[result.unit] = record
            finally:
                bar.close()
            converted = time.perf_counter()
            frames = sum(done[j.unit.id]["counts"]["frames"] for j in jobs if j.unit.id in done)
            log.info("%s: discovery %.2f s; %d frames converted in %.2f s (%.0f frames/s, %d workers)", source,
                     discovered - started, frames, converted - discovered, frames / max(converted - discovered, 1e-9),
                     run.worker_count())
            unit_ids = [u.id for u in units]
            records = [done[uid] for uid in unit_ids if uid in done]
            if not sum(r["counts"]["frames"] for r in records) and not failures and not ctx.errors:
                skipped = Counter(ctx.skipped)
                for r in records:
                    skipped.update(r["skipped"])
                why = ", ".join(f"{k} {v}" for k, v in sorted(skipped.items())) or "every unit was empty"
                raise _nothing_found(converter, root, options, f"{len(units)} units, 0 frames ({why})")
            errors = ctx.errors + failures + [e for r in records for e in r["errors"]]
            errors.sort(key=lambda e: (e.get("unit") or "", e.get("file") or "", e.get("item") or ""))
            version = getattr(converter, "source_version", None)
            manifest = Manifest.build(source_record, records, errors, ctx.skipped, ctx.observed,
                                      provenance={"discovery": provenance.summarise(discovery_inputs, root),
                                                  "version": _version(version, root, options)})
            write_card(store, manifest, getattr(converter, "LICENSE", None))
            manifest.write(store)
            clear_work(store)
        except OSError as exc:  # reading errors are HanddataErrors by now: this is writing OUT
            if discard_on_failure:
                discard_unfinished(store, created)
            raise EnvironmentFailure.from_os_error(exc, store.display) from None
        except BaseException:
            if discard_on_failure:
                discard_unfinished(store, created)
            raise

    seconds = {"discovery": discovered - started, "conversion": converted - discovered,
               "total": time.perf_counter() - started}
    return manifest, {"converted": len(jobs), "resumed": len(units) - len(jobs), "seconds": seconds}


def _version(version, root: Path, options: SourceOptions) -> str | None:
    """The source's own version, where its converter reads one (under ROOT, as every read of the run)."""
    if version is None:
        return None
    with paths.confined(root):
        return version(root, options)


def _check_root_level(converter, root: Path) -> None:
    """ROOT one or more folder levels off (its parent, or a folder inside it): say where the source really is."""
    from handdata.io.paths import locate

    marker = getattr(converter, "ROOT_MARKER", None)
    if marker is None or (root / marker).exists():
        return
    found = locate(root, marker)
    if found is not None:
        raise HanddataError(root, None, f"holds no {marker}: this is not {converter.DATASET}'s ROOT "
                            f"({converter.ROOT_HELP.rstrip('.')}); {found} holds it: give that as ROOT")


def _nothing_found(converter, root: Path, options: SourceOptions, what: str) -> HanddataError:
    """An empty result is an error the user can fix: what was looked for, what is there (the converter's
    `explain_empty`, when it has one), and that nothing was written."""
    explain = getattr(converter, "explain_empty", None)
    hint = explain(root, options) if explain is not None else None
    shown = ", ".join(f"{k}={v}" for k, v in options.record().items() if v not in (None, (), [], False))
    return HanddataError(root, None, f"nothing to convert with {shown or 'the default options'}: {what}"
                         + (f"; {hint}" if hint else "") + " (nothing was written)")


class _Selection:
    """Which units a run converts: the first `limit` discovered (sorted by id), less those already done. A
    converter that extracts per-unit data at discovery asks first (ctx.wanted) and is then held to the answer."""

    def __init__(self, done: dict, limit: int | None):
        self.done, self.limit = done, limit
        self.chosen: set[str] | None = None  # the units of this run
        self.todo: set[str] = set()  # of those, the ones not done yet

    def __call__(self, unit_ids: list[str]) -> set[str]:
        self.chosen = set(unit_ids[: self.limit] if self.limit is not None else unit_ids)
        self.todo = self.chosen - set(self.done)
        return set(self.todo)

    def apply(self, units: list[Unit]) -> tuple[list[Unit], list[Unit]]:
        """(the units of this run, those of them to convert now), in discovery order."""
        if self.chosen is None:  # the converter did not ask: decide on what it found
            self(sorted(u.id for u in units))
        return [u for u in units if u.id in self.chosen], [u for u in units if u.id in self.todo]


def _refuse_repeated_ids(batch, seen: set[str], job: _Job) -> None:
    """A sample_id names one row: a unit that makes one twice (two source entries for one frame) is bad input."""
    for sample_id in batch.column("sample_id").to_pylist():
        if sample_id in seen:
            raise HanddataError(None, job.unit.id, f"sample_id {sample_id} twice: two source entries name one frame "
                                "(the source holds a duplicate)")
        seen.add(sample_id)


class _UnitTask:
    """A unit as a job of the runner (handdata.execution.jobs): converted into `folder`; its files named back."""

    def __call__(self, job: _Job, folder: Path) -> tuple[UnitResult, list[str]]:
        result = run_unit(job, folder)
        return result, [Path(s.path).name for s in result.shards]

    @staticmethod
    def failure(job: _Job, message: str) -> UnitResult:
        return UnitResult(job.unit.id, failure=HanddataError(None, job.unit.id, message))
