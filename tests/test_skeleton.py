"""Bone tables against calc-stream.md section 4, written out from the spec's table."""

import pytest

from relay.skeleton import get_skeleton, topological_order

LEGACY_BODY = {
    0: ("Hips", -1),
    1: ("RightUpLeg", 0),
    2: ("RightLeg", 1),
    3: ("RightFoot", 2),
    4: ("LeftUpLeg", 0),
    5: ("LeftLeg", 4),
    6: ("LeftFoot", 5),
    7: ("RightShoulder", 17),
    8: ("RightArm", 7),
    9: ("RightForeArm", 8),
    10: ("RightHand", 9),
    11: ("LeftShoulder", 17),
    12: ("LeftArm", 11),
    13: ("LeftForeArm", 12),
    14: ("LeftHand", 13),
    15: ("Head", 16),
    16: ("Neck", 17),
    17: ("Spine3", 18),
    18: ("Spine2", 19),
    19: ("Spine1", 20),
    20: ("Spine", 0),
}


@pytest.mark.parametrize("n", [21, 59])
def test_legacy_body_matches_spec(n: int) -> None:
    sk = get_skeleton("axis-neuron", n)
    assert len(sk) == n
    for i, (name, parent) in LEGACY_BODY.items():
        assert sk.bones[i] == name
        assert sk.parents[i] == parent


def test_fingers_hang_off_the_hands() -> None:
    sk = get_skeleton("axis-neuron", 59)
    assert sk.bones[21:24] == ("RightHandThumb1", "RightHandThumb2", "RightHandThumb3")
    assert sk.parents[21:24] == (10, 21, 22)
    assert sk.bones[24:28] == (
        "RightInHandIndex",
        "RightHandIndex1",
        "RightHandIndex2",
        "RightHandIndex3",
    )
    assert sk.parents[24:28] == (10, 24, 25, 26)
    assert sk.bones[40] == "LeftHandThumb1" and sk.parents[40] == 14
    assert sk.bones[55:59] == (
        "LeftInHandPinky",
        "LeftHandPinky1",
        "LeftHandPinky2",
        "LeftHandPinky3",
    )
    assert sk.parents[55:59] == (14, 55, 56, 57)


def test_axis_studio_naming() -> None:
    sk = get_skeleton("axis-studio", 59)
    assert sk.bones[16] == "Neck1" and sk.bones[17] == "Neck"
    # Hips > Spine > Spine1 > Spine2 > Neck > Neck1 > Head, shoulders under Spine2
    chain = []
    i = sk.index("Head")
    while i >= 0:
        chain.append(sk.bones[i])
        i = sk.parents[i]
    assert chain == ["Head", "Neck1", "Neck", "Spine2", "Spine1", "Spine", "Hips"]
    assert sk.parents[sk.index("LeftShoulder")] == sk.index("Spine2")
    assert sk.parents[sk.index("RightShoulder")] == sk.index("Spine2")


def test_groups_and_lookup() -> None:
    sk = get_skeleton("axis-neuron", 59)
    g = sk.groups()
    assert g["body"] == tuple(range(21))
    assert g["fingers"] == tuple(range(21, 59))
    assert g["left-hand"][0] == 14 and set(g["left-hand"][1:]) == set(range(40, 59))
    assert sk.index("lefthand") == 14
    with pytest.raises(KeyError):
        sk.index("Tail")


def test_topological_order_puts_parents_first() -> None:
    for variant in ("axis-neuron", "axis-studio"):
        sk = get_skeleton(variant, 59)  # type: ignore[arg-type]
        order = topological_order(sk.parents)
        seen: set[int] = set()
        for i in order:
            assert sk.parents[i] < 0 or sk.parents[i] in seen
            seen.add(i)
        assert sorted(order) == list(range(59))


def test_unknown_skeleton_is_refused() -> None:
    with pytest.raises(ValueError, match="21 or 59"):
        get_skeleton("axis-neuron", 22)
