"""The mano21 joint convention (ARCTIC's order) and the remaps from the sources' own orders.

mano21 is the 16 MANO joints in MANO's order, then the 5 fingertips (MANO vertices 744, 320, 443, 554, 671),
as ARCTIC stores them and WildHands adopts (see `formats/joints.md`). Every shard stores hands in this order.

A source order is declared once, as the list of mano21 names in the order the source stores them (JOINT_ORDERS,
each with its source in JOINT_ORDER_SOURCES); a map `target[i] = source[MAP[i]]` between any two is derived from
those names (`joint_map`), so that no map and its inverse can drift apart.
"""

from __future__ import annotations

import numpy as np

MANO21_NAMES: tuple[str, ...] = (
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
    "thumb4", "index4", "middle4", "ring4", "pinky4",
)  # fmt: skip
"""Joint names; finger joints count from the hand outward: 1 = MCP (thumb: CMC), 4 = tip."""

MANO21_PARENTS: tuple[int, ...] = (
    -1,
    0, 1, 2,
    0, 4, 5,
    0, 7, 8,
    0, 10, 11,
    0, 13, 14,
    15, 3, 6, 12, 9,
)  # fmt: skip
"""Parent of each joint in the kinematic tree (-1 for the wrist, the root)."""

NUM_JOINTS = 21

SKELETON_EDGES: tuple[tuple[int, int], ...] = tuple(
    (parent, child) for child, parent in enumerate(MANO21_PARENTS) if parent >= 0
)
"""The 20 bones as (parent, child) index pairs, 0-based."""

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")

OPENPOSE21_NAMES: tuple[str, ...] = ("wrist",) + tuple(f"{finger}{k}" for finger in FINGERS for k in (1, 2, 3, 4))
"""OpenPose's hand order (wrist, then each finger proximal -> tip, thumb first), under mano21's names: HaMeR,
mmpose, MediaPipe, Ego-Exo4D, H2O and HInt use it."""

INTERHAND21_NAMES: tuple[str, ...] = tuple(f"{finger}{k}" for finger in FINGERS for k in (4, 3, 2, 1)) + ("wrist",)
"""InterHand2.6M's per-hand order (each finger tip -> proximal, thumb first, the wrist last), under mano21's names."""

ASSEMBLYHANDS21_NAMES: tuple[str, ...] = INTERHAND21_NAMES
"""AssemblyHands' per-hand order: InterHand2.6M's (its toolkit is built on InterHand's code); EpicHands'
`hands_5000.pkl` stores each side in it too."""

UMETRACK21_NAMES: tuple[str, ...] = (
    "thumb4", "index4", "middle4", "ring4", "pinky4", "wrist", "thumb2", "thumb3",
    "index1", "index2", "index3", "middle1", "middle2", "middle3",
    "ring1", "ring2", "ring3", "pinky1", "pinky2", "pinky3", "palm",
)  # fmt: skip
"""UmeTrack's landmarks (HOT3D's hands, both the UmeTrack and MANO forms), under mano21's names: no thumb CMC
(its thumb starts at the MCP, "thumb intermediate frame"), and a palm centre mano21 does not have."""

ASSEMBLYHANDS42_SIDES: dict[str, slice] = {"right": slice(0, 21), "left": slice(21, 42)}
"""AssemblyHands' 42 joints (files, the HANDS23 submission): the right hand 0-20, the left 21-41, each in
ASSEMBLYHANDS21_NAMES' order."""

JOINT_ORDERS: dict[str, tuple[str, ...]] = {
    "mano21": MANO21_NAMES, "openpose21": OPENPOSE21_NAMES, "interhand21": INTERHAND21_NAMES,
    "assemblyhands21": ASSEMBLYHANDS21_NAMES, "umetrack21": UMETRACK21_NAMES,
}
"""Every joint order handdata reads or writes, by name (`joint_order=` of the formats and the crop datasets)."""

JOINT_ORDER_SOURCES: dict[str, str] = {
    "mano21": "zc-alexfan/arctic docs/data/mano_right.png; vchoutas/smplx vertex_ids.py (tips 744, 320, 443, 554, 671)",
    "openpose21": "CMU-Perceptual-Computing-Lab/openpose@5c5d965 src/openpose/pose/poseParameters.cpp:182-186 "
                  "(RThumb1CMC .. RPinky4FingerTip after the wrist), include/openpose/hand/handParameters.hpp:13",
    "interhand21": "facebookresearch/InterHand2.6M annotations/skeleton.txt (r_thumb4 0 .. r_wrist 20), quoted by "
                   "the maintainer in InterHand2.6M#27",
    "assemblyhands21": "facebookresearch/assemblyhands-toolkit@73fe963 README.md:70-85 (0-20 right, 21-41 left), "
                       "src/dataset/__init__.py:8-15 JMAP_INTERHAND_TO_PANOPTIC",
    "umetrack21": "facebookresearch/hot3d@e814021 hot3d/data_loaders/hand_common.py:44-66 LANDMARK_INDEX_TO_NAMING; "
                  "facebookresearch/hand_tracking_toolkit@ffb20d0 hand_models/mano_hand_model.py:48-69 (MANO's "
                  "joints to those landmarks)",
}


def joint_map(source: str, target: str = "mano21") -> np.ndarray:
    """The index array MAP with `target[i] = source[MAP[i]]` for hands stored in the order named `source`, wanted
    in the order named `target` (JOINT_ORDERS); -1 where the target's joint is not in the source's order
    (umetrack21 has no thumb1, mano21 no palm)."""
    for name in (source, target):
        if name not in JOINT_ORDERS:
            raise ValueError(f"unknown joint order {name!r}: one of {', '.join(JOINT_ORDERS)}")
    names = JOINT_ORDERS[source]
    return np.array([names.index(n) if n in names else -1 for n in JOINT_ORDERS[target]], dtype=np.int64)


def remap_from(order: tuple[str, ...]) -> np.ndarray:
    """The index array MAP with `mano21[i] = source[MAP[i]]` for a source storing joints in `order` (mano21 names,
    each once): for an order declared in a converter's own module."""
    if sorted(order) != sorted(MANO21_NAMES):
        raise ValueError(f"a source order must name each mano21 joint once, got {order}")
    return np.array([order.index(name) for name in MANO21_NAMES], dtype=np.int64)


def reorder(values: np.ndarray, source: str, target: str, axis: int = -2) -> np.ndarray:
    """`values` with their joint axis (default the second to last: (..., 21, D) joints; use -1 for (..., 21)
    validity) from order `source` to `target`; a joint the source lacks is NaN (floats) or False (bools)."""
    index = joint_map(source, target)
    values = np.asarray(values)
    if values.shape[axis] != len(JOINT_ORDERS[source]):
        raise ValueError(f"expected {len(JOINT_ORDERS[source])} joints on axis {axis}, got shape {values.shape}")
    out = np.take(values, np.maximum(index, 0), axis=axis)
    if (index < 0).any():
        missing = [slice(None)] * out.ndim
        missing[axis] = index < 0
        out[tuple(missing)] = np.nan if np.issubdtype(out.dtype, np.floating) else 0
    return out


def parents(order: str) -> np.ndarray:
    """The kinematic tree in the order named `order`: each joint's parent index in it (-1: the wrist, or a joint
    mano21's tree does not hold, umetrack21's palm)."""
    names = JOINT_ORDERS[order]
    out = []
    for name in names:
        parent = MANO21_PARENTS[MANO21_NAMES.index(name)] if name in MANO21_NAMES else -1
        parent_name = MANO21_NAMES[parent] if parent >= 0 else None
        out.append(names.index(parent_name) if parent_name in names else -1)
    return np.array(out, dtype=np.int64)


OPENPOSE21_TO_MANO21 = joint_map("openpose21", "mano21")
MANO21_TO_OPENPOSE21 = joint_map("mano21", "openpose21")
INTERHAND21_TO_MANO21 = joint_map("interhand21", "mano21")
MANO21_TO_INTERHAND21 = joint_map("mano21", "interhand21")
ASSEMBLYHANDS21_TO_MANO21 = joint_map("assemblyhands21", "mano21")
MANO21_TO_ASSEMBLYHANDS21 = joint_map("mano21", "assemblyhands21")
UMETRACK21_TO_MANO21 = joint_map("umetrack21", "mano21")  # thumb1: -1
MANO21_TO_UMETRACK21 = joint_map("mano21", "umetrack21")  # palm: -1
HO3D_MANO_TO_SIMPLE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
"""HO-3D's `jointsMapManoToSimple` (shreyashampali/ho3d@2fd6ee1 vis_HO3D.py:44-49): simple[k] = ho3d[MAP[k]], the
simple order being thumb to pinky, wrist first (OPENPOSE21_NAMES)."""
HO3D21_NAMES: tuple[str, ...] = tuple(OPENPOSE21_NAMES[HO3D_MANO_TO_SIMPLE.index(i)] for i in range(NUM_JOINTS))
"""HO-3D's and H2O-3D's joint order by name, derived from that map: MANO's 16 joints then the 5 tips."""
JOINT_ORDERS["ho3d21"] = HO3D21_NAMES
JOINT_ORDER_SOURCES["ho3d21"] = "shreyashampali/ho3d@2fd6ee1 vis_HO3D.py:44-49 jointsMapManoToSimple"
HO3D_TO_MANO21 = joint_map("ho3d21", "mano21")
MANO21_TO_HO3D21 = joint_map("mano21", "ho3d21")
DEXYCB_TOOLKIT_JOINTS = (
    "wrist", "thumb_mcp", "thumb_pip", "thumb_dip", "thumb_tip", "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip
"""DexYCB's joint order as its toolkit names it (NVlabs/dex-ycb-toolkit dex_ycb.py:59-81 _MANO_JOINTS)."""
_LEVEL = {"mcp": 1, "pip": 2, "dip": 3, "tip": 4}  # mano21's joint numbers (thumb: CMC = 1)
DEXYCB21_NAMES: tuple[str, ...] = tuple(
    name if name == "wrist" else f"{name.split('_')[0].replace('little', 'pinky')}{_LEVEL[name.split('_')[1]]}"
    for name in DEXYCB_TOOLKIT_JOINTS)
"""DexYCB's order under mano21's names: the wrist, then each finger from the thumb to the little finger."""
JOINT_ORDERS["dexycb21"] = DEXYCB21_NAMES
JOINT_ORDER_SOURCES["dexycb21"] = "NVlabs/dex-ycb-toolkit dex_ycb.py:59-81 _MANO_JOINTS"
DEXYCB21_TO_MANO21 = joint_map("dexycb21", "mano21")
MANO21_TO_DEXYCB21 = joint_map("mano21", "dexycb21")
ARCTIC_TO_MANO21 = np.arange(NUM_JOINTS)
"""ARCTIC's processed sequences and split files are already mano21."""


def egoexo4d_name(side: str, mano_name: str) -> str:
    """The Ego-Exo4D key of a mano21 joint, e.g. ('right', 'thumb1') -> 'right_thumb_1' (thumb CMC)."""
    if mano_name == "wrist":
        return f"{side}_wrist"
    return f"{side}_{mano_name[:-1]}_{mano_name[-1]}"


def remap(joints: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Reorder the joint axis (the second to last) of `joints` (..., 21, D) with a MAP array of a permutation
    (e.g. OPENPOSE21_TO_MANO21)."""
    if joints.shape[-2] != len(index):
        raise ValueError(f"expected {len(index)} joints on axis -2, got shape {joints.shape}")
    return joints[..., index, :]


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Length of each bone of SKELETON_EDGES for mano21 joints (..., 21, D), in the joints' unit."""
    parents = np.array([p for p, _ in SKELETON_EDGES])
    children = np.array([c for _, c in SKELETON_EDGES])
    return np.linalg.norm(joints[..., children, :] - joints[..., parents, :], axis=-1)


TYPICAL_BONE_MM: dict[tuple[str, str], float] = {
    ("wrist", "thumb1"): 32, ("thumb1", "thumb2"): 40, ("thumb2", "thumb3"): 32, ("thumb3", "thumb4"): 28,
    ("wrist", "index1"): 80, ("index1", "index2"): 40, ("index2", "index3"): 24, ("index3", "index4"): 20,
    ("wrist", "middle1"): 78, ("middle1", "middle2"): 44, ("middle2", "middle3"): 28, ("middle3", "middle4"): 22,
    ("wrist", "ring1"): 72, ("ring1", "ring2"): 40, ("ring2", "ring3"): 27, ("ring3", "ring4"): 21,
    ("wrist", "pinky1"): 67, ("pinky1", "pinky2"): 32, ("pinky2", "pinky3"): 20, ("pinky3", "pinky4"): 19,
}
"""An adult hand's bone lengths in mm (anthropometric averages, rounded): only their proportions are used, to
judge a bone against the rest of its own hand (handdata.quality.epichands_audit)."""


def typical_bone_lengths() -> np.ndarray:
    """TYPICAL_BONE_MM in SKELETON_EDGES order."""
    return np.array([TYPICAL_BONE_MM[(MANO21_NAMES[p], MANO21_NAMES[c])] for p, c in SKELETON_EDGES], dtype=np.float64)


def finger_chains() -> list[list[int]]:
    """Each finger as mano21 indices from the wrist to the tip (thumb first)."""
    return [[0] + [MANO21_NAMES.index(f"{finger}{k}") for k in (1, 2, 3, 4)] for finger in FINGERS]
