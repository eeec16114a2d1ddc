"""Sample datasets of every converter, written in their sources' real layouts and converted (shared by tests)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

REAL = Path(os.environ.get("HANDDATA_REAL", Path(__file__).resolve().parents[2] / "shared" / "real"))


def no_value(value) -> bool:
    """A fixed-size list value read with plain pyarrow (to_pylist) that holds nothing: NaN throughout (what handdata
    writes, schemas/frame.json) or None (another writer's null)."""
    if value is None:
        return True
    flat = np.asarray(value, dtype=np.float64).reshape(-1)
    return bool(np.isnan(flat).all())


@dataclass(frozen=True)
class Case:
    source: str
    write: Callable[[Path], Any]
    options: dict
    images: str = "embed"
    on_error: str = "fail"


def _arctic(**kw):
    from handdata.samples.arctic import write_arctic_sample

    return lambda root: write_arctic_sample(root, num_frames=24, **kw)


def _arctic_processed_only(root):
    sample = _arctic(protocols=("p2",), image_sets=("cropped",), processed=True)(root)
    (root / "splits" / "p2_val.npy").unlink()  # no split file: the processed sequences are read
    return sample


def _assemblyhands(root):
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    return write_assemblyhands_sample(root)


def _visor(root):
    from handdata.samples.visor import write_visor_sample

    if not (REAL / "visor" / "correct.json").is_file():
        import pytest

        pytest.skip(f"VISOR-HOS's correct.json is not here (HANDDATA_REAL={REAL}); CI sets it")
    corrections = json.loads((REAL / "visor" / "correct.json").read_text())
    return write_visor_sample(root, corrections=corrections)


def _visor_zip_only(root):
    from handdata.samples.visor import write_visor_sample

    return write_visor_sample(root, extracted=False)


def _ego4d(root):
    from handdata.samples.ego4d import write_ego4d_sample

    return write_ego4d_sample(root)


def _h2o(root):
    from handdata.samples.h2o import write_h2o_sample

    return write_h2o_sample(root)


def _egoexo4d(root):
    from handdata.samples.egoexo4d import write_egoexo4d_sample

    return write_egoexo4d_sample(root)


def _egoexo4d_raw(root):
    sample = _egoexo4d(root)
    (root / "annotation" / "manual" / "ego_pose_gt_anno_val_public.json").unlink()
    return sample


def _hint(root):
    from handdata.samples.ego4d import write_ego4d_sample
    from handdata.samples.hint import write_hint_sample
    from handdata.samples.visor import write_visor_sample

    visor = write_visor_sample(root / "visor", zipped=False)
    ego4d = write_ego4d_sample(root / "ego4d")
    return write_hint_sample(root, visor=visor.root, ego4d=ego4d.root)


def _hot3d(root):
    from handdata.samples.hot3d import write_hot3d_sample

    return write_hot3d_sample(root, frames=6)


def _dexycb(root):
    from handdata.samples.dexycb import write_dexycb_sample

    return write_dexycb_sample(root)


def _ho3d(release):
    from handdata.samples.ho3d import write_ho3d_sample

    return lambda root: write_ho3d_sample(root, release=release)


CASES = {
    "arctic_p2": Case("arctic", _arctic(protocols=("p2",), image_sets=("cropped",)), {"protocol": "p2"}),
    "arctic_p1": Case("arctic", _arctic(protocols=("p1",), image_sets=("cropped",)), {"protocol": "p1"}),
    "arctic_p2_full_reference": Case("arctic", _arctic(protocols=("p2",), image_sets=("full",)),
                                     {"protocol": "p2", "image_set": "full"}, images="reference"),
    "arctic_processed_val": Case("arctic", _arctic_processed_only,
                                 {"protocol": "p2", "split": "val", "processed": "{root}/processed"}),
    "assemblyhands": Case("assemblyhands", _assemblyhands, {}),
    "visor": Case("visor", _visor, {"correct": "{real}/visor/correct.json",
                                    "classes": "{real}/visor/EPIC_100_noun_classes_v2.csv"}),
    "visor_val_zip": Case("visor", lambda root: _visor_zip_only(root), {"split": "val"}),
    "ego4d": Case("ego4d", _ego4d, {"scenarios": ("Cooking", "Making coffee"), "every": 0.5},
                  on_error="skip"),  # the coffee video is shorter than its metadata: those frames are skipped
    "h2o_val": Case("h2o", _h2o, {"split": "val"}),
    "egoexo4d_processed": Case("egoexo4d", _egoexo4d, {}),
    "egoexo4d_raw": Case("egoexo4d", _egoexo4d_raw, {}),
    "hot3d_train": Case("hot3d", _hot3d, {}),
    "hint_test": Case("hint", _hint, {"folders": "all", "ego4d_metadata": "{root}/ego4d/ego4d.json"}),
    "dexycb_s0_val": Case("dexycb", _dexycb, {"setup": "s0", "split": "val"}),
    "ho3d_evaluation_gt": Case("ho3d", _ho3d("ho3d"), {"split": "evaluation",
                                                       "evaluation_xyz": "{root}/evaluation_xyz.json"}),
}


def convert_case(name: str, tmp: Path, real: Path = REAL) -> tuple[Path, Path]:
    """Write case `name`'s sample tree under tmp/root and convert it to tmp/out; returns (out, root)."""
    from handdata.converters import get
    from handdata.converters import convert

    case = CASES[name]
    root = tmp / "root"
    case.write(root)
    options = {k: (v.format(root=root, real=real) if isinstance(v, str) else v) for k, v in case.options.items()}
    converter = get(case.source)
    out = tmp / "out"
    convert(case.source, root, out, converter.Options(**options), workers=1, images=case.images,
            on_error=case.on_error)
    return out, root
