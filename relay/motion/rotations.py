"""Rotation helpers for the simulated performer: ``(..., 3, 3)`` matrices, float64.

The performer works with rotation matrices (no sign ambiguity, so finite differences of
them are safe) and converts to Hamilton quaternions ``(w, x, y, z)`` only at the end.
A rotation ``R`` of a body B in a world W maps body vectors into the world, ``v_W = R v_B``
(coordinates.md section 2).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def rot_x(a: Array | float) -> Array:
    """Rotations about X by ``a`` radians, shape ``a.shape + (3, 3)``."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape((*a.shape, 3, 3))


def rot_y(a: Array | float) -> Array:
    """Rotations about Y by ``a`` radians."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape((*a.shape, 3, 3))


def rot_z(a: Array | float) -> Array:
    """Rotations about Z by ``a`` radians."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape((*a.shape, 3, 3))


def euler_yxz(angles: Array) -> Array:
    """BVH ``Yrotation Xrotation Zrotation`` channels (radians, ``(..., 3)`` in that
    order) as matrices: ``R = Ry(a) Rx(b) Rz(c)`` (intrinsic, as BVH applies them)."""
    angles = np.asarray(angles, dtype=np.float64)
    return rot_y(angles[..., 0]) @ rot_x(angles[..., 1]) @ rot_z(angles[..., 2])


def matrix_to_quat(r: Array) -> Array:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` for rotation matrices."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # Four candidates (Shepperd): each is accurate when its squared component is largest.
    t = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    k = np.argmax(t, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(t, k[..., None], -1)[..., 0], 1e-300)) * 2
    a21, a12 = r[..., 2, 1], r[..., 1, 2]
    a02, a20 = r[..., 0, 2], r[..., 2, 0]
    a10, a01 = r[..., 1, 0], r[..., 0, 1]
    cand = np.stack(
        [
            np.stack([s / 4, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s], -1),
            np.stack([(a21 - a12) / s, s / 4, (a01 + a10) / s, (a02 + a20) / s], -1),
            np.stack([(a02 - a20) / s, (a01 + a10) / s, s / 4, (a12 + a21) / s], -1),
            np.stack([(a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, s / 4], -1),
        ],
        axis=-2,
    )
    q: Array = np.take_along_axis(cand, k[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out: Array = np.where(q[..., :1] < 0, -q, q)
    return out


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices for unit quaternions ``(w, x, y, z)``."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return out.reshape((*q.shape[:-1], 3, 3))


def vee(skew: Array) -> Array:
    """The vector of the antisymmetric part of ``(..., 3, 3)`` matrices."""
    return 0.5 * np.stack(
        [
            skew[..., 2, 1] - skew[..., 1, 2],
            skew[..., 0, 2] - skew[..., 2, 0],
            skew[..., 1, 0] - skew[..., 0, 1],
        ],
        axis=-1,
    )


def transpose(r: Array) -> Array:
    """Inverse rotations (transposes of the last two axes)."""
    out: Any = np.swapaxes(r, -1, -2)
    return np.asarray(out)


def frame_from_axes(x: Array, ref: Array) -> Array:
    """The rotation whose columns are ``x`` (normalised), ``y`` = ``ref`` made orthogonal
    to ``x`` and ``z = x × y``."""
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = ref - np.sum(ref * x, axis=-1, keepdims=True) * x
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)
