"""Writes WildHands' pseudo-label files for a handdata dataset, in their released layout, for tests and the demo.

grasp_visor_train.pkl | grasp_ego.pkl: {image name: {"right_bbox": (x0, y0, x1, y1) | None, "left_bbox": ...,
"right_grasp": str | None, "left_grasp": ...}} (a pickled dict); visor_pred_masks_train.npz |
ego_blur_pred_masks.npz: {image name: H x W x 3 uint8} with channel 0 255 on the right hand and 127 on the left;
modal_amodal_annot.pkl: {image name: {"left": 0 | 1, "right": 0 | 1}} (1 = unoccluded; a side may be missing)
(formats/arctic_and_wildhands.md §8.6-8.8). Keys are the rows' image base names, as WildHands' files name VISOR
frames, or for a video frame (Ego4D) the file name `handdata export-images` gives it. Boxes and masks follow the rows' ground truth, or, for a row without (Ego4D), a label layer's detections
(`layer`); grasps and occlusion labels are seeded.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pyarrow.parquet as pq

from handdata.core import masks
from handdata.core.file_names import export_names
from handdata.labels.layer import read_frame_columns
from handdata.samples.hands23 import RESULT_GRASP_NAMES
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.dataset.shards import LABELS_DIR
from handdata.dataset.manifest import ShardInfo, read_manifest

NAMES = {"visor": ("grasp_visor_train.pkl", "visor_pred_masks_train.npz"),
         "ego4d": ("grasp_ego.pkl", "ego_blur_pred_masks.npz")}


@dataclass
class WildHandsSample:
    grasp: Path
    masks: Path
    modal: Path
    entries: dict[str, dict] = field(default_factory=dict)
    modal_entries: dict[str, dict] = field(default_factory=dict)


def write_wildhands_files(dataset: str | Path, out: str | Path, seed: int = 0, layer: str | None = None
                          ) -> WildHandsSample:
    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    manifest = read_manifest(dataset)
    grasp_name, masks_name = NAMES.get(manifest.source.dataset, NAMES["visor"])
    sample = WildHandsSample(out / grasp_name, out / masks_name, out / "modal_amodal_annot.pkl")
    arrays = {}
    frame_shards = manifest.shards
    for s, k, table in read_frame_columns(dataset, manifest):
        detected = _layer_row_group(dataset, frame_shards[s], layer, k)
        for i in range(table.num_rows):
            key = PurePosixPath(table.column("image_path")[i].as_py()).name
            if "#frame=" in key:  # a frame of a video has no file of its own: the name export-images writes
                sample_id = table.column("sample_id")[i].as_py()
                key = export_names([sample_id])[sample_id] + ".jpg"
            w, h = table.column("image_width")[i].as_py(), table.column("image_height")[i].as_py()
            entry, modal, mask = {}, {}, np.zeros((h, w, 3), np.uint8)
            for side, value in (("left", 127), ("right", 255)):  # right drawn last: it wins where they touch
                box = fixed_list_to_numpy(table.column(f"{side}_bbox").slice(i, 1))[0]
                rle = table.column(f"{side}_mask")[i].as_py()
                valid = table.column(f"{side}_valid")[i].as_py() and np.isfinite(box).all()
                if not valid and detected is not None:  # no ground truth: the detector's hand
                    box = fixed_list_to_numpy(detected.column(f"{side}_det_bbox").slice(i, 1))[0]
                    rle = detected.column(f"{side}_det_mask")[i].as_py()
                    valid = bool(np.isfinite(box).all())
                entry[f"{side}_bbox"] = tuple(float(v) for v in box) if valid else None
                entry[f"{side}_grasp"] = (RESULT_GRASP_NAMES[int(rng.integers(8))] if rng.random() < 0.85 else None
                                          ) if valid else None
                if valid and rng.random() < 0.9:  # the file lists most sides; an unlisted one reads as occluded
                    modal[side] = int(rng.random() < 0.7)
                if valid and rle is not None:
                    mask[masks.decode(rle) > 0, 0] = value
            sample.entries[key] = entry
            sample.modal_entries[key] = modal
            arrays[key] = mask
    sample.grasp.write_bytes(pickle.dumps(sample.entries, protocol=4))
    np.savez_compressed(sample.masks, **arrays)
    sample.modal.write_bytes(pickle.dumps(sample.modal_entries, protocol=4))
    return sample


def _layer_row_group(dataset: Path, frame_shard: ShardInfo, layer: str | None, k: int):
    """Row group k of the layer file of `frame_shard` (the detector's boxes and masks); None without a layer."""
    if layer is None:
        return None
    path = dataset / LABELS_DIR / layer / Path(frame_shard.path).name
    columns = [f"{side}_{c}" for side in SIDES for c in ("det_bbox", "det_mask")]
    return pq.ParquetFile(path).read_row_group(k, columns=columns)
