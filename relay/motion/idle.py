"""An idle stance whose left arm and fingers replay the packaged Axis Neuron recording.

The recording (2156 frames at 0.008 s) holds the performer still except for the left arm
and fingers. Its pose gives the stance (legs straight, right arm lowered, relaxed right
hand; the root's 8.5-degree yaw is dropped so the performer faces its heading). The
moving joints (LeftArm, LeftForeArm, LeftHand and the left fingers) are turned into a
loop without a jump and resampled smoothly:

1. each frame's joint rotations become quaternions, made sign-continuous in time;
2. the last ``CROSSFADE`` seconds are blended (smoothstep weights, normalised lerp) into
   the first ones, so the loop's last frame is followed by the original frame after it;
3. the loop (``loop_frames`` samples) is low-passed with a Gaussian of ``SMOOTH`` s
   (applied to its Fourier coefficients, cut at ``CUTOFF`` Hz) and kept as a
   trigonometric polynomial: exactly periodic and smooth at any time, any output rate.

The torso breathes (a slow spine and neck pitch whose period divides the loop); hips,
legs and feet are static, so their sensors read exactly 1 g upwards.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from relay.motion.bvh import load_recording
from relay.motion.rig import Rig
from relay.motion.rotations import Array, euler_yxz, matrix_to_quat, quat_to_matrix, rot_x

CROSSFADE = 0.8
"""Seconds of the recording's end blended into its start."""
SMOOTH = 0.02
"""Gaussian low-pass of the recording (s, standard deviation in time)."""
CUTOFF = 15.0
"""Highest frequency kept (Hz)."""
BREATHS = 4
"""Breaths per loop."""
BREATH_PITCH = math.radians(0.8)


@lru_cache(maxsize=1)
def _loop() -> tuple[float, int, tuple[str, ...], Array, Array]:
    """(frame time, loop frames, moving joints, Fourier coefficients, static pose)."""
    bvh = load_recording()
    names = bvh.names()
    euler = np.radians(bvh.rotations_deg())  # (F, J, 3)
    moving = tuple(
        n
        for n in names
        if n in ("LeftArm", "LeftForeArm", "LeftHand")
        or (n.startswith(("LeftHand", "LeftInHand")) and n != "LeftHand")
    )
    cols = [names.index(n) for n in moving]
    q = matrix_to_quat(euler_yxz(euler[:, cols, :]))  # (F, m, 4)
    # sign continuity in time
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    q[1:] *= flips[..., None]
    frames = q.shape[0]
    fade = round(CROSSFADE / bvh.frame_time)
    n_loop = frames - fade
    loop = q[:n_loop].copy()
    # The loop's first `fade` frames blend from the recording's tail into its head.
    s = (np.arange(fade) + 0.5) / fade
    weight = (s * s * (3 - 2 * s))[:, None, None]
    tail = q[n_loop:]
    head = q[:fade]
    sign = np.where(np.sum(tail * head, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    blend = (1 - weight) * tail * sign + weight * head
    loop[:fade] = blend / np.linalg.norm(blend, axis=-1, keepdims=True)
    # The loop's end joins its start: make signs agree across the seam too.
    seam = np.sum(loop[-1] * loop[0], axis=-1)
    if np.any(seam < 0):
        raise ValueError("idle loop: quaternion sign flips across the seam")
    coeffs = np.fft.rfft(loop.reshape(n_loop, -1), axis=0) / n_loop
    period = n_loop * bvh.frame_time
    freqs = np.arange(coeffs.shape[0]) / period
    keep = freqs <= CUTOFF
    gain = np.exp(-2 * (math.pi * SMOOTH * freqs[keep]) ** 2)
    coeffs = coeffs[keep] * gain[:, None]
    static = euler[0].copy()
    static[0] = 0.0  # face the heading
    return bvh.frame_time, n_loop, moving, coeffs, static


class Idle:
    """The idle performer's pose as a function of time."""

    def __init__(self, rig: Rig, *, period: float | None = None) -> None:
        self.rig = rig
        frame_time, n_loop, moving, coeffs, static = _loop()
        self.recording_period = n_loop * frame_time
        self.period = self.recording_period if period is None else period
        self.speed = self.recording_period / self.period
        """Playback speed: 1 unless the period was snapped to an output rate."""
        names = load_recording().names()
        order = [names.index(n) for n in rig.names]
        self._static = euler_yxz(static[order])  # (n, 3, 3)
        self._root = load_recording().root_position_cm()[0] / 100.0
        self._moving = np.array([rig.index(n) for n in moving if n in rig.names], dtype=np.intp)
        cols = np.array(
            [[4 * j + c for c in range(4)] for j, n in enumerate(moving) if n in rig.names]
        ).reshape(-1)
        c = coeffs[:, cols]
        k = np.arange(c.shape[0])
        self._k = k
        # real form: x(t) = sum_k a_k cos(w k t) + b_k sin(w k t)
        scale = np.where(k == 0, 1.0, 2.0)[:, None]
        # C-contiguous float64 (a strided operand makes matmul skip BLAS: 100x slower)
        self._a = np.ascontiguousarray(c.real * scale, dtype=np.float64)
        self._b = np.ascontiguousarray(-c.imag * scale, dtype=np.float64)
        self._spine = [rig.index(n) for n in ("Spine1", "Spine2", "Spine3", "Neck")]

    def recording_time(self, frame: float) -> float:
        """The performer's time at which a recording frame is shown (before the loop
        wraps), for comparisons with the recording."""
        return frame * load_recording().frame_time / self.speed

    def pose(self, t: Array) -> tuple[Array, Array]:
        """``(T, 3)`` hips positions and ``(T, n, 3, 3)`` joint rotations (BVH axes)."""
        t = np.asarray(t, dtype=np.float64)
        local = np.broadcast_to(self._static, (*t.shape, self.rig.n, 3, 3)).copy()
        tau = (t % self.period) / self.period
        angle = 2 * math.pi * tau.reshape(-1, 1) * self._k
        cos, sin = np.cos(angle), np.sin(angle)
        x = np.empty((angle.shape[0], self._a.shape[1]))
        # Small products: OpenBLAS runs these on one thread (a large one would start its
        # threads, which on a busy machine costs far more than the product itself).
        step = max(1, 200_000 // (self._a.shape[0] * max(1, self._a.shape[1])))
        for i in range(0, angle.shape[0], step):
            x[i : i + step] = cos[i : i + step] @ self._a + sin[i : i + step] @ self._b
        q = x.reshape(*t.shape, -1, 4)
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        local[..., self._moving, :, :] = quat_to_matrix(q)
        breath = BREATH_PITCH * np.sin(2 * math.pi * BREATHS * tau)
        pitch = rot_x(breath)
        for i in self._spine:
            local[..., i, :, :] = local[..., i, :, :] @ pitch
        root = np.broadcast_to(self._root, (*t.shape, 3)).copy()
        return root, local
