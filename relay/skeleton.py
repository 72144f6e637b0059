"""Bone tables for the Calc stream (calc-stream.md section 4).

Calc order is not BVH order. Two naming variants share the indices:

- ``axis-neuron`` (legacy, "PN Pro"): Hips > Spine > Spine1 > Spine2 > Spine3 > Neck > Head,
  shoulders under Spine3. The default for Axis Neuron sources.
- ``axis-studio``: index 16 is ``Neck1`` and 17 ``Neck``; Hips > Spine > Spine1 > Spine2 >
  Neck > Neck1 > Head with the shoulders under Spine2 (index 18).

Each comes with 21 bones (body only) or 59 (with fingers).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

SkeletonVariant = Literal["axis-neuron", "axis-studio"]
SKELETON_VARIANTS: tuple[SkeletonVariant, ...] = ("axis-neuron", "axis-studio")
BONE_COUNTS = (21, 59)

_BODY_LEGACY: tuple[tuple[str, int], ...] = (
    ("Hips", -1),
    ("RightUpLeg", 0),
    ("RightLeg", 1),
    ("RightFoot", 2),
    ("LeftUpLeg", 0),
    ("LeftLeg", 4),
    ("LeftFoot", 5),
    ("RightShoulder", 17),
    ("RightArm", 7),
    ("RightForeArm", 8),
    ("RightHand", 9),
    ("LeftShoulder", 17),
    ("LeftArm", 11),
    ("LeftForeArm", 12),
    ("LeftHand", 13),
    ("Head", 16),
    ("Neck", 17),
    ("Spine3", 18),
    ("Spine2", 19),
    ("Spine1", 20),
    ("Spine", 0),
)


def _fingers() -> list[tuple[str, int]]:
    """Bones 21-58: per hand a thumb (3 segments) and four fingers (InHand + 3)."""
    out: list[tuple[str, int]] = []
    for side, hand in (("Right", 10), ("Left", 14)):
        first = len(_BODY_LEGACY) + len(out)
        out.append((f"{side}HandThumb1", hand))
        out.append((f"{side}HandThumb2", first))
        out.append((f"{side}HandThumb3", first + 1))
        for finger in ("Index", "Middle", "Ring", "Pinky"):
            base = len(_BODY_LEGACY) + len(out)
            out.append((f"{side}InHand{finger}", hand))
            out.append((f"{side}Hand{finger}1", base))
            out.append((f"{side}Hand{finger}2", base + 1))
            out.append((f"{side}Hand{finger}3", base + 2))
    return out


_FINGERS = tuple(_fingers())


def _studio_body() -> tuple[tuple[str, int], ...]:
    body = list(_BODY_LEGACY)
    # Axis Studio: 16 = Neck1, 17 = Neck; chain Spine2(18) > Neck(17) > Neck1(16) > Head(15);
    # shoulders hang off Spine2 (18).
    body[16] = ("Neck1", 17)
    body[17] = ("Neck", 18)
    body[7] = ("RightShoulder", 18)
    body[11] = ("LeftShoulder", 18)
    return tuple(body)


@dataclass(frozen=True, slots=True)
class Skeleton:
    """A bone table: names and parent indices in Calc order (-1 for the root)."""

    name: SkeletonVariant
    bones: tuple[str, ...]
    parents: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.bones)

    def index(self, bone: str) -> int:
        """The index of a bone by name (case-insensitive); raises KeyError."""
        try:
            return self._lookup()[bone.lower()]
        except KeyError:
            raise KeyError(bone) from None

    def _lookup(self) -> dict[str, int]:
        return {b.lower(): i for i, b in enumerate(self.bones)}

    def groups(self) -> dict[str, tuple[int, ...]]:
        """Named bone groups of the subscription grammar (subscriber-api.md section 1)."""
        n = len(self.bones)
        fingers = tuple(range(21, n))
        right = (10, *[i for i in fingers if self.bones[i].startswith("Right")])
        left = (14, *[i for i in fingers if self.bones[i].startswith("Left")])
        return {
            "all": tuple(range(n)),
            "body": tuple(range(21)),
            "fingers": fingers,
            "right-hand": right if n > 21 else (10,),
            "left-hand": left if n > 21 else (14,),
        }

    def describe(self) -> dict[str, object]:
        """The skeleton as the hello message shows it."""
        return {"name": self.name, "bones": list(self.bones), "parents": list(self.parents)}


def _make(variant: SkeletonVariant, n_bones: int) -> Skeleton:
    body = _BODY_LEGACY if variant == "axis-neuron" else _studio_body()
    table: Sequence[tuple[str, int]] = body if n_bones == 21 else (*body, *_FINGERS)
    return Skeleton(
        name=variant,
        bones=tuple(name for name, _ in table),
        parents=tuple(parent for _, parent in table),
    )


_SKELETONS = {(v, n): _make(v, n) for v in SKELETON_VARIANTS for n in BONE_COUNTS}


def get_skeleton(variant: SkeletonVariant = "axis-neuron", n_bones: int = 59) -> Skeleton:
    """The bone table of a variant for 21 or 59 bones; ValueError for anything else."""
    try:
        return _SKELETONS[(variant, n_bones)]
    except KeyError:
        raise ValueError(
            f"no skeleton {variant!r} with {n_bones} bones; "
            f"variants {', '.join(SKELETON_VARIANTS)} with 21 or 59 bones"
        ) from None


def topological_order(parents: Sequence[int]) -> tuple[int, ...]:
    """Bone indices ordered so that every parent comes before its children."""
    order: list[int] = []
    placed: set[int] = set()
    pending = list(range(len(parents)))
    while pending:
        rest = []
        for i in pending:
            p = parents[i]
            if p < 0 or p in placed:
                order.append(i)
                placed.add(i)
            else:
                rest.append(i)
        if len(rest) == len(pending):
            raise ValueError("bone parents contain a cycle")
        pending = rest
    return tuple(order)
