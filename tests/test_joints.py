"""mano21 and the maps between joint orders: each agrees with its source's own joint names (literals below, with
the source's repository@commit), keeps the kinematic tree and every bone length."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from handdata.core import joints

REMAPS = {
    "interhand": (joints.INTERHAND21_NAMES, joints.INTERHAND21_TO_MANO21),
    "openpose": (joints.OPENPOSE21_NAMES, joints.OPENPOSE21_TO_MANO21),
}

# The literal MAPs of formats/joints.md, checked there against WildHands and the AssemblyHands toolkit.
DOC_ASSEMBLYHANDS = [20, 7, 6, 5, 11, 10, 9, 19, 18, 17, 15, 14, 13, 3, 2, 1, 0, 4, 8, 12, 16]
DOC_OPENPOSE = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]


def test_mano21_tree():
    assert len(joints.MANO21_NAMES) == len(set(joints.MANO21_NAMES)) == 21
    assert joints.MANO21_PARENTS[0] == -1 and len(joints.SKELETON_EDGES) == 20
    for child, parent in enumerate(joints.MANO21_PARENTS[1:], start=1):
        name, parent_name = joints.MANO21_NAMES[child], joints.MANO21_NAMES[parent]
        if name.endswith("1"):  # MCP / thumb CMC hang off the wrist
            assert parent_name == "wrist"
        else:  # every other joint hangs off the previous joint of its finger
            assert parent_name == name[:-1] + str(int(name[-1]) - 1)
    # formats/joints.md: fingertips 16-20 are thumb, index, middle, ring, pinky
    assert joints.MANO21_NAMES[16:] == ("thumb4", "index4", "middle4", "ring4", "pinky4")


def test_remaps_match_the_documented_tables():
    assert joints.ASSEMBLYHANDS21_TO_MANO21.tolist() == DOC_ASSEMBLYHANDS
    assert joints.OPENPOSE21_TO_MANO21.tolist() == DOC_OPENPOSE
    assert joints.ARCTIC_TO_MANO21.tolist() == list(range(21))


@pytest.mark.parametrize("name", REMAPS)
def test_remap_is_a_permutation_that_keeps_the_tree(name):
    order, index = REMAPS[name]
    assert sorted(index.tolist()) == list(range(21))
    # The source's own tree, by anatomy: a finger joint k hangs off joint k-1 of its finger, k=1 off the wrist.
    def anatomical_parent(joint: str) -> str:
        return "wrist" if joint.endswith("1") else joint[:-1] + str(int(joint[-1]) - 1)

    source_edges = {(order.index(anatomical_parent(j)), i) for i, j in enumerate(order) if j != "wrist"}
    mapped_edges = {(int(index[parent]), int(index[child])) for parent, child in joints.SKELETON_EDGES}
    assert mapped_edges == source_edges


# formats/joints.md, written out as the documents list the joints (anatomical names, not handdata's):
DOC_MANO21 = ["wrist", "index MCP", "index PIP", "index DIP", "middle MCP", "middle PIP", "middle DIP", "pinky MCP",
              "pinky PIP", "pinky DIP", "ring MCP", "ring PIP", "ring DIP", "thumb CMC", "thumb MCP", "thumb IP",
              "thumb tip", "index tip", "middle tip", "ring tip", "pinky tip"]
# AssemblyHands per hand: "0 thumb tip, 1 thumb IP, 2 thumb MCP, 3 thumb CMC, 4 index tip, 5 DIP, 6 PIP, 7 MCP,
# 8-11 middle tip->MCP, 12-15 ring tip->MCP, 16-19 pinky tip->MCP, 20 wrist"
DOC_ASSEMBLYHANDS_NAMES = ["thumb tip", "thumb IP", "thumb MCP", "thumb CMC"] + [
    f"{finger} {joint}" for finger in ("index", "middle", "ring", "pinky") for joint in ("tip", "DIP", "PIP", "MCP")
] + ["wrist"]
# OpenPose / Ego-Exo4D / H2O: "0 wrist, 1-4 thumb CMC->tip, 5-8 index MCP->tip, 9-12 middle, 13-16 ring, 17-20 pinky"
DOC_OPENPOSE_NAMES = ["wrist", "thumb CMC", "thumb MCP", "thumb IP", "thumb tip"] + [
    f"{finger} {joint}" for finger in ("index", "middle", "ring", "pinky") for joint in ("MCP", "PIP", "DIP", "tip")]
DOCUMENTED = {"interhand": DOC_ASSEMBLYHANDS_NAMES, "openpose": DOC_OPENPOSE_NAMES}


@pytest.mark.parametrize("name", sorted(DOCUMENTED))
def test_remaps_follow_the_documented_joint_lists(name):
    """MAP[i] = where the source stores the joint that mano21 has at i, both by the documents' own names."""
    source = DOCUMENTED[name]
    assert sorted(source) == sorted(DOC_MANO21)
    expected = [source.index(joint) for joint in DOC_MANO21]
    assert REMAPS[name][1].tolist() == expected


@settings(max_examples=50, deadline=None)
@given(hand=arrays(np.float64, (21, 3), elements=st.floats(-1, 1)), name=st.sampled_from(sorted(REMAPS)))
def test_remap_keeps_bone_lengths(hand, name):
    """A hand written out in the source's documented order comes back as the same mano21 hand."""
    source = np.empty_like(hand)
    for i, joint in enumerate(DOCUMENTED[name]):
        source[i] = hand[DOC_MANO21.index(joint)]
    remapped = joints.remap(source, REMAPS[name][1])
    np.testing.assert_array_equal(remapped, hand)
    np.testing.assert_allclose(joints.bone_lengths(remapped), joints.bone_lengths(hand))


def test_remap_handles_batches_and_rejects_wrong_counts():
    batch = np.random.default_rng(0).normal(size=(4, 2, 21, 3))
    out = joints.remap(batch, joints.INTERHAND21_TO_MANO21)
    assert out.shape == batch.shape
    np.testing.assert_array_equal(out[..., 0, :], batch[..., 20, :])  # the wrist comes first
    with pytest.raises(ValueError, match="21 joints"):
        joints.remap(np.zeros((42, 3)), joints.INTERHAND21_TO_MANO21)


def test_assemblyhands_left_hand_is_the_same_map_into_joints_21_to_41():
    both = np.arange(42 * 3, dtype=float).reshape(42, 3)
    left = joints.remap(both[joints.ASSEMBLYHANDS42_SIDES["left"]], joints.ASSEMBLYHANDS21_TO_MANO21)
    np.testing.assert_array_equal(left[0], both[41])  # left wrist is AssemblyHands joint 41


def test_egoexo4d_names():
    assert joints.egoexo4d_name("right", "thumb1") == "right_thumb_1"
    assert joints.egoexo4d_name("left", "pinky4") == "left_pinky_4"
    assert joints.egoexo4d_name("left", "wrist") == "left_wrist"


# ------------------------------------------------------------------------------------ each source's own names
# The anatomical name of each mano21 joint (DOC_MANO21 above) against each source's names, translated by the
# source's own words; every map is derived from these lists here, independently of handdata.core.joints.

# CMU-Perceptual-Computing-Lab/openpose@5c5d965 src/openpose/pose/poseParameters.cpp:182-186 (the right hand of
# BODY_135, after the wrist: its 21-point hand model is the wrist, 0, then these, handParameters.hpp:13 pairs 0-1, 0-5)
OPENPOSE_SOURCE = ["Wrist", "RThumb1CMC", "RThumb2Knuckles", "RThumb3IP", "RThumb4FingerTip", "RIndex1Knuckles",
                   "RIndex2PIP", "RIndex3DIP", "RIndex4FingerTip", "RMiddle1Knuckles", "RMiddle2PIP", "RMiddle3DIP",
                   "RMiddle4FingerTip", "RRing1Knuckles", "RRing2PIP", "RRing3DIP", "RRing4FingerTip",
                   "RPinky1Knuckles", "RPinky2PIP", "RPinky3DIP", "RPinky4FingerTip"]
OPENPOSE_WORDS = {"CMC": "CMC", "Knuckles": "MCP", "IP": "IP", "PIP": "PIP", "DIP": "DIP", "FingerTip": "tip"}
# facebookresearch/InterHand2.6M annotations/skeleton.txt as its maintainer quotes it (InterHand2.6M#27):
# name, index, parent. Joint k of a finger counts from the tip (4) down: thumb 3 IP, 2 MCP, 1 CMC; fingers 3 DIP,
# 2 PIP, 1 MCP.
INTERHAND_SOURCE = [("r_thumb4", 0, 1), ("r_thumb3", 1, 2), ("r_thumb2", 2, 3), ("r_thumb1", 3, 20),
                    ("r_index4", 4, 5), ("r_index3", 5, 6), ("r_index2", 6, 7), ("r_index1", 7, 20),
                    ("r_middle4", 8, 9), ("r_middle3", 9, 10), ("r_middle2", 10, 11), ("r_middle1", 11, 20),
                    ("r_ring4", 12, 13), ("r_ring3", 13, 14), ("r_ring2", 14, 15), ("r_ring1", 15, 20),
                    ("r_pinky4", 16, 17), ("r_pinky3", 17, 18), ("r_pinky2", 18, 19), ("r_pinky1", 19, 20),
                    ("r_wrist", 20, -1)]
# facebookresearch/assemblyhands-toolkit@73fe963 src/dataset/__init__.py:8-15: panoptic (OpenPose) [i] =
# AssemblyHands [JMAP[i]], per hand (README.md:70-85: 0-20 right, 21-41 left)
JMAP_INTERHAND_TO_PANOPTIC = [20, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8, 15, 14, 13, 12, 19, 18, 17, 16]
# facebookresearch/hot3d@e814021 hot3d/data_loaders/hand_common.py:44-66 (LANDMARK_INDEX_TO_NAMING's values)
UMETRACK_SOURCE = ["Thumb fingertip", "Index finger fingertip", "Middle finger fingertip", "Ring finger fingertip",
                   "Pinky finger fingertip", "Wrist joint", "Thumb intermediate frame", "Thumb distal frame",
                   "Index proximal frame", "Index intermediate frame", "Index distal frame", "Middle proximal frame",
                   "Middle intermediate frame", "Middle distal frame", "Ring proximal frame",
                   "Ring intermediate frame", "Ring distal frame", "Pinky proximal frame", "Pinky intermediate frame",
                   "Pinky distal frame", "Palm center"]
# facebookresearch/hand_tracking_toolkit@ffb20d0 hand_models/mano_hand_model.py:48-69: landmark k = MANO's joint
# MAP[k] (its MANO: 16 joints + tips 744, 320, 443, 554, 671, lines 82-88: mano21); the palm has none
MANO_TO_CANONICAL_LANDMARK_MAPPING = [16, 17, 18, 19, 20, 0, 14, 15, 1, 2, 3, 4, 5, 6, 10, 11, 12, 7, 8, 9]


def _openpose_anatomy(name: str) -> str:
    if name == "Wrist":
        return "wrist"
    finger = next(f for f in ("Thumb", "Index", "Middle", "Ring", "Pinky") if name[1:].startswith(f))
    return f"{finger.lower()} {OPENPOSE_WORDS[name[1 + len(finger) + 1:]]}"


def _interhand_anatomy(name: str) -> str:
    if name == "r_wrist":
        return "wrist"
    finger, k = name[2:-1], int(name[-1])
    words = ("CMC", "MCP", "IP", "tip") if finger == "thumb" else ("MCP", "PIP", "DIP", "tip")
    return f"{finger} {words[k - 1]}"


def _umetrack_anatomy(name: str) -> str:
    if name in ("Wrist joint", "Palm center"):
        return name.split()[0].lower()
    finger = name.split()[0].lower()
    # a thumb has no proximal frame in UmeTrack: its intermediate frame is the MCP, its distal one the IP
    words = {"proximal": "MCP", "intermediate": "MCP" if finger == "thumb" else "PIP",
             "distal": "IP" if finger == "thumb" else "DIP", "fingertip": "tip"}
    return f"{finger} {words[name.split()[-2 if name.endswith('frame') else -1]]}"


SOURCES = {"openpose21": [_openpose_anatomy(n) for n in OPENPOSE_SOURCE],
           "interhand21": [_interhand_anatomy(n) for n, _, _ in INTERHAND_SOURCE],
           "assemblyhands21": [_interhand_anatomy(n) for n, _, _ in INTERHAND_SOURCE],
           "umetrack21": [_umetrack_anatomy(n) for n in UMETRACK_SOURCE]}


@pytest.mark.parametrize("order", sorted(SOURCES))
def test_each_map_agrees_with_its_sources_joint_names(order):
    anatomy = SOURCES[order]
    to_mano = [anatomy.index(j) if j in anatomy else -1 for j in DOC_MANO21]
    from_mano = [DOC_MANO21.index(j) if j in DOC_MANO21 else -1 for j in anatomy]
    assert joints.joint_map(order, "mano21").tolist() == to_mano
    assert joints.joint_map("mano21", order).tolist() == from_mano
    assert order in joints.JOINT_ORDER_SOURCES


def test_interhands_skeleton_is_the_tree_of_its_order():
    assert joints.parents("interhand21").tolist() == [parent for _, _, parent in INTERHAND_SOURCE]
    assert [i for _, i, _ in INTERHAND_SOURCE] == list(range(21))


def test_assemblyhands_toolkits_own_map_to_openpose():
    assert joints.joint_map("assemblyhands21", "openpose21").tolist() == JMAP_INTERHAND_TO_PANOPTIC


def test_the_hand_tracking_toolkits_mano_to_umetrack_landmarks():
    mapped = joints.joint_map("mano21", "umetrack21")
    assert mapped[:20].tolist() == MANO_TO_CANONICAL_LANDMARK_MAPPING and mapped[20] == -1  # palm
    assert joints.joint_map("umetrack21", "mano21")[joints.MANO21_NAMES.index("thumb1")] == -1  # no thumb CMC


@pytest.mark.parametrize("order", ["openpose21", "interhand21", "assemblyhands21"])
def test_mano21_there_and_back_is_the_identity(order):
    hand = np.random.default_rng(1).normal(size=(3, 21, 3)).astype(np.float32)
    there = joints.reorder(hand, "mano21", order)
    np.testing.assert_array_equal(joints.reorder(there, order, "mano21"), hand)
    valid = np.random.default_rng(2).random((3, 21)) > 0.5
    np.testing.assert_array_equal(joints.reorder(joints.reorder(valid, "mano21", order, axis=-1), order, "mano21",
                                                 axis=-1), valid)


def test_umetrack_there_and_back_loses_only_what_it_has_not():
    hand = np.arange(21 * 3, dtype=np.float64).reshape(21, 3)
    there = joints.reorder(hand, "mano21", "umetrack21")
    assert np.isnan(there[20]).all()  # the palm centre is not a mano21 joint
    back = joints.reorder(there, "umetrack21", "mano21")
    thumb1 = joints.MANO21_NAMES.index("thumb1")
    assert np.isnan(back[thumb1]).all()
    np.testing.assert_array_equal(np.delete(back, thumb1, 0), np.delete(hand, thumb1, 0))
    assert not joints.reorder(np.ones(21, bool), "mano21", "umetrack21", axis=-1)[20]
