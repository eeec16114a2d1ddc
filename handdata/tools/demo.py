"""`handdata demo`: the whole toolkit on sample data, in one folder, with no dataset downloaded.

DIR/raw/<source>/ holds sample trees in each release's layout (handdata.samples); the demo converts every source,
adds the Hands23 layer to VISOR and Ego4D (detections generated for their images), builds EpicHands and audits it,
scores a baseline with `handdata eval` on H2O, AssemblyHands val, Ego-Exo4D, HOT3D, EpicHands, HInt, DexYCB and HO-3D,
counts the HInt frames VISOR and Ego4D train on and the HO-3D frames DexYCB holds (`handdata overlap`), runs batches through the torch
loader (when the torch extra is installed), validates every dataset and draws a preview of each. The baseline is
the mean training hand (ARCTIC and AssemblyHands train, root-relative) placed at the ground-truth wrist; in 2D
the mean training hand in box units, placed at the wrist and scaled by the hand's box: a number anyone reproduces.
A second run reuses the samples and finds the conversions done.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.io.errors import HanddataError
from handdata.dataset.manifest import Manifest, read_manifest
from handdata.tools.preview import preview

log = logging.getLogger(__name__)
TRAIN = ("arctic_p2", "assemblyhands")  # where the baseline's mean hand comes from
EVALUATED = ("h2o", "assemblyhands_val", "egoexo4d", "hot3d", "epichands", "hint", "dexycb", "ho3d")
EVALUATED += ("interhand", "freihand")  # InterHand2.6M test, FreiHAND evaluation
OVERLAP = (("visor", "ego4d"), ("hint",))  # training sets, and the evaluation set they share frames with
OBJECT_OVERLAP = ("dexycb", "ho3d")  # two YCB-object datasets: they share objects, not frames


@dataclass
class DatasetLine:
    """A row of the demo's table, read from the dataset's manifest."""

    name: str
    path: Path
    frames: int
    hands: int
    with_3d: int
    with_mask: int
    with_grasp: int
    megabytes: float
    seconds: float
    valid: bool
    problems: list[str] = field(default_factory=list)


@dataclass
class DemoResult:
    directory: Path
    lines: list[DatasetLine]
    evaluations: dict[str, dict]
    audit_report: Path
    overlap: list  # handdata overlap of the training sets against HInt: PairResult per pair
    object_overlap: list  # handdata overlap of DexYCB against HO-3D (PairResult), and the YCB objects both hold
    loader: str  # what the torch loader step did
    previews: dict[str, Path]
    seconds: float

    @property
    def ok(self) -> bool:
        return all(line.valid for line in self.lines)


def _sources(raw: Path) -> dict:
    """name -> (converter, ROOT, options, writes the sample tree)."""
    from handdata.converters import arctic, assemblyhands, dexycb, ego4d, egoexo4d, h2o, hint, ho3d, hot3d, visor
    from handdata.samples.dexycb import write_dexycb_sample
    from handdata.samples.ho3d import write_ho3d_sample
    from handdata.samples.arctic import write_arctic_sample
    from handdata.samples.assemblyhands import write_assemblyhands_sample
    from handdata.samples.ego4d import write_ego4d_sample
    from handdata.samples.egoexo4d import write_egoexo4d_sample
    from handdata.samples.h2o import write_h2o_sample
    from handdata.samples.hint import write_hint_sample
    from handdata.samples.hot3d import write_hot3d_sample
    from handdata.samples.visor import write_visor_sample
    from handdata.converters import freihand, interhand
    from handdata.samples.freihand import write_freihand_sample
    from handdata.samples.interhand import write_interhand_sample

    arctic_root = raw / "arctic" / "arctic_data" / "data"
    return {
        "arctic_p2": ("arctic", arctic_root, arctic.Options(protocol="p2"),
                      lambda: write_arctic_sample(arctic_root, num_frames=30, protocols=("p2",),
                                                  image_sets=("cropped",))),
        "assemblyhands": ("assemblyhands", raw / "assemblyhands", assemblyhands.Options(split="train"),
                          lambda: write_assemblyhands_sample(raw / "assemblyhands", split="train")),
        "assemblyhands_val": ("assemblyhands", raw / "assemblyhands", assemblyhands.Options(split="val"),
                              lambda: write_assemblyhands_sample(raw / "assemblyhands", split="val", seed=1)),
        "visor": ("visor", raw / "visor", visor.Options(), lambda: write_visor_sample(raw / "visor")),
        "ego4d": ("ego4d", raw / "ego4d", ego4d.Options(scenarios=("Cooking",), every=1.0),
                  lambda: write_ego4d_sample(raw / "ego4d")),
        "h2o": ("h2o", raw / "h2o", h2o.Options(split="val"), lambda: write_h2o_sample(raw / "h2o")),
        "egoexo4d": ("egoexo4d", raw / "egoexo4d", egoexo4d.Options(split="val"),
                     lambda: write_egoexo4d_sample(raw / "egoexo4d")),
        "hot3d": ("hot3d", raw / "hot3d", hot3d.Options(), lambda: write_hot3d_sample(raw / "hot3d", frames=21)),
        # after VISOR and Ego4D: HInt's sample holds frames of both (the overlap step finds them)
        "hint": ("hint", raw / "hint", hint.Options(ego4d_metadata=raw / "ego4d" / "ego4d.json"),
                 lambda: write_hint_sample(raw / "hint", visor=raw / "visor", ego4d=raw / "ego4d")),
        # s0 val through one camera (41 frames), and HO-3D's evaluation split with its released ground truth
        "dexycb": ("dexycb", raw / "dexycb", dexycb.Options(split="val", cameras=dexycb.SERIALS[:1]),
                   lambda: write_dexycb_sample(raw / "dexycb", cameras=dexycb.SERIALS[:1])),
        "ho3d": ("ho3d", raw / "ho3d", ho3d.Options(split="evaluation", evaluation_xyz=raw / "ho3d" / "evaluation_xyz.json"),
                 lambda: write_ho3d_sample(raw / "ho3d")),
        "interhand": ("interhand", raw / "interhand", interhand.Options(split="test"),
                      lambda: write_interhand_sample(raw / "interhand", "test", frames_per_sequence=2)),
        "freihand": ("freihand", raw / "freihand", freihand.Options(split="evaluation"),
                     lambda: write_freihand_sample(raw / "freihand", training=1)),
    }


def run_demo(directory: str | Path, workers: int | None = None, progress: bool = False) -> DemoResult:
    from handdata.quality.epichands_audit import audit_dataset
    from handdata.quality.epichands_testset import build
    from handdata.labels.hands23 import label_hands23
    from handdata.converters import convert
    from handdata.samples.epichands import write_epichands_sample
    from handdata.samples.hands23 import write_hands23_result
    from handdata.quality.validate import validate
    from handdata.evaluation.overlap import overlap

    started = time.perf_counter()
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise HanddataError(directory, None, "is a file: give a folder for the demo (made if it does not exist)")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HanddataError(directory, None, f"cannot create the demo folder ({exc.strerror})") from None
    raw = directory / "raw"
    seconds: dict[str, float] = {}
    for name, (source, root, options, write) in _sources(raw).items():
        t = time.perf_counter()
        marker = raw / f".{name}.written"  # one per demo dataset: two of them share AssemblyHands' tree
        if not marker.exists():
            write()
            marker.touch()
        convert(source, root, directory / name, options, workers=workers, progress=progress)
        seconds[name] = time.perf_counter() - t
    for name in ("visor", "ego4d"):  # pseudo-labels: detections generated for the converted images
        t = time.perf_counter()
        detections, marker = raw / "hands23" / name, raw / f".hands23_{name}.written"
        if not marker.exists():  # a second run rewrites no raw file (another process may be reading them)
            write_hands23_result(directory / name, detections)
            marker.touch()
        label_hands23(directory / name, detections / "result.json", workers=workers)
        seconds[name] += time.perf_counter() - t
    t = time.perf_counter()
    epic = raw / "epichands"
    if not (raw / ".epichands.written").exists():
        write_epichands_sample(epic)
        (raw / ".epichands.written").touch()
    build(directory / "epichands", epic / "epic_hands" / "hands_5000.pkl", epic / "visor",
          detections=epic / "hands23" / "result.json", workers=workers, progress=progress)
    audit = audit_dataset(directory / "epichands", directory / "epichands_audit")
    seconds["epichands"] = time.perf_counter() - t
    evaluations = score_baseline(directory)
    shared = overlap([directory / n for n in OVERLAP[0]], [directory / n for n in OVERLAP[1]],
                     out=directory / "overlap" / "hint.parquet", workers=workers)
    objects = overlap([directory / OBJECT_OVERLAP[0]], [directory / OBJECT_OVERLAP[1]],
                      out=directory / "overlap" / "ho3d.parquet", workers=workers)
    loader = run_loader(directory)
    lines, previews = [], {}
    for name in seconds:
        report = validate(directory / name, workers=workers)
        lines.append(_line(name, directory / name, seconds[name], report))
        layers = read_manifest(directory / name).layer_names
        previews[name] = preview(directory / name, directory / "previews" / f"{name}.jpg", n=8, layers=layers).path
    return DemoResult(directory, lines, evaluations, audit.report, shared.pairs,
                      [objects.pairs, shared_objects(directory / OBJECT_OVERLAP[0], directory / OBJECT_OVERLAP[1])],
                      loader, previews, time.perf_counter() - started)


def shared_objects(dexycb: Path, ho3d: Path) -> list[str]:
    """The YCB objects (by model name) that DexYCB's grasped objects and HO-3D's objects have in common."""
    import json

    import handdata

    names = []
    for path in (dexycb, ho3d):
        metas = handdata.open(path).to_table(columns=["meta"]).column("meta").to_pylist()
        names.append({json.loads(m).get("object") for m in metas} - {None})
    return sorted(names[0] & names[1])


def _line(name: str, path: Path, seconds: float, report) -> DatasetLine:
    manifest = read_manifest(path)
    counts = manifest.counts
    sides = [counts.side(s) for s in SIDES]
    grasp = grasp_hands(path, manifest)
    size = manifest.total_bytes + sum(s.bytes for layer in manifest.layers.values() for s in layer.shards)
    return DatasetLine(name, path, counts.frames, sum(c.valid for c in sides), sum(c.with_3d for c in sides),
                       sum(c.with_mask for c in sides), grasp, size / 1e6, seconds, report.ok, list(report.problems))


def grasp_hands(path: Path, manifest: Manifest) -> int:
    """Hands with a grasp class in some label layer (each row and side once; on Ego4D, hands no GT has)."""
    import handdata

    has: dict[str, np.ndarray] = {}
    for layer in manifest.layer_names:
        table = handdata.open(path, layers=[layer]).to_table(columns=[f"{s}_grasp" for s in SIDES])
        for side in SIDES:
            found = table.column(f"{side}_grasp").is_valid().to_numpy(zero_copy_only=False)
            has[side] = has.get(side, np.zeros(len(found), bool)) | found
    return int(sum(v.sum() for v in has.values()))


# ------------------------------------------------------------------------------------------------ baseline


def mean_hands(directory: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per side, the mean root-relative 3D hand (m) and the mean 2D hand relative to the wrist in units of the hand's
    extent (the longer side of its joints' box), over the training datasets' valid hands."""
    import handdata

    mean_3d, mean_2d = {}, {}
    for side in SIDES:
        rel_3d, rel_2d = [], []
        for name in TRAIN:
            table = handdata.open(directory / name).to_table(
                columns=[f"{side}_valid", f"{side}_joints_3d", f"{side}_joints_2d"])
            valid = table.column(f"{side}_valid").to_numpy(zero_copy_only=False)
            j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
            j2 = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
            keep = valid & np.isfinite(j2).all(-1).all(-1) & np.isfinite(j3).all(-1).all(-1)
            j3, j2 = j3[keep], j2[keep]
            side_px = (j2.max(1) - j2.min(1)).max(1)
            rel_3d.append(j3 - j3[:, :1])
            rel_2d.append((j2 - j2[:, :1]) / side_px[:, None, None])
        mean_3d[side] = np.nanmean(np.concatenate(rel_3d), axis=0)
        mean_2d[side] = np.nanmean(np.concatenate(rel_2d), axis=0)
    return mean_3d, mean_2d


def baseline_predictions(dataset: Path, mean_3d: dict, mean_2d: dict) -> pa.Table:
    """The mean hand at each GT hand's wrist (3D where the GT has 3D, 2D scaled by the GT box)."""
    import handdata

    table = handdata.open(dataset).to_table()
    columns: dict[str, list] = {"sample_id": table.column("sample_id").to_pylist()}
    for side in SIDES:
        valid = table.column(f"{side}_valid").to_numpy(zero_copy_only=False)
        j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
        j2 = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
        box = fixed_list_to_numpy(table.column(f"{side}_bbox"))
        side_px = np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
        has_3d = valid & np.isfinite(j3[:, 0]).all(1)
        has_2d = valid & np.isfinite(j2[:, 0]).all(1) & np.isfinite(side_px)
        if has_3d.any():
            columns[f"{side}_joints_3d"] = [(j3[i, 0] + mean_3d[side]).tolist() if has_3d[i] else None
                                            for i in range(len(valid))]
        columns[f"{side}_joints_2d"] = [(j2[i, 0] + mean_2d[side] * side_px[i]).tolist() if has_2d[i] else None
                                        for i in range(len(valid))]
    return pa.table(columns)


def score_baseline(directory: Path) -> dict[str, dict]:
    """Each evaluation set's baseline scored under every protocol that applies (protocol "all")."""
    from handdata.io.atomic import write_json_atomic
    from handdata.evaluation import evaluate

    mean_3d, mean_2d = mean_hands(directory)
    out = {}
    (directory / "eval").mkdir(exist_ok=True)
    for name in EVALUATED:
        predictions = baseline_predictions(directory / name, mean_3d, mean_2d)
        runs = {name: predictions}
        if name == "epichands":  # the same, leaving out the hands the audit flags (they are counted as missing)
            runs["epichands_unflagged"] = _without_flagged(predictions, directory / "epichands_audit" / "flags.parquet")
        for label, table in runs.items():
            path = directory / "eval" / f"{label}_mean_hand.parquet"
            pq.write_table(table, path)
            quiet = logging.getLogger("handdata.evaluation")
            level = quiet.level
            if label != name:  # the flagged hands are left out on purpose: their "missing" warning is expected
                quiet.setLevel(logging.ERROR)
            try:
                report = evaluate(directory / name, path, protocol="all")
            finally:
                quiet.setLevel(level)
            write_json_atomic(directory / "eval" / f"{label}_mean_hand.json", report)
            out[label] = report
    return out


def _without_flagged(predictions: pa.Table, flags_path: Path) -> pa.Table:
    flags = pq.read_table(flags_path, columns=["sample_id", "side"]).to_pylist()
    flagged = {(f["sample_id"], f["side"]) for f in flags}
    ids = predictions.column("sample_id").to_pylist()
    for side in SIDES:
        name = f"{side}_joints_2d"
        values = [None if (sid, side) in flagged else v for sid, v in zip(ids, predictions.column(name).to_pylist())]
        predictions = predictions.set_column(predictions.column_names.index(name), name, pa.array(values))
    return predictions


# ------------------------------------------------------------------------------------------------- loader


def run_loader(directory: Path, batches: int = 3) -> str:
    """A few batches of hand crops (ARCTIC, AssemblyHands, VISOR with its grasp layer) through the torch loader."""
    try:
        import torch  # noqa: F401
    except ImportError:  # the base install: the demo still ends well, and says how to get this step
        return 'not run, torch is not installed: pip install -e ".[torch]" in the clone (or pip install ' \
            '"handdata[torch]") adds it'
    from handdata.loaders.torch import FrameStream, StreamLoader

    stream = FrameStream([directory / "arctic_p2", directory / "assemblyhands", directory / "visor"],
                         layers=["hands23"], batch_size=8, seed=0)
    shapes = []
    for k, batch in enumerate(StreamLoader(stream, num_workers=0)):
        shapes.append(tuple(batch["image"].shape))
        if k + 1 == batches:
            break
    return f"{len(shapes)} batches of {shapes[0][0]} crops {shapes[0][1]}x{shapes[0][2]} (image, joints, kpe, mask, grasp)"


# ------------------------------------------------------------------------------------------------ previews
