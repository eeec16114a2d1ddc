"""The YAML HaMeR (and WiLoR) read to find and mix tar datasets, written beside the export.

- `datasets_tar.yaml`: one entry per export, as hamer@3a01849f hamer/configs/datasets_tar.yaml has them: `TYPE:
  ImageDataset`, `URLS` (a brace pattern over the shards), `epoch_size` (the hands written: HaMeR's entries count
  hands, e.g. FREIHAND-TRAIN 130,240 = 32,560 images x 4; with it the reader resamples shards, without it each of
  several DataLoader workers must get its own shards and fails with fewer shards than workers).
- a mix (`--mix`): a Hydra `data` config as hamer/configs_hydra/data/mix_all.yaml is (defaults low1 filtering,
  DATASETS.TRAIN weights, VAL, MOCAP), HaMeR's or WiLoR's released weights plus the exports'. HaMeR normalises the
  weights (hamer/datasets/__init__.py:39-40), so they need not add up to 1.
Written by hand (no YAML library in the base install); strings are double-quoted, keys are [A-Z0-9-].
"""

from __future__ import annotations

import json

# hamer@3a01849f hamer/configs_hydra/data/mix_all.yaml:6-26
HAMER_MIX = {"FREIHAND-TRAIN": 0.25, "INTERHAND26M-TRAIN": 0.25, "MTC-TRAIN": 0.1, "RHD-TRAIN": 0.05,
             "COCOW-TRAIN": 0.1, "HALPE-TRAIN": 0.05, "MPIINZSL-TRAIN": 0.05, "HO3D-TRAIN": 0.05,
             "H2O3D-TRAIN": 0.05, "DEX-TRAIN": 0.05}
# rolpotamias/WiLoR@819369a7 pretrained_models/model_config.yaml:9-37 (DATASETS.TRAIN)
WILOR_MIX = {"FREIHAND-TRAIN": 0.2, "INTERHAND26M-TRAIN": 0.1, "MTC-TRAIN": 0.05, "RHD-TRAIN": 0.05,
             "COCOW-TRAIN": 0.05, "HALPE-TRAIN": 0.05, "MPIINZSL-TRAIN": 0.05, "HO3D-TRAIN": 0.05,
             "H2O3D-TRAIN": 0.05, "DEX-TRAIN": 0.05, "BEDLAM-TRAIN": 0.05, "REINTER-TRAIN": 0.1,
             "HOT3D-TRAIN": 0.05, "ARCTIC-TRAIN": 0.1}
BASES = {"hamer": HAMER_MIX, "wilor": WILOR_MIX, "exports": {}}
DEFAULT_WEIGHT = 0.05  # what both mixes give a dataset that is not one of their two or three largest


def _string(value: str) -> str:
    return json.dumps(value)  # a JSON string is a YAML double-quoted string


def datasets_tar(entries: list[dict]) -> str:
    """entries: {key, urls, epoch_size} -> the YAML text."""
    lines = ["# handdata export hamer: add these entries to hamer/configs/datasets_tar.yaml (docs/hamer.md)"]
    for entry in entries:
        lines += [f"{entry['key']}:", "    TYPE: ImageDataset", f"    URLS: {_string(entry['urls'])}",
                  f"    epoch_size: {int(entry['epoch_size'])}"]
    return "\n".join(lines) + "\n"


def mix(base: str, keys: list[str], weight: float | None) -> tuple[str, dict[str, float]]:
    """The mix YAML over `base`'s released datasets and `keys` (the exports), and its weights. An export whose key
    the base already names (WiLoR's ARCTIC-TRAIN, HOT3D-TRAIN) takes the base's weight unless `weight` is given."""
    weights = dict(BASES[base])
    for key in keys:
        weights[key] = weight if weight is not None else weights.get(key, 1.0 if base == "exports" else DEFAULT_WEIGHT)
    val = "FREIHAND-TRAIN" if base != "exports" else keys[0]
    lines = ["# @package _global_", f"# handdata export hamer --mix {base}: copy to hamer/configs_hydra/data/ and "
             "train with data=<this file's name> (docs/hamer.md)", "defaults:", "  - /data_filtering: low1", "",
             "DATASETS:", "  TRAIN:"]
    for key, value in weights.items():
        lines += [f"    {key}:", f"      WEIGHT: {value!r}"]
    lines += ["  VAL:", f"    {val}:", "      WEIGHT: 1.0", "", "  MOCAP: FREIHAND-MOCAP"]
    return "\n".join(lines) + "\n", weights
