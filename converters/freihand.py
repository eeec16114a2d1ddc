"""FreiHAND (Zimmermann et al., ICCV 2019), FreiHAND_pub_v2 with the released evaluation annotations: one right
hand per 224x224 image, 3D joints, K, MANO.

Reads, under ROOT = the folder holding training/ and evaluation/ (formats/next_datasets.md §4; the official
loader lmb-freiburg/freihand@5ea4ab9 utils/fh_utils.py:110-180, whose reading the rows equal):
  {set}_K.json, {set}_xyz.json          one entry per unique sample: K 3x3 px, xyz 21x3 (camera frame, m,
                                        OpenPose order), equal lengths (load_db_annotation, fh_utils.py:120-143)
  {set}_mano.json                       [[61]]: pose 48, shape 10, uv_root 2, scale 1 (utils/model.py:33-38);
                                        training: required (the loader asserts it); evaluation: optional
  evaluation_scale.json (optional)      |xyz[9] - xyz[10]| (pred.py:59-66), into meta
  {set}/rgb/%08d.jpg                    file number = id + 32560 x version index, versions gs, hom, sample, auto
                                        (sample_version.map_id, fh_utils.py:146-167); evaluation: gs only (:174-175)
Not read: training/mask (no threshold is the release's), *_verts.json (no column holds vertices).

- One unit per (set, version, block of 4096 samples); `sequence` is `{set}/{version}`, `camera` "rgb", `frame` the
  image's file number; `split` the set's name (training, evaluation). The annotation of file n is n mod 32560
  (the release's fixed offset, db_size('training'), not the number of entries).
- Joints: xyz remapped OpenPose -> mano21 (tips are MANO vertices 744, 320, 443, 555, 672: utils/mano_utils.py:4-10;
  kept as given); every joint valid, right hand only; 2D = K xyz (projectPoints, fh_utils.py:21-26).
- MANO: the pose is axis-angle with flat_hand_mean=False (HandModel(use_mean_pose=True), view_samples.py:41) and
  the hand is posed and rendered in the camera frame (pose_by_root, then render with M = identity,
  utils/model.py:92-116): the schema's convention, into right_mano_pose; shape into right_mano_shape; uv_root
  and scale into meta.
- Evaluation without evaluation_xyz.json (the release before its annotations came out): rows with intrinsics and
  no joints, counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import ijson
import numpy as np

from handdata.core import geometry
from handdata.core.context import Context
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import OPENPOSE21_TO_MANO21
from handdata.core.options import SourceOptions, option
from handdata.io.errors import HanddataError
from handdata.io.fields import Array, check
from handdata.io.jsonfiles import streaming

DATASET = "freihand"
ROOT_HELP = "The folder holding training/, evaluation/ and the *_K.json, *_xyz.json, *_mano.json files."
ROOT_MARKER = "training_K.json"
LICENSE = ("FreiHAND is provided for non-commercial research only (https://lmb.informatik.uni-freiburg.de/resources/"
           "datasets/FreihandDataset.en.html); it binds these shards.")
TRAINING_SIZE = 32560  # db_size('training'), fh_utils.py:113: the version offset of the file numbers
VERSIONS = ("gs", "hom", "sample", "auto")  # sample_version.valid_options(), in offset order
BLOCK = 4096  # samples per unit
FIELDS = {"K": Array(((3, 3),), min=-1e6, max=1e6), "xyz": Array(((21, 3),), min=-100, max=100),
          "mano": Array(((1, 61), (61,)), min=-1e6, max=1e6), "scale": Array(((), (1,)), min=0, max=100)}
SHAPES = {"K": (3, 3), "xyz": (21, 3), "mano": (61,), "scale": ()}  # each entry, as kept
REQUIRED = {"training": ("K", "xyz", "mano"), "evaluation": ("K",)}


class Split(str, Enum):
    training = "training"
    evaluation = "evaluation"


class Versions(str, Enum):
    all = "all"  # gs, hom, sample, auto: the 130,240 images HaMeR's FreiHAND tars hold
    gs = "gs"  # green screen, the recorded images
    hom = "hom"  # homogenized
    sample = "sample"  # auto-coloured with sample points
    auto = "auto"  # auto-coloured


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.training, "training (130,240 images: 32,560 samples x 4 versions) or evaluation "
                                          "(3,960, gs only).")
    versions: Versions = option(Versions.all, "The training images' versions: all four (default), or one of gs, "
                                              "hom, sample, auto (the evaluation set has gs only).")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.split is Split.evaluation and self.versions not in (Versions.all, Versions.gs):
            raise HanddataError(None, None, "--versions: the evaluation set has gs images only")

    def chosen(self) -> tuple[str, ...]:
        """The versions to convert, in file-number order."""
        if self.split is Split.evaluation:
            return ("gs",)
        return VERSIONS if self.versions is Versions.all else (self.versions.value,)


@dataclass(frozen=True)
class FreiHANDUnit:
    root: Path
    split: str
    version: str
    start: int  # first sample id of the block
    extract: Path  # <set>_<start>.npz: the block's K, xyz, mano, scale (NaN where a file is absent)


def annotation_path(root: Path, split: str, kind: str) -> Path:
    return root / f"{split}_{kind}.json"


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """Each annotation file streamed once (ijson, one entry at a time); each block's part written to ctx.scratch."""
    split = options.split.value
    versions = options.chosen()
    arrays = {kind: _read_list(annotation_path(root, split, kind), kind, kind in REQUIRED[split])
              for kind in FIELDS}
    lengths = {kind: len(a) for kind, a in arrays.items() if a is not None}
    n = lengths["K"]
    for kind, length in lengths.items():  # load_db_annotation asserts equal lengths (fh_utils.py:138-140)
        if length != n:
            raise HanddataError(annotation_path(root, split, kind), None,
                                f"{length} entries, but {split}_K.json has {n}")
    if n > TRAINING_SIZE:
        raise HanddataError(annotation_path(root, split, "K"), None,
                            f"{n} entries: more than the {TRAINING_SIZE} samples the file numbering allows")
    if arrays["xyz"] is None:
        ctx.observe("samples_without_xyz", n * len(versions))
    out = []
    starts = range(0, n, BLOCK)
    wanted = ctx.wanted(unit_id(split, v, f"{s:05d}") for v in versions for s in starts)
    written = set()
    for version in versions:
        for start in starts:
            uid = unit_id(split, version, f"{start:05d}")
            extract = ctx.scratch / f"{split}_{start:05d}.npz"
            if uid in wanted and start not in written:
                stop = min(start + BLOCK, n)
                np.savez(extract, **{kind: (np.full((stop - start, *SHAPES[kind]), np.nan) if a is None
                                            else a[start:stop]) for kind, a in arrays.items()})
                written.add(start)
            out.append(Unit(uid, FreiHANDUnit(root, split, version, start, extract), frames=min(BLOCK, n - start)))
    return sorted(out, key=lambda u: u.id)


def _read_list(path: Path, kind: str, required: bool) -> np.ndarray | None:
    """The file's list as an (N, ...) float64 array; None when an optional file is absent."""
    if not path.is_file() and not required:
        return None
    spec, values = FIELDS[kind], []
    with streaming(path, "annotation file") as f:
        for index, item in enumerate(ijson.items(f, "item", use_float=True)):
            values.append(check(spec, item, path, f"entry {index}").reshape(SHAPES[kind]))
    if not values:
        raise HanddataError(path, None, "no entries (expected a list, one entry per sample)")
    return np.stack(values)


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: FreiHANDUnit = unit.payload
    with np.load(job.extract) as f:
        block = {k: f[k] for k in f.files}
    n = len(block["K"])
    ids = job.start + np.arange(n)
    number = ids + TRAINING_SIZE * VERSIONS.index(job.version)  # sample_version.map_id (fh_utils.py:165-167)
    intrinsics = geometry.intrinsics_from_matrix(block["K"])
    xyz = block["xyz"][:, OPENPOSE21_TO_MANO21]  # OpenPose -> mano21
    has_3d = np.isfinite(xyz).all((1, 2))
    j2 = geometry.project(xyz, intrinsics)  # uv = K xyz / z (projectPoints)
    mano = block["mano"]
    label_file = annotation_path(job.root, job.split, "xyz")
    images = [ImageRef.under(job.root, f"{job.split}/rgb/{k:08d}.jpg", label_file, f"sample {i}")
              for i, k in zip(ids, number)]
    hand = Hand(valid=np.ones(n, bool), joints_2d=j2, joints_valid=np.repeat(has_3d[:, None], 21, 1), joints_3d=xyz,
                mano_pose=mano[:, :48], mano_shape=mano[:, 48:58])
    meta = [{"sample": int(i), "version": job.version, "tips": "freihand (744, 320, 443, 555, 672)",
             "mano_uv_root": None if not np.isfinite(m[58:60]).all() else m[58:60].tolist(),
             "mano_scale": None if not np.isfinite(m[60]) else float(m[60]),
             **({} if not np.isfinite(s).all() else {"scale_m": float(s.reshape(-1)[0])})}
            for i, m, s in zip(ids, mano, block["scale"])]
    yield Frames(dataset=DATASET, split=job.split, sequence=f"{job.split}/{job.version}", camera="rgb", frame=number,
                 images=images, hands={"right": hand}, intrinsics=intrinsics, meta=meta, label_file=label_file,
                 expected_size=np.full((n, 2), 224), expected_size_note="(FreiHAND's images are 224x224, pred.py:61)")
