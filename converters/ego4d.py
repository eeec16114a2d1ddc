"""Ego4D frames from the canonical videos: pixels only (hands absent, no intrinsics), for pseudo-labelling.

Reads, under ROOT = the folder holding ego4d.json and full_scale/ (the Ego4D CLI's `v2/`; a ROOT holding `v2/`
works too) (formats/visor_hands23_ego4d.md §3; facebookresearch/Ego4d, EGO4D/docs):
  ego4d.json                 videos[] {video_uid, scenarios [str], video_metadata {fps, num_frames,
                             display_resolution_width/height}, redacted_intervals [{start_frame, end_frame,
                             start_sec, end_sec}]}, streamed (the file is large)
  full_scale/<video_uid>.mp4 canonical videos (30 fps; resolution varies by device)

Frames are chosen by `--frames CSV` (video_uid, frame: the 0-based canonical index) or by scenario (`--scenarios`
or `--kitchen`, exact names after normalising the curly apostrophe) every `--every` seconds, at most
`--max-per-video` spread evenly; frames in a redacted interval are left out and counted. One unit per video.
Each frame is decoded once (sequential reads across short gaps, a seek across long ones) and stored as JPEG
quality 95; its size is the decoded frame's (a disagreement with the metadata is logged). A frame past the end
of the video (shorter than its metadata) is an error for that frame.
"""

from __future__ import annotations

import csv
import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import ijson
import numpy as np

from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context
from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.core.options import ImageMode
from handdata.io.fields import MAX_FRAME, Int, ListOf, Num, Optional, Record, Str, check
from handdata.core.frames import Frames, ImageRef
from handdata.io.jsonfiles import read_json, streaming
from handdata.io.media import encode_jpeg
from handdata.io.paths import open_csv, regular_file
from handdata.core.options import SourceOptions, option

log = logging.getLogger(__name__)

DATASET = "ego4d"
ROOT_HELP = "The folder holding ego4d.json and full_scale/ (the Ego4D CLI's v2/)."
LICENSE = "Ego4D is distributed under the Ego4D licence agreement (https://ego4ddataset.com), which every user signs; it binds these shards."
CAMERA = "0"
JPEG_QUALITY = 95
SEQUENTIAL_GAP = 60  # frames: read through a gap this short instead of seeking (a seek decodes from a keyframe)
FRAMES_PER_BATCH = 64  # decoded frames held at once
MAX_SAMPLED = 1_000_000  # frames sampled from one video: more is a mistake in --every or in the metadata
UID = r"[A-Za-z0-9][A-Za-z0-9_-]*"  # video_uid: a lowercase uuid4 in the release; one plain path component
# What ego4d.json says of a video (the fields read; EGO4D/docs docs/data/metadata.md)
INTERVAL = Record(start_sec=Optional(Num(min=0)), end_sec=Optional(Num(min=0)),
                  start_frame=Optional(Int(0, MAX_FRAME)), end_frame=Optional(Int(0, MAX_FRAME)))
VIDEO = Record(
    video_uid=Str(UID), scenarios=Optional(ListOf(Str())), redacted_intervals=Optional(ListOf(INTERVAL)),
    video_metadata=Record(fps=Num(above=0, max=1000), num_frames=Int(0, MAX_FRAME),
                          display_resolution_width=Optional(Int(1, 100_000)),
                          display_resolution_height=Optional(Int(1, 100_000))),
)
# formats §3.5: the kitchen and food-preparation scenarios, exact strings (U+2019 in "BBQ’ing/picnics").
KITCHEN_SCENARIOS = ("Cooking", "Making a salad/sandwich", "Making coffee", "Baker", "Pastry chef", "chef",
                     "Outdoor cooking", "Preparing hopot", "BBQ’ing/picnics")


@dataclass(frozen=True)
class Options(SourceOptions):
    frames: Path | None = option(None, "CSV of video_uid,frame (0-based canonical index).")
    scenarios: tuple[str, ...] = option((), "A scenario name (repeatable), exact.")
    kitchen: bool = option(False, "The kitchen and food-preparation scenarios.")
    every: float = option(1.0, "Seconds between frames sampled by scenario.", min=0.001)
    max_per_video: int | None = option(None, "At most N frames a video, spread evenly.", min=1)


@dataclass(frozen=True)
class Ego4DUnit:
    """One canonical video and the frames chosen from it."""

    root: Path
    uid: str
    video: Path
    video_rel: str  # relative to ROOT
    frames: tuple[int, ...]  # 0-based canonical indices, increasing
    fps: float
    num_frames: int  # as ego4d.json says
    scenarios: tuple[str, ...]
    size: tuple  # (w, h) as ego4d.json says (may be None)


def normalise_scenario(name: str) -> str:
    return name.replace("\u2019", "'").replace("\u2018", "'")


def metadata_path(root: Path) -> Path:
    for candidate in (root / "ego4d.json", root / "v2" / "ego4d.json"):
        if candidate.is_file():
            return candidate
    raise HanddataError(root / "ego4d.json", None, "missing file (the Ego4D CLI writes it with --metadata)")


def video_path(root: Path, uid: str) -> Path | None:
    for folder in (root / "full_scale", root / "v2" / "full_scale"):
        if (folder / f"{uid}.mp4").is_file():
            return folder / f"{uid}.mp4"
    return None


# ---------------------------------------------------------------------------------------------- discovery


def explain_empty(root: Path, options: Options) -> str | None:
    """For --scenarios: the scenario names ego4d.json holds closest to the ones asked for."""
    import difflib

    if not options.scenarios:
        return None
    try:
        names = sorted({s for v in read_json(metadata_path(root), "file").get("videos", []) if isinstance(v, dict)
                        for s in (v.get("scenarios") or []) if isinstance(s, str)})
    except (HanddataError, AttributeError):
        return None
    lower = {n.lower(): n for n in names}
    close = {s: difflib.get_close_matches(s.lower(), list(lower), n=1, cutoff=0.5) for s in options.scenarios}
    shown = [f"{s!r} (did you mean {lower[c[0]]!r}?)" for s, c in close.items() if c]
    return (f"scenario names are exact: {', '.join(shown)}" if shown else
            f"the scenarios here: {', '.join(names[:12])}{' ...' if len(names) > 12 else ''}")


def source_version(root: Path, options) -> str | None:
    """ego4d.json's own "version" (e.g. "v2"), recorded in the manifest's provenance (the file is streamed: the
    key comes first in the release)."""
    try:
        with streaming(metadata_path(root)) as f:
            for key, event, value in ijson.parse(f, use_float=True):
                if key == "version" and event in ("string", "number"):
                    return str(value)
                if key == "videos":
                    return None
    except (OSError, ijson.JSONError, HanddataError):
        return None
    return None

def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    if ctx.images is ImageMode.reference:
        raise HanddataError(None, None, "--images reference: Ego4D frames exist only inside the videos; use embed")
    wanted_scenarios = {normalise_scenario(s) for s in (*options.scenarios, *(KITCHEN_SCENARIOS if options.kitchen else ()))}
    requested = read_frames_csv(Path(options.frames)) if options.frames else None
    if requested is None and not wanted_scenarios:
        raise HanddataError(None, None, "choose frames with --frames CSV, or --scenarios NAMES / --kitchen")
    if requested is not None and wanted_scenarios:
        raise HanddataError(None, None, "--frames and --scenarios/--kitchen are exclusive")
    meta_path = metadata_path(root)
    found = set()
    out = []
    with streaming(meta_path, "file") as f:
        for index, video in enumerate(ijson.items(f, "videos.item", use_float=True)):
            uid = video.get("video_uid") if isinstance(video, dict) else None
            scenarios = video.get("scenarios") if isinstance(video, dict) else None
            if requested is not None:
                if not isinstance(uid, str) or uid not in requested:
                    continue
            elif not isinstance(scenarios, list) or not wanted_scenarios & {
                    normalise_scenario(s) for s in scenarios if isinstance(s, str)}:
                continue
            found.add(uid)
            try:
                unit = _video_unit(root, meta_path, check(VIDEO, video, meta_path, uid or f"videos[{index}]"),
                                   requested, options, ctx)
            except HanddataError as exc:
                ctx.error(exc, unit=unit_id(uid) if isinstance(uid, str) else None)
                continue
            if unit is not None:
                out.append(unit)
    for uid in sorted(set(requested or ()) - found):
        ctx.error(HanddataError(options.frames, uid, f"video_uid not in {meta_path.name}"), unit=unit_id(uid))
    return sorted(out, key=lambda u: u.id)


def read_frames_csv(path: Path) -> dict[str, list[int]]:
    """video_uid, frame rows (a header line is allowed) -> uid -> sorted frame numbers."""
    frames: dict[str, set[int]] = defaultdict(set)
    with open_csv(path, "file (--frames)") as f:
        for line, row in enumerate(csv.reader(f), start=1):
            if not row or (line == 1 and row[0].strip() == "video_uid"):
                continue
            try:
                uid = Str(UID)(row[0].strip())
                frame = Int(0, MAX_FRAME)(int(row[1]))
            except (IndexError, ValueError):
                raise HanddataError(path, f"line {line}", f"expected video_uid,frame (0-based), got {row}") from None
            frames[uid].add(frame)
    return {uid: sorted(v) for uid, v in frames.items()}


def _video_unit(root: Path, meta_path: Path, video: dict, requested: dict | None, options: Options,
                ctx: Context) -> Unit | None:
    uid, meta = video["video_uid"], video["video_metadata"]
    fps, num_frames = meta["fps"], meta["num_frames"]
    path = video_path(root, uid)
    if path is None:
        ctx.error(HanddataError(root / "full_scale" / f"{uid}.mp4", None, "missing video"), unit=unit_id(uid))
        return None
    if requested is not None:
        frames = np.array(requested[uid], dtype=np.int64)
    else:
        step = max(1, int(round(options.every * fps)))
        if num_frames // step > MAX_SAMPLED:
            raise HanddataError(meta_path, uid, f"--every {options.every} would take {num_frames // step} frames of "
                                f"this video (more than {MAX_SAMPLED}); sample less often or set --max-per-video")
        frames = np.arange(0, num_frames, step, dtype=np.int64)
    redacted = np.zeros(len(frames), dtype=bool)
    for start, end in _redacted(video["redacted_intervals"] or [], fps):
        redacted |= (frames >= start) & (frames < end)
    kept = frames[~redacted]
    ctx.skip("redacted", int(redacted.sum()))
    if options.max_per_video is not None and len(kept) > options.max_per_video:
        kept = kept[np.linspace(0, len(kept) - 1, options.max_per_video).round().astype(int)]
    if not len(kept):
        return None
    size = (meta["display_resolution_width"], meta["display_resolution_height"])
    return Unit(unit_id(uid), Ego4DUnit(root, uid, path, str(path.relative_to(root)), tuple(kept.tolist()), fps,
                                        num_frames, tuple(video["scenarios"] or []), size), frames=len(kept))


def _redacted(intervals: list[dict], fps: float) -> list[tuple[int, int]]:
    """[start, end) frame ranges of the redacted intervals (frames if given, else seconds x fps)."""
    out = []
    for interval in intervals:
        start, end = interval["start_frame"], interval["end_frame"]
        if start is None or end is None:
            start = int(np.floor((interval["start_sec"] or 0.0) * fps))
            end = int(np.ceil((interval["end_sec"] or 0.0) * fps))
        out.append((start, end))
    return out


# ------------------------------------------------------------------------------------------------ convert


class FrameReader:
    """Decodes chosen frames of one video, in increasing order, each once: grab() through short gaps (no colour
    conversion), a seek across long ones."""

    def __init__(self, path: str | Path):
        self.path = str(regular_file(path))  # OpenCV opens it by name: a FIFO or a link out of ROOT refused first
        self.capture = cv2.VideoCapture(self.path)
        if not self.capture.isOpened():
            raise HanddataError(path, None, "unreadable video (OpenCV cannot open it)")
        provenance.note(path)  # decoded frame by frame, in part: size and mtime
        self.position = 0  # the index of the frame the next read() returns

    def read(self, frame: int) -> np.ndarray | None:
        """The frame as BGR, or None when the video ends before it."""
        if frame < self.position or frame - self.position > SEQUENTIAL_GAP:
            self.capture.set(cv2.CAP_PROP_POS_FRAMES, frame)
            self.position = frame
        while self.position < frame:
            if not self.capture.grab():
                return None
            self.position += 1
        ok, image = self.capture.read()
        if not ok:
            return None
        self.position += 1
        return image

    def close(self) -> None:
        self.capture.release()


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The chosen frames, decoded once each and encoded as JPEG, in batches of FRAMES_PER_BATCH."""
    job: Ego4DUnit = unit.payload
    reader = FrameReader(job.video)
    warned = False
    pending: list[tuple[int, bytes]] = []
    try:
        for frame in job.frames:
            image = reader.read(frame)
            if image is None:
                ctx.error(HanddataError(job.video, f"frame {frame}", f"past the end of the video (the metadata says "
                                        f"{job.num_frames} frames; decoding stopped before {frame})"))
                continue
            h, w = image.shape[:2]
            if not warned and job.size[0] and (w, h) != tuple(job.size):
                log.warning("%s: decoded frames are %dx%d, ego4d.json says %sx%s", job.video, w, h, *job.size)
                warned = True
            pending.append((frame, encode_jpeg(image, JPEG_QUALITY)))
            if len(pending) == FRAMES_PER_BATCH:
                yield _frames(pending, job)
                pending = []
        if pending:
            yield _frames(pending, job)
    finally:
        reader.close()


def _frames(decoded: list[tuple[int, bytes]], job: Ego4DUnit) -> Frames:
    """Frames without hands or intrinsics: pixels for the pseudo-label stages."""
    numbers = np.array([frame for frame, _ in decoded], np.int64)
    # Ego4D's splits are per benchmark; these frames feed training (pseudo-labels)
    return Frames(dataset=DATASET, split="train", sequence=job.uid, camera=CAMERA, frame=numbers,
                  images=[ImageRef(f"{job.video_rel}#frame={frame}", data=data) for frame, data in decoded],
                  meta=[{"scenarios": list(job.scenarios), "time_sec": round(f / job.fps, 6)} for f in numbers])
