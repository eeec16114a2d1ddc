"""`handdata submit`: predictions written as the file a benchmark's own scorer or server takes, and checked first.

- egoexo4d: `{take_uid: {frame: {"right_hand_3d": 21 x 3, "left_hand_3d": ...}}}` (EGO4D/ego-exo4d-egopose
  handpose/evaluation/README.md:9-21), metres, the Aria camera frame, OpenPose joint order; every GT hand the
  scorer reads is in it (evaluate.py:103-108 raises without one); `offset=True` writes wrist-relative joints for
  `evaluate.py --offset` (the scorer adds the GT wrist back), else absolute ones (run it without --offset).
- assemblyhands: HANDS23's `{"annotations": {seq: {"%06d" frame: {"world_coord": 42 x 3}}}}` (ut-vision/
  HANDS2023-AssemblyHands challenge_submit.py:14-32): world millimetres, right hand joints 0-20, left 21-41 in
  AssemblyHands' order; a frame's hands come from its cameras' predictions, each mapped to the world with its
  frame's extrinsics and averaged over the cameras that predict it ("merge them by ensemble", README); zeros for a
  hand no camera predicts (README: "fill in 0s").
- arctic: the leaderboard's folder as scripts_method/extract_predicts.py writes it and zips it (src/extraction/
  interface.py:169-244): `<task>/eval/<sid>_<seq>_<view>/preds/pred.mano.{pose,beta,cam_t}.{r,l}.pt`,
  `pred.object.{rot,cam_t,radian}.pt`, `meta_info/meta_info.imgname.pt`, float tensors in float16, frames sorted by
  image name; from predictions with the columns `{side}_mano_pose` (48, axis-angle, camera frame, flat_hand_mean
  False), `{side}_mano_shape` (10), `{side}_cam_t` (3), `object_rot` (3), `object_cam_t` (3), `object_radian`.
- hot3d: the hand tracking challenge's pose track (`submit_hot3d`): MANO thetas and wrists of every ground-truth
  hand, in the scorer's order.
- dexycb, ho3d: DexYCB's HPE result .txt and HO-3D's pred.json (`submit_joints`).
`check(file)` reads a file back and says what the scorer would refuse or misread: structure, shapes, finite
numbers, units (hand sizes), joint order (bone lengths), and, given the dataset, every hand the scorer needs.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from handdata.io.atomic import write_atomic, write_json_atomic
from handdata.io.errors import HanddataError
from handdata.evaluation.inputs import batches
from handdata.core.joints import (ASSEMBLYHANDS42_SIDES, MANO21_TO_ASSEMBLYHANDS21, MANO21_TO_OPENPOSE21, OPENPOSE21_NAMES,
                                   parents)
from handdata.core.schema import SIDES, given

BENCHMARKS = ("egoexo4d", "assemblyhands", "arctic", "hot3d", "dexycb", "ho3d")
HAND_SIZE_M = (0.04, 0.4)  # the extent of a human hand's joints, metres: outside it, another unit
ARCTIC_COLUMNS = {f"{s}_{c}": d for s in SIDES for c, d in (("mano_pose", 48), ("mano_shape", 10), ("cam_t", 3))}
ARCTIC_COLUMNS.update({"object_rot": 3, "object_cam_t": 3, "object_radian": 1})


@dataclass
class SubmitSummary:
    benchmark: str
    out: Path
    hands: int
    frames: int
    notes: list[str] = field(default_factory=list)


@dataclass
class CheckReport:
    benchmark: str
    file: Path
    problems: list[str]
    facts: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def submit(benchmark: str, dataset, predictions, out: str | Path, offset: bool = False) -> SubmitSummary:
    from handdata.evaluation import open_inputs

    if benchmark not in BENCHMARKS:
        raise HanddataError(None, None, f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    out = Path(out)
    if benchmark == "arctic":
        return _arctic(dataset, predictions, out)
    if benchmark == "hot3d":
        from handdata.evaluation import submit_hot3d

        path, count, clips = submit_hot3d.write(dataset, predictions, out)
        return SubmitSummary("hot3d", path, count, clips, ["the pose track's result_pose_hot3d.json: MANO "
                                                           "thetas and wrists of every ground-truth hand, in order"])
    data, pred = open_inputs(dataset, predictions)
    if benchmark in ("dexycb", "ho3d"):
        try:
            return _joints_file(benchmark, data, pred, out)
        finally:
            pred.close()
    if "3d" not in pred.kinds:
        raise HanddataError(pred.source, None, f"{benchmark} scores 3D joints: the predictions have no "
                            "{right,left}_joints_3d")
    try:
        return (_egoexo4d if benchmark == "egoexo4d" else _assemblyhands)(data, pred, out, offset)
    finally:
        pred.close()


def _joints_file(benchmark: str, data, pred, out: Path) -> SubmitSummary:
    from handdata.evaluation import submit_joints

    if "3d" not in pred.kinds:
        raise HanddataError(pred.source, None, f"{benchmark} scores 3D joints: the predictions have no "
                            "{right,left}_joints_3d")
    if data.manifest["source"]["dataset"] != benchmark:
        raise HanddataError(data.path, None, f"is a {data.manifest['source']['dataset']} dataset, not {benchmark}")
    if benchmark == "dexycb":
        lines, labelled = submit_joints.write_dexycb(data, pred, out)
        return SubmitSummary("dexycb", out, lines, lines, [f"{labelled} labelled samples; score with the toolkit's "
                                                           "examples/evaluate_hpe.py --res_file"])
    entries, _ = submit_joints.write_ho3d(data, pred, out)
    return SubmitSummary("ho3d", out, entries, entries, ["OpenGL metres in evaluation.txt's order; zip -j pred.zip "
                                                         "pred.json for Codalab, or eval.py with the released GT"])


def _egoexo4d(data, pred, out: Path, offset: bool) -> SubmitSummary:
    result: dict[str, dict[str, dict]] = {}
    hands = 0
    for batch in batches(data, pred):
        for side in SIDES:
            hand = batch.hands[side]
            needed = hand.present & np.isfinite(hand.joints_3d[:, 0]).all(1)  # the scorer's "non-empty hand_3d"
            joints = batch.pred[(side, "3d")]
            have = np.isfinite(joints).all((1, 2))
            missing = needed & ~have
            if missing.any():
                i = int(np.argmax(missing))
                meta = batch.meta_of(i)
                raise HanddataError(pred.source, f"take {meta.get('take_uid')} frame {int(batch.frame[i])} {side} hand",
                                    "no prediction: Ego-Exo4D's evaluate.py scores every annotated hand and raises "
                                    "without one (evaluate.py:103-108)")
            for i in np.flatnonzero(have):
                meta = batch.meta_of(i)
                take = meta.get("take_uid")
                if take is None:
                    raise HanddataError(data.path, batch.sample_id[i], "no take_uid in meta: not an Ego-Exo4D dataset")
                value = joints[i] - joints[i, 0] if offset else joints[i]
                result.setdefault(take, {}).setdefault(str(int(batch.frame[i])), {})[f"{side}_hand_3d"] = \
                    value[MANO21_TO_OPENPOSE21].round(7).tolist()  # 0.1 µm
                hands += 1
    write_json_atomic(out, result, indent=None)
    frames = sum(len(f) for f in result.values())
    note = ("wrist-relative joints: score with evaluate.py --offset" if offset else
            "absolute camera-frame joints: score with evaluate.py without --offset")
    return SubmitSummary("egoexo4d", out, hands, frames, [note])


def _assemblyhands(data, pred, out: Path, offset: bool) -> SubmitSummary:
    sums: dict[tuple[str, int], np.ndarray] = {}
    counts: dict[tuple[str, int], np.ndarray] = {}
    for batch in batches(data, pred):
        for i in range(len(batch)):
            key = (str(batch.groups["sequence"][i]), int(batch.frame[i]))
            sums.setdefault(key, np.zeros((42, 3)))
            counts.setdefault(key, np.zeros(2))
            extrinsics = None
            for k, side in enumerate(SIDES):
                joints = batch.pred[(side, "3d")][i]
                if not np.isfinite(joints).all():
                    continue
                if extrinsics is None:
                    extrinsics = np.asarray(batch.meta_of(i).get("extrinsics_mm"), np.float64)
                    if extrinsics.shape != (3, 4):
                        raise HanddataError(data.path, batch.sample_id[i], "no 3x4 extrinsics_mm in meta: not an "
                                            "AssemblyHands dataset converted by handdata")
                rotation, translation = extrinsics[:, :3], extrinsics[:, 3]
                world = (joints * 1000.0 - translation) @ rotation  # camera (m) -> world (mm): R^T (x - t)
                sums[key][ASSEMBLYHANDS42_SIDES[side]] += world[MANO21_TO_ASSEMBLYHANDS21]
                counts[key][k] += 1
    annotations: dict[str, dict[str, dict]] = {}
    hands = 0
    for (seq, frame), total in sorted(sums.items()):
        n = np.repeat(counts[(seq, frame)], 21)[:, None]
        mean = np.where(n > 0, total / np.maximum(n, 1), 0.0)
        hands += int((counts[(seq, frame)] > 0).sum())
        annotations.setdefault(seq, {})[f"{frame:06d}"] = {"world_coord": mean.round(4).tolist()}
    write_json_atomic(out, {"annotations": annotations}, indent=None)
    frames = sum(len(f) for f in annotations.values())
    return SubmitSummary("assemblyhands", out, hands, frames,
                         ["world mm, right 0-20 and left 21-41 in AssemblyHands' order; zip it for the server"])


def _arctic(dataset, predictions, out: Path) -> SubmitSummary:
    from handdata.core.extras import require

    torch = require("torch", "handdata submit arctic (the leaderboard's .pt files)")
    from handdata.dataset.open import Dataset
    from handdata.evaluation.predictions import read_predictions

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    table = predictions if isinstance(predictions, pa.Table) else read_predictions(predictions)
    missing = [c for c in ARCTIC_COLUMNS if c not in table.column_names]
    if missing:
        raise HanddataError(str(predictions), None, f"ARCTIC's leaderboard takes MANO and object parameters: no column "
                            f"{', '.join(missing)} (see handdata.evaluation.submit)")
    source = data.manifest["source"]
    task = f"pose_{source['options']['protocol']}_{source['options']['split']}"
    rows = data.to_table(columns=["sample_id", "sequence", "camera", "image"]).to_pylist()
    by_id = {r["sample_id"]: r for r in rows}
    ids = table.column("sample_id").to_pylist()
    unknown = [i for i in ids if i not in by_id]
    if unknown:
        raise HanddataError(str(predictions), f"sample_id {unknown[0]}", f"not in the dataset ({len(unknown)} unknown)")
    values = {c: np.asarray(table.column(c).to_pylist(), np.float64).reshape(len(ids), -1) for c in ARCTIC_COLUMNS}
    for name, array in values.items():
        if not np.isfinite(array).all():
            raise HanddataError(str(predictions), name, "not finite: the leaderboard takes every frame's parameters")
    groups: dict[str, list[int]] = {}
    for k, sample in enumerate(ids):
        row = by_id[sample]
        sid, seq = row["sequence"].split("/")
        groups.setdefault(f"{sid}_{seq}_{row['camera']}", []).append(k)
    write_atomic(out, lambda f: _write_arctic_zip(f, groups, by_id, ids, values, task, torch))
    return SubmitSummary("arctic", out, 2 * len(ids), len(ids), [f"task {task}: upload the zip on the leaderboard"])


def _write_arctic_zip(f, groups: dict, by_id: dict, ids: list, values: dict, task: str, torch) -> None:
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as archive:
        for folder, members in sorted(groups.items()):
            names = [f"./data/arctic_data/data/{by_id[ids[k]]['image']['path']}" for k in members]
            order = np.argsort(names)  # std_interface sorts by image name
            members = [members[k] for k in order]
            base = f"{task}/eval/{folder}"
            tensors = {"meta_info/meta_info.imgname": [names[k] for k in order]}
            for s, side in (("r", "right"), ("l", "left")):
                pose = values[f"{side}_mano_pose"][members].reshape(-1, 16, 3)
                tensors[f"preds/pred.mano.pose.{s}"] = torch.from_numpy(_rotation_matrices(pose)).half()
                tensors[f"preds/pred.mano.beta.{s}"] = torch.from_numpy(values[f"{side}_mano_shape"][members]).float().half()
                tensors[f"preds/pred.mano.cam_t.{s}"] = torch.from_numpy(values[f"{side}_cam_t"][members]).float().half()
            tensors["preds/pred.object.rot"] = torch.from_numpy(values["object_rot"][members]).float().half()
            tensors["preds/pred.object.cam_t"] = torch.from_numpy(values["object_cam_t"][members]).float().half()
            tensors["preds/pred.object.radian"] = torch.from_numpy(values["object_radian"][members][:, 0]).float().half()
            for name, tensor in tensors.items():
                with archive.open(f"{base}/{name}.pt", "w") as member:
                    torch.save(tensor, member)


def _rotation_matrices(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues), float32."""
    theta = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / np.where(theta > 0, theta, 1)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(axis.shape[:-1] + (3, 3))
    t = theta[..., None]
    return (np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)).astype(np.float32)


# ----------------------------------------------------------------------------------------------- checking


def check(file: str | Path, benchmark: str | None = None, dataset=None, offset: bool | None = None) -> CheckReport:
    """What a scorer would refuse or misread in `file` (see the module docstring)."""
    file = Path(file)
    if not file.is_file():
        raise HanddataError(file, None, "no such file")
    benchmark = benchmark or ("arctic" if file.suffix == ".zip" else "hot3d" if file.name.endswith(".tar.gz")
                              else "dexycb" if file.suffix == ".txt" else _guess(file))
    if benchmark in ("dexycb", "ho3d"):
        from handdata.evaluation import submit_joints

        problems, facts = (submit_joints.check_dexycb if benchmark == "dexycb" else submit_joints.check_ho3d)(
            file, dataset)
        return CheckReport(benchmark, file, problems, facts)
    if benchmark == "egoexo4d":
        return _check_egoexo4d(file, dataset, offset)
    if benchmark == "assemblyhands":
        return _check_assemblyhands(file, dataset)
    if benchmark == "arctic":
        return _check_arctic(file, dataset)
    if benchmark == "hot3d":
        from handdata.evaluation import submit_hot3d

        problems, facts = submit_hot3d.check(file, dataset)
        return CheckReport("hot3d", file, problems, facts)
    raise HanddataError(file, None, f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")


def _load_json(file: Path) -> Any:
    from handdata.io.jsonfiles import read_json

    return read_json(file)


def _guess(file: Path) -> str:
    value = _load_json(file)
    if isinstance(value, dict) and set(value) == {"annotations"}:
        return "assemblyhands"
    if isinstance(value, list):
        return "ho3d" if len(value) == 2 and all(isinstance(v, list) for v in value) else "hot3d"
    return "egoexo4d"


def _hand_problems(where: str, joints: Any, order_names: tuple[str, ...], size_m: tuple[float, float],
                   unit: float = 1.0) -> list[str]:
    array = np.asarray(joints, dtype=np.float64) if isinstance(joints, list) else None
    if array is None or array.shape != (len(order_names), 3):
        return [f"{where}: expected {len(order_names)} x 3 numbers, got {np.shape(joints) if array is not None else type(joints).__name__}"]
    if not np.isfinite(array).all():
        return [f"{where}: not finite"]
    extent = np.ptp(array, 0).max() / unit
    if not size_m[0] <= extent <= size_m[1]:
        return [f"{where}: the hand spans {extent:.3g} m: another unit? (metres expected)"]
    return []


def _order_score(hands: list[np.ndarray], parents_a: np.ndarray, parents_b: np.ndarray) -> tuple[float, float]:
    """The mean bone-length sum of the hands read with each skeleton: the right order gives the shorter one."""
    def total(parents):
        return float(np.mean([np.linalg.norm(h[1:] - h[parents[1:]], axis=1).sum() for h in hands]))
    return total(parents_a), total(parents_b)


OPENPOSE_PARENTS = parents("openpose21")


def _check_egoexo4d(file: Path, dataset, offset: bool | None) -> CheckReport:
    value = _load_json(file)
    problems, facts, hands = [], [], []
    if not isinstance(value, dict):
        return CheckReport("egoexo4d", file, ["expected {take_uid: {frame: {right_hand_3d, left_hand_3d}}}"], [])
    for take, frames in value.items():
        if not isinstance(frames, dict):
            problems.append(f"take {take}: expected {{frame: {{...}}}}")
            continue
        for frame, entry in frames.items():
            if not isinstance(entry, dict) or not set(entry) & {"right_hand_3d", "left_hand_3d"}:
                problems.append(f"take {take} frame {frame}: expected right_hand_3d and/or left_hand_3d")
                continue
            for key, joints in entry.items():
                found = _hand_problems(f"take {take} frame {frame} {key}", joints, OPENPOSE21_NAMES, HAND_SIZE_M)
                problems += found
                if not found:
                    hands.append(np.asarray(joints, np.float64))
    if hands:
        wrists = np.array([h[0] for h in hands])
        relative = bool(np.abs(wrists).max() < 1e-6)
        facts.append(f"{len(hands)} hands; joints are {'wrist-relative (evaluate.py --offset)' if relative else 'absolute (evaluate.py without --offset)'}")
        if offset is not None and offset != relative:
            problems.append("the joints are " + ("wrist-relative" if relative else "absolute") + " but the check was "
                            "asked for " + ("--offset" if offset else "absolute joints"))
        # read with the right skeleton, a hand's bones are shortest: OpenPose's, or mano21's (written unreordered)
        openpose_sum, mano_sum = _order_score(hands[:200], OPENPOSE_PARENTS, parents("mano21"))
        if openpose_sum > mano_sum:
            problems.append("the joints look like mano21 order, not OpenPose (wrist, thumb 1-4, index 1-4, ...): "
                            "their bones are shorter read that way")
    if dataset is not None:
        problems += _egoexo4d_coverage(value, dataset)
        facts.append("coverage checked against " + str(dataset))
    else:
        facts.append("coverage not checked (give the dataset)")
    return CheckReport("egoexo4d", file, problems, facts)


def _egoexo4d_coverage(value: dict, dataset) -> list[str]:
    from handdata.dataset.open import Dataset

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    columns = ["sample_id", "frame", "meta"] + [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_3d")]
    for table in data.iter_batches(columns):
        metas = table.column("meta").to_pylist()
        frames = table.column("frame").to_pylist()
        needed = {side: [bool(p) and h for p, h in zip(table.column(f"{side}_valid").to_pylist(),
                                                        given(table.column(f"{side}_joints_3d")).tolist())]
                  for side in SIDES}
        for i in range(table.num_rows):  # frame by frame, right then left: the order evaluate.py reads them in
            for side in SIDES:
                if needed[side][i]:
                    take = json.loads(metas[i]).get("take_uid")
                    entry = value.get(take, {}).get(str(frames[i]), {})
                    if f"{side}_hand_3d" not in entry:
                        return [f"take {take} frame {frames[i]} {side} hand: missing (evaluate.py would raise here; "
                                "the first missing one)"]
    return []


def _check_assemblyhands(file: Path, dataset) -> CheckReport:
    value = _load_json(file)
    problems, facts = [], []
    annotations = value.get("annotations") if isinstance(value, dict) else None
    if not isinstance(annotations, dict):
        return CheckReport("assemblyhands", file, ['expected {"annotations": {seq: {frame: {"world_coord": 42 x 3}}}}'], [])
    n = 0
    for seq, frames in annotations.items():
        for frame, entry in (frames or {}).items():
            coords = entry.get("world_coord") if isinstance(entry, dict) else None
            array = np.asarray(coords, np.float64) if isinstance(coords, list) else None
            if array is None or array.shape != (42, 3) or not np.isfinite(array).all():
                problems.append(f"{seq} {frame}: world_coord must be 42 x 3 finite numbers (mm)")
                continue
            n += 1
            for side in SIDES:
                hand = array[ASSEMBLYHANDS42_SIDES[side]]
                if hand.any():
                    extent = np.ptp(hand, 0).max() / 1000.0
                    if not HAND_SIZE_M[0] <= extent <= HAND_SIZE_M[1]:
                        problems.append(f"{seq} {frame} {side}: the hand spans {extent:.3g} m: world millimetres "
                                        "expected")
    facts.append(f"{n} frames")
    if dataset is not None:
        from handdata.dataset.open import Dataset

        data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
        table = data.to_table(columns=["sequence", "frame"])
        needed = set(zip(table.column("sequence").to_pylist(), table.column("frame").to_pylist()))
        for seq, frame in sorted(needed):
            if f"{frame:06d}" not in annotations.get(seq, {}):
                problems.append(f"{seq} frame {frame:06d}: missing (the template lists every frame)")
                break
        facts.append("coverage checked against " + str(dataset))
    return CheckReport("assemblyhands", file, problems, facts)


def _check_arctic(file: Path, dataset) -> CheckReport:
    import io

    from handdata.core.extras import require

    torch = require("torch", "handdata submit --check of an ARCTIC zip")
    problems, facts = [], []
    shapes = {"pred.mano.pose": (16, 3, 3), "pred.mano.beta": (10,), "pred.mano.cam_t": (3,), "pred.object.rot": (3,),
              "pred.object.cam_t": (3,), "pred.object.radian": ()}
    try:
        archive = zipfile.ZipFile(file)
    except zipfile.BadZipFile:
        raise HanddataError(file, None, "not a zip file") from None
    with archive:
        folders: dict[str, set[str]] = {}
        for name in archive.namelist():
            parts = name.split("/")
            if len(parts) == 5 and parts[1] == "eval" and name.endswith(".pt"):
                folders.setdefault("/".join(parts[:3]), set()).add(parts[3] + "/" + parts[4])
        if not folders:
            problems.append("no <task>/eval/<sid>_<seq>_<view>/ folders at the zip's root")
        for folder, members in sorted(folders.items()):
            wanted = {"meta_info/meta_info.imgname.pt"} | {f"preds/pred.mano.{k}.{s}.pt" for k in ("pose", "beta", "cam_t")
                                                          for s in "rl"} | {f"preds/pred.object.{k}.pt" for k in
                                                                             ("rot", "cam_t", "radian")}
            if wanted - members:
                problems.append(f"{folder}: missing {', '.join(sorted(wanted - members))} (the server fails without "
                                "them, arctic issue #65)")
                continue
            names = torch.load(io.BytesIO(archive.read(f"{folder}/meta_info/meta_info.imgname.pt")), weights_only=True)
            if names != sorted(names):
                problems.append(f"{folder}: frames are not sorted by image name")
            for member in sorted(members - {"meta_info/meta_info.imgname.pt"}):
                tensor = torch.load(io.BytesIO(archive.read(f"{folder}/{member}")), weights_only=True)
                key = ".".join(member.split("/")[1].split(".")[:3])  # pred.mano.pose.r.pt -> pred.mano.pose
                if tensor.dtype != torch.float16:
                    problems.append(f"{folder}/{member}: {tensor.dtype}, the official writer stores float16")
                if tuple(tensor.shape) != (len(names), *shapes[key]):
                    problems.append(f"{folder}/{member}: shape {tuple(tensor.shape)}, expected {(len(names), *shapes[key])}")
                if not torch.isfinite(tensor.float()).all():
                    problems.append(f"{folder}/{member}: not finite (float16 overflow?)")
        facts.append(f"{len(folders)} sequence-views")
    return CheckReport("arctic", file, problems, facts)
