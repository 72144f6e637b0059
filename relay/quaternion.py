"""Vectorised Hamilton quaternions, ``(..., 4)`` arrays in ``w, x, y, z`` order.

Conventions (coordinates.md section 2): an orientation ``q`` of a body B in a world W maps
body vectors into the world, ``v_W = q * v_B * conj(q)``; composition is
``q_A<-C = q_A<-B * q_B<-C``.

Products are written as bilinear forms so that a whole frame costs one broadcast multiply
and one small matmul instead of sixteen column operations: ``(a * b)_i = sum_jk
T[j, k, i] a_j b_k`` (:data:`HAMILTON`), and the rotation matrix is quadratic in ``q``
(:data:`MATRIX`). The matrix form is the homogeneous one, exact for unit quaternions.

Euler angles (:func:`to_euler`) follow scipy's convention: an order of three distinct axis
letters, uppercase for intrinsic rotations (``"XYZ"``: ``R = Rx(a) Ry(b) Rz(c)``, each
turn about the already-turned axes), lowercase for extrinsic ones (``"xyz"``:
``R = Rz(c) Ry(b) Rx(a)``, each about the fixed axes); the angles come in the order of the
letters.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[Any]


def _hamilton() -> NDArray[np.float64]:
    t = np.zeros((4, 4, 4))
    # (a * b): w = a0b0 - a1b1 - a2b2 - a3b3, x = a0b1 + a1b0 + a2b3 - a3b2,
    #          y = a0b2 - a1b3 + a2b0 + a3b1, z = a0b3 + a1b2 - a2b1 + a3b0
    terms = {
        0: ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
        1: ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
        2: ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
        3: ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)),
    }
    for i, entries in terms.items():
        for j, k, sign in entries:
            t[j, k, i] = sign
    return t


def _matrix() -> NDArray[np.float64]:
    """``K[j, k, m, n]``: ``R(q)[m, n] = sum_jk K[j, k, m, n] q_j q_k`` (homogeneous)."""
    k = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)

    def add(m: int, n: int, *terms: tuple[int, int, float]) -> None:
        for a, b, c in terms:
            k[a, b, m, n] += c

    add(0, 0, (w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1))
    add(1, 1, (w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1))
    add(2, 2, (w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1))
    add(0, 1, (x, y, 2), (w, z, -2))
    add(1, 0, (x, y, 2), (w, z, 2))
    add(0, 2, (x, z, 2), (w, y, 2))
    add(2, 0, (x, z, 2), (w, y, -2))
    add(1, 2, (y, z, 2), (w, x, -2))
    add(2, 1, (y, z, 2), (w, x, 2))
    return k


HAMILTON = _hamilton()
"""``(4, 4, 4)``: ``(a * b)_i = sum_jk HAMILTON[j, k, i] a_j b_k``."""
MATRIX = _matrix()
"""``(4, 4, 3, 3)``: the rotation matrix as a quadratic form in ``q``."""
CONJ = np.array([1.0, -1.0, -1.0, -1.0])
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def product_tensor(conj_left: bool = False, dtype: Any = np.float64) -> FloatArray:
    """``(16, 4)``: ``multiply(a, b) == outer(a, b).reshape(-1, 16) @ product_tensor()``;
    with ``conj_left`` the product is ``conj(a) * b``."""
    t = HAMILTON * CONJ[:, None, None] if conj_left else HAMILTON
    return np.ascontiguousarray(t.reshape(16, 4), dtype=dtype)


def outer(a: FloatArray, b: FloatArray) -> FloatArray:
    """``(..., 16)``: every product ``a_j b_k``, row-major."""
    o = a[..., :, None] * b[..., None, :]
    return o.reshape((*o.shape[:-2], o.shape[-2] * o.shape[-1]))


def multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """The Hamilton product ``a * b`` of broadcastable ``(..., 4)`` arrays."""
    a, b = np.broadcast_arrays(np.asarray(a), np.asarray(b))
    t = product_tensor(dtype=np.result_type(a, b))
    out: FloatArray = outer(a, b) @ t
    return out


def conjugate(q: FloatArray) -> FloatArray:
    """``(w, -x, -y, -z)``."""
    out: FloatArray = np.asarray(q) * CONJ.astype(np.asarray(q).dtype)
    return out


def to_matrix(q: FloatArray) -> FloatArray:
    """``(..., 3, 3)`` rotation matrices of unit quaternions."""
    q = np.asarray(q)
    k = MATRIX.reshape(16, 9).astype(q.dtype)
    m: FloatArray = (outer(q, q) @ k).reshape((*q.shape[:-1], 3, 3))
    return m


def rotate(q: FloatArray, v: FloatArray) -> FloatArray:
    """``q * v * conj(q)`` for ``(..., 4)`` quaternions and ``(..., 3)`` vectors."""
    m = to_matrix(q)
    out: FloatArray = np.einsum("...ij,...j->...i", m, np.asarray(v))
    return out


def from_axis_angle(axis: FloatArray, angle: FloatArray) -> FloatArray:
    """Unit quaternions turning ``angle`` radians about ``axis`` (right-hand rule)."""
    axis = np.asarray(axis, dtype=np.float64)
    n = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = np.asarray(angle, dtype=np.float64)[..., None] / 2.0
    out: FloatArray = np.concatenate([np.cos(half), np.sin(half) * n], axis=-1)
    return out


EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
"""The six Tait-Bryan orders (intrinsic); their lowercase forms are extrinsic."""


def check_euler_order(order: str) -> bool:
    """True for the six intrinsic orders and their six extrinsic (lowercase) forms."""
    return order in EULER_ORDERS or order in tuple(o.lower() for o in EULER_ORDERS)


_AXIS = {"X": 0, "Y": 1, "Z": 2}
_LOCK = 1e-7


def matrix_to_euler(m: FloatArray, order: str) -> FloatArray:
    """``(..., 3)`` Euler angles in radians of ``(..., 3, 3)`` rotation matrices.

    At gimbal lock (middle angle +-90 degrees) the third angle is set to 0 and the first
    carries the whole turn, so the angles still compose to the same rotation.
    """
    if not check_euler_order(order):
        raise ValueError(f"euler order {order!r}: one of {', '.join(EULER_ORDERS)} or lowercase")
    m = np.asarray(m, dtype=np.float64)
    extrinsic = order.islower()
    # Extrinsic "abc" is intrinsic "CBA" with the angles reversed.
    axes_order = order.upper()[::-1] if extrinsic else order
    idx = [_AXIS[c] for c in axes_order]
    # Re-index the matrix so that the order becomes XYZ: P R P^T with P's rows the chosen
    # axes. An odd permutation is a reflection, which reverses the sense of every angle.
    p = m[..., idx, :][..., :, idx]
    even = axes_order in ("XYZ", "YZX", "ZXY")
    # Intrinsic XYZ: R = Rx(a) Ry(b) Rz(c): R02 = sin b, R12 = -sin a cos b,
    # R22 = cos a cos b, R01 = -cos b sin c, R00 = cos b cos c.
    cb = np.hypot(p[..., 0, 0], p[..., 0, 1])
    b = np.arctan2(p[..., 0, 2], cb)
    a = np.arctan2(-p[..., 1, 2], p[..., 2, 2])
    c = np.arctan2(-p[..., 0, 1], p[..., 0, 0])
    lock = cb < _LOCK
    if np.any(lock):
        # R = Rx(a) Ry(+-90): R11 = cos a, R21 = sin a.
        a = np.where(lock, np.arctan2(p[..., 2, 1], p[..., 1, 1]), a)
        c = np.where(lock, 0.0, c)
    angles = np.stack([a, b, c], axis=-1)
    if not even:
        angles = -angles
    if extrinsic:
        angles = angles[..., ::-1]
    return angles


def to_euler(q: FloatArray, order: str, degrees: bool = True) -> FloatArray:
    """Euler angles of unit quaternions (see the module's docstring for the convention)."""
    angles = matrix_to_euler(to_matrix(np.asarray(q, dtype=np.float64)), order)
    return np.degrees(angles) if degrees else angles


_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (1, 1), (2, 1))


class EulerPlan:
    """Euler angles of many quaternions in one order, precomputed: the seven matrix
    entries the decomposition needs are one ``(7, 16) @ (16, n)`` product of ``q q``, the
    axis permutation, angle signs, order and degrees one ``(3, 3)`` matrix.

    :meth:`degrees` takes quaternions as rows, ``(4, n)`` (``w, x, y, z``), and returns
    ``(3, n)``; same convention and gimbal-lock rule as :func:`matrix_to_euler`.
    """

    def __init__(self, order: str) -> None:
        if not check_euler_order(order):
            raise ValueError(
                f"euler order {order!r}: one of {', '.join(EULER_ORDERS)} or lowercase"
            )
        self.order = order
        extrinsic = order.islower()
        axes_order = order.upper()[::-1] if extrinsic else order
        idx = [_AXIS[c] for c in axes_order]
        # rows: p00, -p01, p02, -p12, p22, p11, p21 of the re-indexed matrix
        signs = np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, 1.0])[:, None]
        self._entries = signs * np.stack(
            [MATRIX[:, :, idx[a], idx[b]].reshape(16) for a, b in _ENTRIES]
        )
        sign = 1.0 if axes_order in ("XYZ", "YZX", "ZXY") else -1.0
        out = np.eye(3)[::-1] if extrinsic else np.eye(3)
        self._finish = np.ascontiguousarray(out * sign * (180.0 / np.pi))

    def degrees(self, qt: FloatArray) -> FloatArray:
        q = np.asarray(qt, dtype=np.float64)
        qq = (q[:, None, :] * q[None, :, :]).reshape(16, -1)
        p00, m01, p02, m12, p22, p11, p21 = self._entries @ qq
        angles = np.empty((3, q.shape[-1]))
        cb = np.hypot(p00, m01)
        np.arctan2(m12, p22, out=angles[0])
        np.arctan2(p02, cb, out=angles[1])
        np.arctan2(m01, p00, out=angles[2])
        if q.shape[-1] and cb.min() < _LOCK:
            lock = cb < _LOCK
            angles[0] = np.where(lock, np.arctan2(p21, p11), angles[0])
            angles[2] = np.where(lock, 0.0, angles[2])
        out: FloatArray = self._finish @ angles
        return out


_TO_LOCAL_T = np.ascontiguousarray(product_tensor(conj_left=True, dtype=np.float32).T)
_PRODUCT_T = np.ascontiguousarray(product_tensor(dtype=np.float32).T)


class Topology:
    """A skeleton's parent table, precomputed for local and global rotations of every bone
    at once. Quaternions come as rows, ``(4, bones)`` float32 (``w, x, y, z``): numpy's
    inner loops then run over the bones.
    """

    def __init__(self, parents: NDArray[np.intp] | list[int] | tuple[int, ...]) -> None:
        parents = np.asarray(parents, dtype=np.intp)
        n = self.n = len(parents)
        roots = np.flatnonzero(parents < 0)
        self.roots: int | NDArray[np.intp] = int(roots[0]) if len(roots) == 1 else roots
        self.parent_self = np.where(parents < 0, np.arange(n), parents)
        self.jumps = _pointer_jumps(parents)

    def to_local(self, qt: FloatArray) -> FloatArray:
        """``conj(q(parent)) * q(k)``; roots keep their global rotation."""
        p = qt[:, self.parent_self]
        out: FloatArray = _TO_LOCAL_T @ (p[:, None, :] * qt[None, :, :]).reshape(16, -1)
        out[:, self.roots] = qt[:, self.roots]
        return out

    def to_global(self, qt: FloatArray) -> FloatArray:
        """Parent-relative rotations composed from the roots down, by pointer jumping:
        after step j every bone holds the product over its 2^j nearest ancestors, so a
        chain of depth D costs ceil(log2(D)) vectorised products (column ``n`` of the work
        array is the identity that roots point to)."""
        n = self.n
        g = np.empty((4, n + 1), dtype=np.float32)
        g[:, :n] = qt
        g[:, n] = IDENTITY
        for anc in self.jumps:
            a = g[:, anc]
            g[:, :n] = _PRODUCT_T @ (a[:, None, :] * g[None, :, :n]).reshape(16, -1)
        return g[:, :n]


def _pointer_jumps(parents: NDArray[np.intp]) -> list[NDArray[np.intp]]:
    """Ancestor index arrays for pointer-jumping composition (-1 -> the identity column)."""
    n = len(parents)
    anc = np.where(parents < 0, n, parents)
    steps: list[NDArray[np.intp]] = []
    while np.any(anc < n):
        if len(steps) > n.bit_length():
            raise ValueError("bone parents contain a cycle")
        steps.append(anc.copy())
        anc = np.append(anc, n)[anc]
    return steps
