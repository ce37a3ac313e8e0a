"""Joint sets, their maps onto COCO-17 and the bone priors."""
import numpy as np
import pytest
from edgepose.proto import joints


def test_maps_pick_the_same_named_joint():
    for layout, names in joints.JOINT_SETS.items():
        mapping = joints.TO_COCO17[layout]
        for coco_index, source_index in enumerate(mapping):
            if source_index >= 0:
                assert names[source_index] == joints.COCO17[coco_index]
    assert joints.TO_COCO17["coco17"] == tuple(range(17))
    assert -1 not in joints.TO_COCO17["body25"] and -1 not in joints.TO_COCO17["blazepose33"]
    assert joints.TO_COCO17["body25"][5] == 5 and joints.TO_COCO17["body25"][6] == 2   # left/right shoulders


def test_remap_moves_values_and_zeroes_what_is_missing():
    body25 = np.arange(25 * 3, dtype=float).reshape(25, 3)
    coco = joints.remap_to_coco17(body25, "body25")
    assert coco.shape == (17, 3)
    assert np.array_equal(coco[6], body25[2])   # right shoulder
    with pytest.raises(ValueError, match="unknown"):
        joints.remap_to_coco17(body25, "h36m")


def test_flip_is_an_involution_that_swaps_sides():
    flip = np.asarray(joints.FLIP)
    assert np.array_equal(flip[flip], np.arange(17))
    assert joints.COCO17[joints.FLIP[9]] == "right_wrist"


def test_bones_connect_every_joint_with_positive_priors():
    touched = {p for bone in joints.BONES for p in (bone.parent, bone.child)}
    assert set(range(17)) <= touched
    assert all(bone.length_m > 0 and bone.sigma_m > 0 for bone in joints.BONES)
