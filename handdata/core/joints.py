"""The mano21 joint convention (ARCTIC's order) and the remaps from the sources' own orders.

mano21 is the 16 MANO joints in MANO's order, then the 5 fingertips (MANO vertices 744, 320, 443, 554, 671),
as ARCTIC stores them and WildHands adopts (see `formats/joints.md`). Every shard stores hands in this order.

A source order is declared once, as the list of mano21 names in the order the source stores them; its remap
`canonical[i] = source[MAP[i]]` is derived from those names, so the two cannot drift apart.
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

# InterHand2.6M layout, used by AssemblyHands and EpicHands: each finger tip -> proximal, wrist last.
INTERHAND21_ORDER: tuple[str, ...] = (
    "thumb4", "thumb3", "thumb2", "thumb1",
    "index4", "index3", "index2", "index1",
    "middle4", "middle3", "middle2", "middle1",
    "ring4", "ring3", "ring2", "ring1",
    "pinky4", "pinky3", "pinky2", "pinky1",
    "wrist",
)  # fmt: skip

# OpenPose / MediaPipe layout, used by Ego-Exo4D and H2O: wrist first, each finger proximal -> tip.
OPENPOSE21_ORDER: tuple[str, ...] = ("wrist",) + tuple(f"{finger}{k}" for finger in FINGERS for k in (1, 2, 3, 4))


def remap_from(order: tuple[str, ...]) -> np.ndarray:
    """The index array MAP with `canonical[i] = source[MAP[i]]`, for a source storing joints in `order`."""
    if sorted(order) != sorted(MANO21_NAMES):
        raise ValueError(f"a source order must name each mano21 joint once, got {order}")
    return np.array([order.index(name) for name in MANO21_NAMES], dtype=np.int64)


INTERHAND21_TO_MANO21 = remap_from(INTERHAND21_ORDER)
ASSEMBLYHANDS_TO_MANO21 = INTERHAND21_TO_MANO21
"""AssemblyHands stores 42 joints, right 0-20 then left 21-41, each hand in the InterHand2.6M layout."""
EPICHANDS_TO_MANO21 = INTERHAND21_TO_MANO21
"""EpicHands (`hands_5000.pkl`) stores each side in the AssemblyHands per-hand order."""
OPENPOSE21_TO_MANO21 = remap_from(OPENPOSE21_ORDER)
HO3D_MANO_TO_SIMPLE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
"""HO-3D's `jointsMapManoToSimple` (shreyashampali/ho3d@2fd6ee1 vis_HO3D.py:44-49): simple[k] = ho3d[MAP[k]], the
simple order being thumb to pinky, wrist first (OPENPOSE21_ORDER)."""
HO3D21_ORDER: tuple[str, ...] = tuple(OPENPOSE21_ORDER[HO3D_MANO_TO_SIMPLE.index(i)] for i in range(NUM_JOINTS))
"""HO-3D's and H2O-3D's joint order by name, derived from that map: MANO's 16 joints then the 5 tips."""
HO3D_TO_MANO21 = remap_from(HO3D21_ORDER)
ARCTIC_TO_MANO21 = np.arange(NUM_JOINTS)
"""ARCTIC's processed sequences and split files are already mano21."""


def egoexo4d_name(side: str, mano_name: str) -> str:
    """The Ego-Exo4D key of a mano21 joint, e.g. ('right', 'thumb1') -> 'right_thumb_1' (thumb CMC)."""
    if mano_name == "wrist":
        return f"{side}_wrist"
    return f"{side}_{mano_name[:-1]}_{mano_name[-1]}"


def remap(joints: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Reorder the joint axis (the second to last) of `joints` (..., 21, D) into mano21 with a MAP array."""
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
judge a bone against the rest of its own hand (handdata.quality.audit)."""


def typical_bone_lengths() -> np.ndarray:
    """TYPICAL_BONE_MM in SKELETON_EDGES order."""
    return np.array([TYPICAL_BONE_MM[(MANO21_NAMES[p], MANO21_NAMES[c])] for p, c in SKELETON_EDGES], dtype=np.float64)


def finger_chains() -> list[list[int]]:
    """Each finger as mano21 indices from the wrist to the tip (thumb first)."""
    return [[0] + [MANO21_NAMES.index(f"{finger}{k}") for k in (1, 2, 3, 4)] for finger in FINGERS]
