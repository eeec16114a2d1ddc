"""The MANO mean hand pose, from the user's own (licensed) MANO_RIGHT.pkl and MANO_LEFT.pkl.

Rows keep ARCTIC's MANO convention: the 45 articulation values are relative to the model's mean pose (smplx
MANO with flat_hand_mean=False adds `hands_mean` before skinning). HaMeR's hand_pose is the whole articulation:
its MANO is smplx's MANOLayer, whose forward adds no mean (hamer@3a01849f hamer/models/mano_wrapper.py:11,
smplx 0.1.28 MANOLayer.forward), so the export adds each side's `hands_mean` itself. The model files hold chumpy
arrays and scipy matrices besides numpy ones: they are read with handdata's restricted unpickler, those objects as
inert stand-ins (`safepickle.load_path(opaque=True)`); only `hands_mean` is used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handdata.io import safepickle
from handdata.io.errors import HanddataError

FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}


def hands_means(mano_dir: str | Path) -> dict[str, np.ndarray]:
    """side -> the (45,) float64 mean articulation of that side's MANO model (axis-angle, radians)."""
    mano_dir = Path(mano_dir)
    if not mano_dir.is_dir():
        raise HanddataError(mano_dir, None, "is not a folder: give the folder holding MANO_RIGHT.pkl and "
                            "MANO_LEFT.pkl (mano_v1_2/models of the MANO download)")
    means = {}
    for side, name in FILES.items():
        path = mano_dir / name
        if path.is_symlink() or not path.is_file():
            raise HanddataError(path, None, "missing (or not a regular file): --mano-dir is the folder holding "
                                "MANO_RIGHT.pkl and MANO_LEFT.pkl (mano_v1_2/models of the MANO download)")
        model = safepickle.load_path(path, opaque=True)
        mean = model.get("hands_mean") if isinstance(model, dict) else None
        if not isinstance(mean, np.ndarray) or mean.size != 45 or not np.issubdtype(mean.dtype, np.number):
            raise HanddataError(path, "hands_mean", "a MANO model file holds hands_mean, 45 numbers; this one "
                                "does not (not a MANO model file?)")
        mean = mean.astype(np.float64).reshape(45)
        if not np.isfinite(mean).all():
            raise HanddataError(path, "hands_mean", "holds values that are not finite")
        means[side] = mean
    return means
