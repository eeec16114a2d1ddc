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
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from handdata.evaluation.hot3d import EVERY_N_FRAMES, STREAM_RANK
from handdata.io.atomic import write_atomic
from handdata.io.errors import HanddataError

SIDE_ORDER = ("left", "right")  # decode_hand_crop_params' order (dataset.py:92-93): the GT's order in a frame
MEMBER = "result_pose_hot3d.json"
MAX_TRANSLATION_M = 20.0  # a wrist farther from the world origin than this is in another unit


def entries(dataset) -> list[tuple[str, int, str]]:
    """(clip, frame, side) of every ground-truth entry, in the scorer's order."""
    from handdata.dataset.open import Dataset

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    if data.manifest.source.dataset != "hot3d":
        raise HanddataError(data.path, None, f"a {data.manifest['source']['dataset']} dataset, not HOT3D")
    out = []
    for row in data.to_table(columns=["sequence", "frame", "meta"]).to_pylist():
        if row["frame"] % EVERY_N_FRAMES == 0 and row["meta"]:
            listed = json.loads(row["meta"]).get("hot3d_entry")
            if listed is not None:
                out += [(row["sequence"], row["frame"], side) for side in SIDE_ORDER if side in listed]
    return sorted(out, key=lambda e: (e[0], e[1], SIDE_ORDER.index(e[2])))


def write(dataset, predictions: str | Path, out: str | Path) -> tuple[Path, int, int]:
    """The submission for `dataset`'s entries: (file, entries, clips)."""
    out = Path(out)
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
    if out.name.endswith(".tar.gz"):
        write_atomic(out, lambda f: _tar(f, text))
    else:
        write_atomic(out, text)
    return out, len(items), len({i["sequence_name"] for i in items})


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
            if theta is None or wrist is None:
                continue
            problem = _pose_problem(theta, wrist)
            if problem:
                raise HanddataError(path, f"{row['sample_id']} {side}", problem)
            rank = STREAM_RANK.get(stream, 9)
            key = (clip, frame, side)
            if key not in best or rank < best[key][0]:
                best[key] = (rank, ([float(v) for v in theta], [float(v) for v in wrist]))
    return {k: v for k, (_, v) in best.items()}


def _pose_problem(theta: Any, wrist: Any) -> str | None:
    try:
        theta, wrist = np.asarray(theta, dtype=np.float64), np.asarray(wrist, dtype=np.float64)
    except (TypeError, ValueError):
        return "mano_theta and wrist_xform must be lists of numbers"
    if theta.shape != (15,) or wrist.shape != (6,):
        return f"mano_theta has shape {theta.shape} (15: MANO's PCA coefficients), wrist_xform {wrist.shape} (6)"
    if not (np.isfinite(theta).all() and np.isfinite(wrist).all()):
        return "NaN or infinite values"
    if np.abs(wrist[3:]).max() > MAX_TRANSLATION_M:
        return f"wrist translation {wrist[3:].round(1).tolist()}: more than {MAX_TRANSLATION_M} m (millimetres?)"
    if np.linalg.norm(wrist[:3]) > 2 * np.pi + 1e-6:
        return f"wrist rotation of {np.linalg.norm(wrist[:3]):.1f} rad: not an axis-angle (degrees?)"
    return None


def check(file: Path, dataset=None) -> tuple[list[str], list[str]]:
    """(problems, facts) of a pose-track submission (.json, or the .tar.gz holding result_pose_hot3d.json)."""
    value = _load(file)
    problems, facts = [], []
    if not isinstance(value, list):
        return [f"{file}: expected a JSON list of entries"], facts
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
        if not isinstance(item["frame_id"], int) or item["hand_side"] not in (0, 1):
            problems.append(f"{where}: frame_id must be an integer and hand_side 0 (left) or 1 (right)")
            continue
        problem = _pose_problem(item["mano_theta"], item["wrist_xform"])
        if problem:
            problems.append(f"{where} ({item['sequence_name']} frame {item['frame_id']}): {problem}")
        if item["frame_id"] % EVERY_N_FRAMES:
            problems.append(f"{where}: frame {item['frame_id']} is not scored (every 10th frame only; the README "
                            "asks for only the frames evaluated)")
        by_clip.setdefault(str(item["sequence_name"]), []).append((item["frame_id"], SIDE_ORDER[item["hand_side"]]))
    facts.append(f"{len(value)} entries over {len(by_clip)} clips")
    if dataset is not None:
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
    return problems, facts


def _load(file: Path) -> Any:
    from handdata.io.jsonfiles import parse, read_json

    if file.name.endswith(".tar.gz") or file.suffix == ".tar":
        try:
            with tarfile.open(file) as tar:
                member = next((m for m in tar.getmembers() if Path(m.name).name == MEMBER and m.isfile()), None)
                if member is None:
                    raise HanddataError(file, None, f"holds no {MEMBER} (the scorer skips it: no HOT3D score)")
                if member.size > 1 << 30:
                    raise HanddataError(file, MEMBER, "larger than 1 GB")
                text = tar.extractfile(member).read()
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise HanddataError(file, None, f"not a readable tar ({exc})") from None
        return parse(text, file, MEMBER)
    return read_json(file)
