"""HOT3D's pose-track submission for the Multiview Egocentric Hand Tracking Challenge, as the toolkit writes it, and
its check (facebookresearch/hand_tracking_toolkit@ffb20d0 submissions.py:51-89, evaluation.py:46-68, 116-146,
README.md:158-226).

The file: `result_pose_hot3d.json`, a list of {"sequence_name": "clip-<id>", "frame_id": int, "mano_theta": 15 MANO
PCA coefficients, "wrist_xform": 6 (axis-angle, translation in metres, world frame), "hand_side": 0 left | 1 right};
packed in `pose_submission.tar.gz` when OUT ends with .tar.gz. The entries are the ground truth's: every 10th frame,
one per hand with a crop camera (`hot3d_entry`), left before right. The scorer sorts each clip's entries by
frame_id (a stable sort) and compares them with the ground truth by position (evaluation.py:46-68), so a missing,
extra or reordered entry shifts every later comparison: the writer refuses to leave a hand out and the check says
which entry would be compared with which hand. The predictions give `{side}_mano_theta` (15) and
`{side}_mano_wrist_xform` (6) on any row of the frame (the first stream that has them is taken).
"""

from __future__ import annotations

import io
import json
import tarfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from handdata.evaluation.hot3d import EVERY_N_FRAMES, STREAM_RANK
from handdata.evaluation.submit import SubmitSummary, WriteChecked, numbers
from handdata.io.errors import HanddataError, first_line

SIDE_ORDER = ("left", "right")  # decode_hand_crop_params' order (dataset.py:92-93): the GT's order in a frame
MEMBER = "result_pose_hot3d.json"
MAX_TRANSLATION_M = 20.0  # a wrist farther from the world origin than this is in another unit


def entries(dataset) -> list[tuple[str, int, str]]:
    """(clip, frame, side) of every ground-truth entry, in the scorer's order."""
    from handdata.evaluation.submit import open_dataset

    data = open_dataset(dataset, "hot3d")
    out = []
    for row in data.to_table(columns=["sequence", "frame", "meta"]).to_pylist():
        if row["frame"] % EVERY_N_FRAMES == 0 and row["meta"]:
            listed = json.loads(row["meta"]).get("hot3d_entry")
            if listed is not None:
                out += [(row["sequence"], row["frame"], side) for side in SIDE_ORDER if side in listed]
    return sorted(out, key=lambda e: (e[0], e[1], SIDE_ORDER.index(e[2])))


def write(dataset, predictions: str | Path, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    """The submission for `dataset`'s entries, as a .json or (OUT ending in .tar.gz) the tar the scorer takes."""
    wanted = entries(dataset)
    found = _mano_predictions(Path(predictions))
    items, missing = [], []
    for clip, frame, side in wanted:
        value = found.get((clip, frame, side))
        if value is None:
            missing.append(f"{clip} frame {frame} {side}")
            continue
        items.append({"sequence_name": clip, "frame_id": int(frame), "mano_theta": value[0], "wrist_xform": value[1],
                      "hand_side": SIDE_ORDER.index(side)})
    if missing:
        raise HanddataError(predictions, missing[0], f"no MANO prediction for {len(missing)} of {len(wanted)} ground-"
                            "truth hands: the scorer compares entries by position, so each one is needed")
    text = json.dumps(items, indent=1).encode()
    write_checked((lambda f: _tar(f, text)) if out.name.endswith(".tar.gz") else text)
    frames = len({(i["sequence_name"], i["frame_id"]) for i in items})
    clips = len({i["sequence_name"] for i in items})
    return SubmitSummary("hot3d", out, len(items), frames, [f"the pose track's {MEMBER}: MANO thetas and wrists of "
                                                           f"every ground-truth hand of {clips} clips, in order"])


def _tar(f, text: bytes) -> None:
    with tarfile.open(fileobj=f, mode="w:gz") as tar:
        info = tarfile.TarInfo(MEMBER)
        info.size, info.mode, info.mtime = len(text), 0o644, 0
        tar.addfile(info, io.BytesIO(text))


def _mano_predictions(path: Path) -> dict[tuple[str, int, str], tuple[list, list]]:
    """(clip, frame, side) -> (theta 15, wrist 6), from the first stream of the frame that predicts it."""
    try:
        table = pq.read_table(path)
    except (OSError, ValueError) as exc:
        raise HanddataError(path, None, f"not a readable Parquet file ({str(exc)[:80]})") from None
    columns = {f"{s}_mano_{c}" for s in SIDE_ORDER for c in ("theta", "wrist_xform")}
    if "sample_id" not in table.column_names or not columns & set(table.column_names):
        raise HanddataError(path, None, "expected sample_id and {right,left}_mano_theta (15) with "
                            "{right,left}_mano_wrist_xform (6, world frame, metres)")
    best: dict[tuple[str, int, str], tuple[int, tuple[list, list]]] = {}
    for row in table.to_pylist():
        parts = str(row["sample_id"]).split("/")
        if len(parts) != 4 or parts[0] != "hot3d" or not parts[3].isdigit():
            raise HanddataError(path, row["sample_id"], "not a HOT3D sample id (hot3d/<clip>/<stream>/<frame>)")
        clip, stream, frame = parts[1], parts[2], int(parts[3])
        for side in SIDE_ORDER:
            theta, wrist = row.get(f"{side}_mano_theta"), row.get(f"{side}_mano_wrist_xform")
            if _absent(theta) or _absent(wrist):  # a null or NaN throughout: no prediction (core/schema.py)
                continue
            problem = _pose_problem(theta, wrist)
            if problem:
                raise HanddataError(path, f"{row['sample_id']} {side}", problem)
            rank = STREAM_RANK.get(stream, 9)
            key = (clip, frame, side)
            if key not in best or rank < best[key][0]:
                best[key] = (rank, ([float(v) for v in theta], [float(v) for v in wrist]))
    return {k: v for k, (_, v) in best.items()}


def _absent(value: Any) -> bool:
    """A null, or a list of NaN throughout (how handdata's files say "no value", schema v4)."""
    return value is None or (isinstance(value, list) and len(value) > 0
                             and all(isinstance(v, float) and v != v for v in value))


def _pose_problem(theta: Any, wrist: Any) -> str | None:
    theta, wrist = numbers(theta, (15,)), numbers(wrist, (6,))
    if isinstance(theta, str) or isinstance(wrist, str):
        return "; ".join(f"{name}: {why}" for name, why in (("mano_theta", theta), ("wrist_xform", wrist))
                         if isinstance(why, str)) + " (15 MANO PCA coefficients, 6 wrist numbers)"
    if np.abs(wrist[3:]).max() > MAX_TRANSLATION_M:
        return f"wrist translation {wrist[3:].round(1).tolist()}: more than {MAX_TRANSLATION_M} m (millimetres?)"
    if np.linalg.norm(wrist[:3]) > 2 * np.pi + 1e-6:
        return f"wrist rotation of {np.linalg.norm(wrist[:3]):.1f} rad: not an axis-angle (degrees?)"
    return None


def _whole(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and float(value).is_integer()


def check(file: Path, dataset=None, offset: bool | None = None) -> tuple[list[str], list[str]]:
    """(problems, facts) of a pose-track submission (.json, or the .tar.gz holding result_pose_hot3d.json)."""
    value, problems, facts = _load(file)
    if value is None:
        return problems, facts
    if not isinstance(value, list):
        return problems + [f"{MEMBER}: expected a JSON list of entries"], facts
    by_clip: dict[str, list[tuple[int, str]]] = {}
    for k, item in enumerate(value):
        where = f"entry {k}"
        if not isinstance(item, dict):
            problems.append(f"{where}: not an object")
            continue
        if "pose" in item and "mano_theta" not in item:
            problems.append(f"{where}: 'pose' is the README's example key; the scorer reads 'mano_theta' "
                            "(evaluation.py:134)")
            continue
        missing = [key for key in ("sequence_name", "frame_id", "mano_theta", "wrist_xform", "hand_side") if key not in item]
        if missing:
            problems.append(f"{where}: missing {', '.join(missing)}")
            continue
        # the scorer sorts by frame_id and tests hand_side == 1 on a float tensor (evaluation.py:55,64;
        # mano_hand_model.py:238): any whole number sorts, and 0 or 1 (or 1.0) is a side
        if not isinstance(item["sequence_name"], str) or not _whole(item["frame_id"]) or \
                not _whole(item["hand_side"]) or item["hand_side"] not in (0, 1):
            problems.append(f"{where}: sequence_name must be a string, frame_id a whole number and hand_side 0 "
                            "(left) or 1 (right)")
            continue
        frame = int(item["frame_id"])
        problem = _pose_problem(item["mano_theta"], item["wrist_xform"])
        if problem:
            problems.append(f"{where} ({item['sequence_name']} frame {frame}): {problem}")
        if frame % EVERY_N_FRAMES:
            problems.append(f"{where}: frame {frame} is not scored (every 10th frame only; the README asks for only "
                            "the frames evaluated)")
        by_clip.setdefault(item["sequence_name"], []).append((frame, SIDE_ORDER[int(item["hand_side"])]))
    facts.append(f"{len(value)} entries over {len(by_clip)} clips")
    if dataset is not None:
        problems += _coverage(by_clip, dataset, facts)
    return problems, facts


def _coverage(by_clip: dict[str, list[tuple[int, str]]], dataset, facts: list[str]) -> list[str]:
    problems = []
    expected: dict[str, list[tuple[int, str]]] = {}
    for clip, frame, side in entries(dataset):
        expected.setdefault(clip, []).append((frame, side))
    for clip in sorted(set(expected) - set(by_clip)):
        problems.append(f"{clip}: no entries (the scorer raises on a clip it cannot find, evaluation.py:128)")
    for clip, got in sorted(by_clip.items()):
        want = expected.get(clip)
        if want is None:
            problems.append(f"{clip}: not a clip of this dataset")
            continue
        ordered = sorted(got, key=lambda e: e[0])  # the scorer's stable sort by frame_id
        for k, (a, b) in enumerate(zip(ordered, want)):
            if a != b:
                problems.append(f"{clip}: its entry {k} (frame {a[0]} {a[1]}) would be compared with frame "
                                f"{b[0]} {b[1]}: entries are matched by position")
                break
        if len(ordered) != len(want):
            problems.append(f"{clip}: {len(ordered)} entries for {len(want)} ground-truth hands")
    facts.append(f"the dataset has {sum(map(len, expected.values()))} ground-truth hands in {len(expected)} clips")
    return problems


def _load(file: Path) -> tuple[Any, list[str], list[str]]:
    """(the entries, or None; problems; facts) of a .json, or of the tar's member the scorer reads: it extracts the
    whole tar and opens <folder>/result_pose_hot3d.json (evaluation.py:37-43, 84-89), so only a regular file of
    that name at the tar's root counts, and of several the last extracted (the one left on disk)."""
    from handdata.io.jsonfiles import parse

    with open(file, "rb") as f:
        head = f.read(512)
    if not (head[:2] == b"\x1f\x8b" or head[257:262] == b"ustar"):  # gzip, or a plain tar
        from handdata.io.jsonfiles import read_json

        return read_json(file, "submission"), [], []
    problems, facts = [], []
    try:
        with tarfile.open(file) as tar:
            named = [m for m in tar.getmembers() if PurePosixPath(m.name).name == MEMBER]
            at_root = [m for m in named if m.name in (MEMBER, f"./{MEMBER}")]
            for member in named:
                if member not in at_root:
                    problems.append(f"member {member.name!r}: the scorer reads only {MEMBER} at the tar's root "
                                    "(evaluation.py:84): this one is not scored")
            if not at_root:
                return None, problems + [f"holds no {MEMBER} at its root: the scorer finds no pose file and gives "
                                         "no HOT3D score (evaluation.py:84-86)"], facts
            member = at_root[-1]  # extraction writes them in order: the last one is what the scorer reads
            if len(at_root) > 1:
                facts.append(f"{len(at_root)} members named {MEMBER}: the scorer's extraction keeps the last, "
                             "which is the one checked")
            if not member.isfile():
                return None, problems + [f"{member.name}: not a regular file (a link or a folder)"], facts
            if member.size > 1 << 30:
                return None, problems + [f"{member.name}: larger than 1 GB"], facts
            text = tar.extractfile(member).read()
    except (tarfile.TarError, OSError, EOFError, zlib.error) as exc:
        raise HanddataError(file, None, f"not a readable tar ({first_line(exc)})") from None
    return parse(text, file, MEMBER), problems, facts
