"""The legacy Axis Neuron skeleton with real proportions, and vectorised forward kinematics.

Bone lengths come from the OFFSET lines of the packaged Axis Neuron recording (cm to m);
its joints are in BVH order and are mapped by name onto Calc order
(calc-stream.md section 4). Everything here is in **BVH axes** (X = the performer's
left, Y = up, Z = forward at calibration): a joint rotation is the BVH parent-to-child
rotation, identity at the T-pose. :func:`bvh_to_global` gives the constant map into the
Global frame (X north, Y east, Z down) for a calibration heading.

Conventions the performer exports (coordinates.md section 1):

- ``bvh-global``: ``R_bvh(k)``, the bone's BVH axes carried along with it, in BVH axes;
  ``bvh-local``: ``R_bvh(parent)^T R_bvh(k)``.
- ``bone-global``: ``M R_bvh(k) B0(k)`` where ``M`` maps BVH axes to Global and ``B0(k)``
  is the bone's own frame at the T-pose (:func:`bone_frames`): X along the bone (towards
  its main child or end site), Y the BVH up axis made orthogonal to X (the BVH forward
  axis for bones within 45 degrees of vertical), Z = X x Y. ``bone-local``:
  ``bone_global(parent)^T bone_global(k)`` (the root's is its global one).
- ``sensor-global``: ``bone_global(k) S(k)`` with the fixed mounting offset
  ``S(k) = Rx(roll(k)) Ry(10 deg)`` in the bone frame (:data:`SENSOR_ROLL_DEG`): the sensor
  is strapped rolled about the bone (on the back of the torso and head, on the front of
  the legs and top of the feet, on the outside of the arms, on the back of the hands and
  fingers) and pitched 10 degrees by its strap, so no sensor is aligned with its bone.
  Every sensor sits at its bone's origin (the joint), so the accelerometer reads the
  acceleration of the bone's reported position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from relay.motion.bvh import load_recording
from relay.motion.rotations import Array, frame_from_axes, rot_x, rot_y
from relay.skeleton import get_skeleton

MAIN_CHILD = {
    "Hips": "Spine",
    "Spine3": "Neck",
    "RightHand": "RightInHandMiddle",
    "LeftHand": "LeftInHandMiddle",
}
"""Bones with several children: the child their X axis points to."""

SENSOR_TILT_DEG = 10.0


def _roll(name: str) -> float:
    if name.startswith(("Hips", "Spine", "Neck", "Head")):
        return 180.0  # on the back
    if name in ("LeftArm", "LeftForeArm"):
        return 90.0  # on the outside of the left arm
    if name in ("RightArm", "RightForeArm"):
        return -90.0
    return 0.0  # legs: front; feet: top; shoulders, hands, fingers: top / back


SENSOR_ROLL_DEG: dict[str, float] = {
    name: _roll(name) for name in get_skeleton("axis-neuron", 59).bones
}
"""Roll of each sensor about its bone's X axis (degrees), before the 10-degree tilt."""


@dataclass(frozen=True, slots=True, eq=False)
class Rig:
    """The skeleton in Calc order, ``n`` = 21 or 59 bones."""

    n: int
    names: tuple[str, ...]
    parents: NDArray[np.intp]
    offsets: Array
    """``(n, 3)`` offset of each bone's origin from its parent's, parent BVH axes (m)."""
    end_sites: dict[int, Array]
    """End-site offsets (m) of the leaf bones that have one (feet, head, fingertips)."""
    levels: tuple[tuple[NDArray[np.intp], NDArray[np.intp]], ...]
    """``(bones, their parents)`` per depth below the root, in order."""
    bone_frames: Array
    """``(n, 3, 3)`` ``B0``: each bone's own frame at the T-pose, in BVH axes."""
    sensor_mounts: Array
    """``(n, 3, 3)`` ``S``: each sensor's frame in its bone's frame."""
    rest_positions: Array
    """``(n, 3)`` bone origins at the T-pose, relative to the hips (m, BVH axes)."""

    @property
    def _offset_columns(self) -> Array:
        return self.offsets[:, :, None]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def forward(self, root_pos: Array, local: Array) -> tuple[Array, Array]:
        """Forward kinematics for ``(..., 3)`` root positions and ``(..., n, 3, 3)``
        joint rotations: ``(..., n, 3)`` positions and ``(..., n, 3, 3)`` global
        rotations, all in BVH axes."""
        batch = local.shape[:-3]
        rot = np.empty((*batch, self.n, 3, 3))
        pos = np.empty((*batch, self.n, 3))
        rot[..., 0, :, :] = local[..., 0, :, :]
        pos[..., 0, :] = root_pos
        for idx, par in self.levels:
            parent_rot = rot[..., par, :, :]
            rot[..., idx, :, :] = parent_rot @ local[..., idx, :, :]
            pos[..., idx, :] = pos[..., par, :] + (parent_rot @ self._offset_columns[idx])[..., 0]
        return pos, rot


def bvh_to_global(heading_deg: float) -> Array:
    """``M``: BVH axes to Global (X north, Y east, Z down) for a performer whose forward
    (BVH +Z) points ``heading_deg`` from north towards east. Columns: left, up, forward."""
    h = math.radians(heading_deg)
    forward = np.array([math.cos(h), math.sin(h), 0.0])
    up = np.array([0.0, 0.0, -1.0])
    left = np.cross(up, forward)
    return np.stack([left, up, forward], axis=-1)


@lru_cache(maxsize=2)
def get_rig(n_bones: int = 59) -> Rig:
    """The rig for 21 or 59 bones, built once from the recording's hierarchy."""
    skeleton = get_skeleton("axis-neuron", n_bones)
    bvh = load_recording()
    by_name = {j.name: j for j in bvh.joints}
    names = skeleton.bones
    offsets = np.zeros((n_bones, 3))
    end_sites: dict[int, Array] = {}
    for i, name in enumerate(names):
        joint = by_name[name]
        parent = skeleton.parents[i]
        bvh_parent = bvh.joints[joint.parent].name if joint.parent >= 0 else None
        expected = names[parent] if parent >= 0 else None
        if bvh_parent != expected:
            raise ValueError(f"{name}: BVH parent {bvh_parent}, Calc parent {expected}")
        offsets[i] = np.array(joint.offset) / 100.0 if parent >= 0 else 0.0
        if joint.end_site is not None:
            end_sites[i] = np.array(joint.end_site) / 100.0
    parents = np.array(skeleton.parents, dtype=np.intp)
    depth = np.zeros(n_bones, dtype=int)
    for i in range(n_bones):
        j, d = i, 0
        while parents[j] >= 0:
            j, d = int(parents[j]), d + 1
        depth[i] = d
    levels = tuple(
        (
            np.flatnonzero(depth == d).astype(np.intp),
            parents[np.flatnonzero(depth == d)].astype(np.intp),
        )
        for d in range(1, int(depth.max()) + 1)
    )
    rest = np.zeros((n_bones, 3))
    for d_idx, par in levels:
        rest[d_idx] = rest[par] + offsets[d_idx]
    # Bone frames: X towards the main child (or the end site, or along the parent's line).
    full = get_skeleton("axis-neuron", 59)
    frames = np.zeros((n_bones, 3, 3))
    up, forward = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    for i, name in enumerate(names):
        joint = by_name[name]
        children = [c for c, p in enumerate(full.parents) if p == i]
        if name in MAIN_CHILD:
            x = np.array(by_name[MAIN_CHILD[name]].offset)
        elif children:
            x = np.array(by_name[full.bones[children[0]]].offset)
        elif joint.end_site is not None:
            x = np.array(joint.end_site)
        else:
            x = np.array(joint.offset)
        x = x / np.linalg.norm(x)
        ref = forward if abs(float(x @ up)) > math.cos(math.radians(45)) else up
        frames[i] = frame_from_axes(x, ref)
    rolls = np.radians([SENSOR_ROLL_DEG[name] for name in names])
    mounts = rot_x(rolls) @ rot_y(math.radians(SENSOR_TILT_DEG))
    return Rig(
        n=n_bones,
        names=names,
        parents=parents,
        offsets=offsets,
        end_sites=end_sites,
        levels=levels,
        bone_frames=frames,
        sensor_mounts=mounts,
        rest_positions=rest,
    )
