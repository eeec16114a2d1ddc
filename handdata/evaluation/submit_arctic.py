"""ARCTIC's leaderboard zip (the motion reconstruction tasks), and its check (zc-alexfan/arctic@49f3eb4b7f).

The zip holds the folder scripts_method/extract_predicts.py writes (src/extraction/interface.py:169-244):
`<task>/eval/<sid>_<seq>_<view>/preds/pred.mano.{pose,beta,cam_t}.{r,l}.pt`, `pred.object.{rot,cam_t,radian}.pt`,
`meta_info/meta_info.imgname.pt`, one torch.save per key, float tensors in float16 (interface.py:205-209), frames
sorted by image name (:233-244). The predictions give per frame `{side}_mano_pose` (48, axis-angle, camera
frame, flat_hand_mean False; written as 16 rotation matrices), `{side}_mano_shape` (10), `{side}_cam_t` (3),
`object_rot` (3), `object_cam_t` (3), `object_radian` (1).

The scorer takes `meta_info.*` from its own GT folder and only `pred.*` from the zip (interface.py:24-31,
153-160), trims every `pred.*` tensor to its GT frame count and asserts each GT image is of the folder's
sequence and view (:35-48): so every frame of each sequence-view must be there, once, in image-name order, and a
shorter tensor fails. The writer refuses predictions that do not give every frame exactly once; the check, given
the dataset, compares each folder's image names and tensor lengths with the dataset's frames.
"""

from __future__ import annotations

import io
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa

from handdata.core.schema import SIDES
from handdata.evaluation.submit import SubmitSummary, WriteChecked, open_dataset
from handdata.io.errors import HanddataError, first_line

COLUMNS = {f"{s}_{c}": d for s in SIDES for c, d in (("mano_pose", 48), ("mano_shape", 10), ("cam_t", 3))}
COLUMNS.update({"object_rot": 3, "object_cam_t": 3, "object_radian": 1})
SHAPES = {"pred.mano.pose": (16, 3, 3), "pred.mano.beta": (10,), "pred.mano.cam_t": (3,), "pred.object.rot": (3,),
          "pred.object.cam_t": (3,), "pred.object.radian": ()}  # docs/leaderboard_format.md:55-63
IMGNAME = "meta_info/meta_info.imgname.pt"
MEMBERS = {IMGNAME} | {f"preds/pred.mano.{k}.{s}.pt" for k in ("pose", "beta", "cam_t") for s in "rl"} | \
    {f"preds/pred.object.{k}.pt" for k in ("rot", "cam_t", "radian")}
IMAGE_PREFIX = "./data/arctic_data/data/"  # meta_info.imgname's form (docs/leaderboard_format.md:65-68)
FLOAT16_MAX = 65504.0  # the largest finite float16: the leaderboard's files store float16
MAX_MEMBER_BYTES = 1 << 26  # 64 MB: a sequence's largest tensor (pose, 288 bytes a frame) is far smaller


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    from handdata.core.extras import require
    from handdata.evaluation.predictions import read_predictions

    torch = require("torch", "handdata submit arctic (the leaderboard's .pt files)")
    data = open_dataset(dataset, "arctic")
    table = predictions if isinstance(predictions, pa.Table) else read_predictions(predictions)
    source = "<table>" if isinstance(predictions, pa.Table) else str(predictions)
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing or "sample_id" not in table.column_names:
        raise HanddataError(source, None, f"ARCTIC's leaderboard takes MANO and object parameters: no column "
                            f"{', '.join(missing or ['sample_id'])} (see handdata.evaluation.submit_arctic)")
    converted = data.metadata.source  # the converter's options: --protocol, --split
    task = f"pose_{converted.protocol}_{converted.split}"
    folders = frames_by_folder(data)
    ids = table.column("sample_id").to_pylist()
    where = {sample: (folder, name) for folder, frames in folders.items() for name, sample in frames}
    _every_frame_once(ids, where, source)
    values = {c: _values(table, c, d, source, ids) for c, d in COLUMNS.items()}
    pose = {side: _rotation_matrices(values[f"{side}_mano_pose"].reshape(-1, 16, 3)) for side in SIDES}
    for side, matrices in pose.items():
        bad = ~np.isfinite(matrices).all((1, 2, 3))
        if bad.any():
            raise HanddataError(source, f"sample_id {ids[int(np.argmax(bad))]}", f"{side}_mano_pose: not a rotation "
                                "(an axis-angle too large to turn into a matrix)")
    row_of = {sample: k for k, sample in enumerate(ids)}
    write_checked(lambda f: _zip(f, task, folders, row_of, values, pose, torch))
    return SubmitSummary("arctic", out, 2 * len(ids), len(ids), [f"task {task}, {len(folders)} sequence-views: "
                                                                 "upload the zip on the leaderboard"])


def frames_by_folder(data) -> dict[str, list[tuple[str, str]]]:
    """<sid>_<seq>_<view> -> its frames as (imgname, sample_id), sorted by imgname (interface.py:233-244)."""
    folders: dict[str, list[tuple[str, str]]] = {}
    for batch in data.iter_batches(["sample_id", "sequence", "camera", "image"]):
        paths = batch.column("image").field("path").to_pylist()
        for sample, sequence, camera, path in zip(batch.column("sample_id").to_pylist(),
                                                  batch.column("sequence").to_pylist(),
                                                  batch.column("camera").to_pylist(), paths):
            sid, seq = sequence.split("/")
            folders.setdefault(f"{sid}_{seq}_{camera}", []).append((IMAGE_PREFIX + path, sample))
    return {folder: sorted(frames) for folder, frames in sorted(folders.items())}


def _every_frame_once(ids: list, where: dict, source: str) -> None:
    seen: set = set()
    for sample in ids:
        if sample not in where:
            raise HanddataError(source, f"sample_id {sample}", "not in the dataset")
        if sample in seen:
            raise HanddataError(source, f"sample_id {sample}", "predicted more than once: the leaderboard reads "
                                "one value per frame, by position")
        seen.add(sample)
    if len(seen) < len(where):
        first = next(s for s in where if s not in seen)
        raise HanddataError(source, f"sample_id {first}", f"no prediction: the predictions give {len(seen)} of the "
                            f"dataset's {len(where)} frames, and the leaderboard scores every frame of each "
                            "sequence (a shorter tensor fails its trimming, interface.py:35-40)")


def _values(table: pa.Table, column: str, width: int, source: str, ids: list) -> np.ndarray:
    """(n, width) float64 of a column, every value finite and within float16's range."""
    values = table.column(column).to_pylist()
    try:
        array = np.array([np.asarray(v, np.float64).reshape(-1) if v is not None else np.full(0, np.nan)
                          for v in values])
    except (TypeError, ValueError, OverflowError):
        array = None
    if array is None or array.shape != (len(ids), width):
        bad = next((k for k, v in enumerate(values) if v is None or np.size(v) != width), 0)
        raise HanddataError(source, f"sample_id {ids[bad]}", f"{column}: expected {width} numbers")
    bad = ~(np.abs(array) <= FLOAT16_MAX).all(1)  # NaN, infinite, or beyond float16
    if bad.any() and not column.endswith("mano_pose"):  # the pose is written as rotation matrices
        raise HanddataError(source, f"sample_id {ids[int(np.argmax(bad))]}", f"{column}: not finite or beyond "
                            f"{FLOAT16_MAX:g}, the largest float16 (the leaderboard's files store float16)")
    if not np.isfinite(array).all():
        bad = ~np.isfinite(array).all(1)
        raise HanddataError(source, f"sample_id {ids[int(np.argmax(bad))]}", f"{column}: not finite")
    return array


def _zip(f, task: str, folders: dict, row_of: dict, values: dict, pose: dict, torch) -> None:
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as archive:
        for folder, frames in folders.items():
            rows = [row_of[sample] for _, sample in frames]
            tensors = {IMGNAME: [name for name, _ in frames]}
            for s, side in (("r", "right"), ("l", "left")):
                tensors[f"preds/pred.mano.pose.{s}.pt"] = torch.from_numpy(pose[side][rows]).half()
                tensors[f"preds/pred.mano.beta.{s}.pt"] = torch.from_numpy(values[f"{side}_mano_shape"][rows]).half()
                tensors[f"preds/pred.mano.cam_t.{s}.pt"] = torch.from_numpy(values[f"{side}_cam_t"][rows]).half()
            tensors["preds/pred.object.rot.pt"] = torch.from_numpy(values["object_rot"][rows]).half()
            tensors["preds/pred.object.cam_t.pt"] = torch.from_numpy(values["object_cam_t"][rows]).half()
            tensors["preds/pred.object.radian.pt"] = torch.from_numpy(values["object_radian"][rows][:, 0]).half()
            for name, tensor in tensors.items():
                with archive.open(f"{task}/eval/{folder}/{name}", "w") as member:
                    torch.save(tensor, member)


def _rotation_matrices(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues), float32."""
    with np.errstate(over="ignore", invalid="ignore"):
        theta = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
        axis = axis_angle / np.where(theta > 0, theta, 1)
        x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
        zero = np.zeros_like(x)
        k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(axis.shape[:-1] + (3, 3))
        t = theta[..., None]
        return (np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)).astype(np.float32)


# ----------------------------------------------------------------------------------------------- checking


def check(file: Path, dataset, offset: bool | None = None) -> tuple[list[str], list[str]]:
    from handdata.core.extras import require

    torch = require("torch", "handdata submit --check of an ARCTIC zip")
    problems, facts = [], []
    try:
        archive = zipfile.ZipFile(file)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        raise HanddataError(file, None, f"not a readable zip file ({first_line(exc)})") from None
    with archive:
        folders: dict[str, set[str]] = {}
        for name in archive.namelist():
            parts = name.split("/")
            if len(parts) == 5 and parts[1] == "eval" and name.endswith(".pt"):
                folders.setdefault("/".join(parts[:3]), set()).add(parts[3] + "/" + parts[4])
        if not folders:
            problems.append("no <task>/eval/<sid>_<seq>_<view>/ folders at the zip's root")
        lengths = {}
        for folder, members in sorted(folders.items()):
            if MEMBERS - members:
                problems.append(f"{folder}: missing {', '.join(sorted(MEMBERS - members))} (the server fails without "
                                "them, arctic issue #65)")
                continue
            names, found = _folder(archive, folder, torch)
            problems += found
            lengths[folder] = names
        facts.append(f"{len(folders)} sequence-views")
    if dataset is not None:
        problems += _coverage(lengths, dataset)
        facts.append(f"frames checked against {dataset.path}")
    return problems, facts


def _folder(archive: zipfile.ZipFile, folder: str, torch) -> tuple[list | None, list[str]]:
    """(the folder's image names, or None when unreadable; its problems)."""
    problems = []
    names = _load(archive, f"{folder}/{IMGNAME}", torch)
    if isinstance(names, str):
        return None, [names]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return None, [f"{folder}/{IMGNAME}: expected a list of image names, got {type(names).__name__}"]
    if names != sorted(names):
        problems.append(f"{folder}: frames are not sorted by image name")
    for member in sorted(MEMBERS - {IMGNAME}):
        tensor = _load(archive, f"{folder}/{member}", torch)
        if isinstance(tensor, str):
            problems.append(tensor)
            continue
        if not isinstance(tensor, torch.Tensor):
            problems.append(f"{folder}/{member}: expected a tensor, got {type(tensor).__name__}")
            continue
        key = ".".join(member.split("/")[1].split(".")[:3])  # pred.mano.pose.r.pt -> pred.mano.pose
        if tensor.dtype != torch.float16:
            problems.append(f"{folder}/{member}: {tensor.dtype}, the official writer stores float16")
        if tuple(tensor.shape) != (len(names), *SHAPES[key]):
            problems.append(f"{folder}/{member}: shape {tuple(tensor.shape)}, expected {(len(names), *SHAPES[key])}")
        elif tensor.is_floating_point() and not torch.isfinite(tensor.float()).all():
            problems.append(f"{folder}/{member}: not finite (float16 overflow?)")
    return names, problems


def _load(archive: zipfile.ZipFile, name: str, torch):
    """A member's torch.load (weights only: no code runs), or the problem that stops it."""
    info = archive.getinfo(name)
    if info.file_size > MAX_MEMBER_BYTES:
        return f"{name}: {info.file_size} bytes, more than {MAX_MEMBER_BYTES >> 20} MB: not a sequence's tensor"
    try:
        data = archive.read(info)
    except RuntimeError as exc:  # zipfile's "is encrypted, password required"
        return f"{name}: unreadable ({first_line(exc)})"
    except (zipfile.BadZipFile, zlib.error, NotImplementedError, EOFError, OSError) as exc:
        return f"{name}: unreadable ({first_line(exc)})"
    try:
        with warnings.catch_warnings():  # its warnings on foreign pickles (protocol 4, ...): the problem says it
            warnings.simplefilter("ignore")
            return torch.load(io.BytesIO(data), weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load's errors on foreign bytes have no common base
        return f"{name}: not a file torch.load reads as tensors ({type(exc).__name__}: {first_line(exc, 100)})"


def _coverage(names: dict[str, list | None], data) -> list[str]:
    """Each sequence-view of the dataset there, with its frames in order; nothing else."""
    converted = data.metadata.source  # the converter's options: --protocol, --split
    task = f"pose_{converted.protocol}_{converted.split}"
    expected = {f"{task}/eval/{folder}": [n for n, _ in frames] for folder, frames in frames_by_folder(data).items()}
    problems = []
    for folder in sorted(set(expected) - set(names)):
        problems.append(f"{folder}: missing (the dataset has {len(expected[folder])} frames there)")
    for folder, found in sorted(names.items()):
        if folder not in expected:
            problems.append(f"{folder}: not a sequence-view of this dataset ({task})")
        elif found is not None and found != expected[folder]:
            problems.append(f"{folder}: {len(found)} frames, not the dataset's {len(expected[folder])} in image-name "
                            "order (the leaderboard compares them by position with its own)")
    return problems
