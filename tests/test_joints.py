"""mano21 and the remaps: each is a permutation that keeps the kinematic tree and every bone length."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from handdata.core import joints

REMAPS = {
    "interhand": (joints.INTERHAND21_ORDER, joints.INTERHAND21_TO_MANO21),
    "openpose": (joints.OPENPOSE21_ORDER, joints.OPENPOSE21_TO_MANO21),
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
    assert joints.ASSEMBLYHANDS_TO_MANO21.tolist() == DOC_ASSEMBLYHANDS
    assert joints.EPICHANDS_TO_MANO21.tolist() == DOC_ASSEMBLYHANDS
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
    left = joints.remap(both[21:], joints.ASSEMBLYHANDS_TO_MANO21)
    np.testing.assert_array_equal(left[0], both[41])  # left wrist is AssemblyHands joint 41


def test_egoexo4d_names():
    assert joints.egoexo4d_name("right", "thumb1") == "right_thumb_1"
    assert joints.egoexo4d_name("left", "pinky4") == "left_pinky_4"
    assert joints.egoexo4d_name("left", "wrist") == "left_wrist"
