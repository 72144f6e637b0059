"""The simulated performer: every Calc quantity of a walking or idle body, consistent
with its motion (calc-stream.md section 3, coordinates.md sections 1-2).

For each output time the pose is evaluated at five nearby times (``t + h*(-2..2)``,
``h`` = :data:`STENCIL`) in one vectorised pass, and fourth-order central differences in
float64 give velocity, acceleration and angular velocity (truncation error ``~ h^4``: far
below float32 precision for these motions).

- position, velocity: Global (X north, Y east, Z down), m and m/s, of each bone's origin;
  the ground is the plane Z = 0, so standing hips are at Z = -0.93;
- orientation: as the export says (see :mod:`relay.motion.rig` for the bone frames and
  sensor mounts), quaternion ``(w, x, y, z)`` with ``w >= 0``;
- acceleration: what the bone's accelerometer reads, the specific force ``f = a - g``
  in g (gravity ``g = (0, 0, +1) g`` in Global, so at rest ``f`` is 1 g upwards), in the
  sensor frame (or Global with ``acceleration="global"``; with ``gravity="down"`` the
  reading is ``a + g`` instead);
- angular velocity: of the sensor, in the sensor frame (or Global), rad/s;
- contacts: a foot touches when its ankle is within :data:`CONTACT_HEIGHT` of its flat
  height and moves slower than :data:`CONTACT_SPEED`.

Optional noise (``noise`` > 0) adds seeded Gaussian noise of ``noise`` times
:data:`ACCEL_NOISE` and :data:`GYRO_NOISE` to the accelerometer and gyro readings.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from relay.coords import Export
from relay.model import ContactPlacement, Frame, Tokens
from relay.motion.idle import Idle
from relay.motion.rig import Rig, bvh_to_global, get_rig
from relay.motion.rotations import Array, matrix_to_quat, transpose, vee
from relay.motion.walk import ANKLE_HEIGHT, Walk, WalkParams

Motion = Literal["walk", "idle"]
MOTIONS: tuple[Motion, ...] = ("walk", "idle")

STANDARD_GRAVITY = 9.80665
STENCIL = 1e-3
"""Time step of the differentiation stencil (s)."""
CONTACT_HEIGHT = 0.02
CONTACT_SPEED = 0.25
ACCEL_NOISE = 0.01
"""Accelerometer noise (g, standard deviation) at ``noise=1``."""
GYRO_NOISE = 0.02
"""Gyro noise (rad/s) at ``noise=1``."""
BLOCK = 32
"""Frames computed together by :meth:`Performer.frame`."""

_W1 = np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0
_W2 = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0
_OFFSETS = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * STENCIL


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """Computed frames: ``data`` ``(T, n, 16)`` and ``contacts`` ``(T, 2)``, float64."""

    data: NDArray[np.float64]
    contacts: NDArray[np.float64]


class Performer:
    """One simulated avatar.

    ``phase`` shifts the motion by that fraction of its loop (avatars spread round the
    walking circle); ``offset`` moves the whole performer (Global, m). With ``rate`` the
    loop period is snapped to a whole number of frames at that rate (by under half a
    frame), so :meth:`frame` can reuse computed frames lap after lap.
    """

    def __init__(
        self,
        bones: int = 59,
        motion: Motion = "walk",
        *,
        seed: int = 0,
        heading_deg: float = 0.0,
        phase: float = 0.0,
        export: Export | None = None,
        avatar: int = 0,
        name: str | None = None,
        rate: float | None = None,
        noise: float = 0.0,
        offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
        tokens: Tokens = Tokens.CALC,
        contacts: ContactPlacement = "after-body",
        cache_frames: int = 8192,
    ) -> None:
        if bones not in (21, 59):
            raise ValueError(f"bones={bones!r}: allowed values are 21, 59")
        if motion not in MOTIONS:
            raise ValueError(f"motion={motion!r}: allowed values are {', '.join(MOTIONS)}")
        if rate is not None and not rate > 0:
            raise ValueError(f"rate={rate!r}: must be > 0")
        if not noise >= 0:
            raise ValueError(f"noise={noise!r}: must be >= 0")
        self.rig: Rig = get_rig(bones)
        self.bones = bones
        self.motion_name = motion
        self.seed = seed
        self.heading_deg = heading_deg
        self.export = export or Export()
        self.avatar = avatar
        self.name = name if name is not None else f"Avatar{avatar:02d}"
        self.rate = rate
        self.noise = noise
        self.tokens = tokens
        self.contact_placement: ContactPlacement = contacts
        self._offset = np.array(offset, dtype=np.float64)
        self.motion: Walk | Idle
        if motion == "walk":
            params = WalkParams.from_seed(seed)
            natural = params.cycle * params.strides
            self.motion = Walk(self.rig, params, period=self._snap(natural))
        else:
            natural = Idle(self.rig).period
            self.motion = Idle(self.rig, period=self._snap(natural))
        self.period = self.motion.period
        """Loop period (s): the frame at ``t + period`` equals the frame at ``t``."""
        self.loop_frames = round(self.period * rate) if rate else None
        # with a rate the phase is a whole number of frames, so frame(k) = frame_at(k/rate)
        self._frame_shift = round((phase % 1.0) * self.loop_frames) if self.loop_frames else 0
        self._shift = (
            self._frame_shift / rate if rate and self.loop_frames else (phase % 1.0) * self.period
        )
        self._m = bvh_to_global(heading_deg)
        self._mount = self.rig.sensor_mounts
        self._feet = (self.rig.index("LeftFoot"), self.rig.index("RightFoot"))
        self._cache: OrderedDict[int, tuple[NDArray[np.float32], NDArray[np.float32]]] = (
            OrderedDict()
        )
        self._cache_blocks = max(2, cache_frames // BLOCK)
        self._noise_block: tuple[int, NDArray[np.float64]] | None = None
        self._count = 0

    def _snap(self, period: float) -> float:
        if self.rate is None:
            return period
        return max(1, round(period * self.rate)) / self.rate

    # -- computing -------------------------------------------------------------------

    def with_avatar(
        self,
        avatar: int,
        *,
        name: str | None = None,
        phase: float = 0.0,
        offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Performer:
        """Another avatar doing the same motion ``phase`` of a loop later (or earlier)
        and ``offset`` away, sharing this performer's computed frames: N avatars cost the
        computation of one. Its noise is its own."""
        clone = copy.copy(self)
        clone.avatar = avatar
        clone.name = name if name is not None else f"Avatar{avatar:02d}"
        clone._offset = self._offset + np.array(offset, dtype=np.float64)
        total = (self._shift / self.period + phase) % 1.0
        clone._frame_shift = round(total * self.loop_frames) if self.loop_frames else 0
        clone._shift = (
            clone._frame_shift / self.rate
            if self.rate and self.loop_frames
            else total * self.period
        )
        clone._noise_block = None
        clone._count = 0
        return clone

    def sample(self, times: NDArray[np.float64] | list[float]) -> Sample:
        """Every Calc quantity at ``times`` (s), without noise, in float64."""
        return self._sample(times, self._shift, self._offset)

    def _sample(
        self, times: NDArray[np.float64] | list[float], shift: float, offset: Array
    ) -> Sample:
        t = np.asarray(times, dtype=np.float64).reshape(-1) + shift
        tt = (t[:, None] + _OFFSETS).reshape(-1)
        root, local = self.motion.pose(tt)
        pos, rot = self.rig.forward(root, local)
        n, count = self.rig.n, t.shape[0]
        pos = pos.reshape(count, 5, n, 3)
        rot = rot.reshape(count, 5, n, 3, 3)
        m = self._m
        p = pos[:, 2] @ m.T + offset
        v = np.einsum("s,tsnj->tnj", _W1, pos) / STENCIL @ m.T
        a = np.einsum("s,tsnj->tnj", _W2, pos) / STENCIL**2 @ m.T
        r = rot[:, 2]
        dr = np.einsum("s,tsnij->tnij", _W1, rot) / STENCIL
        omega = vee(dr @ transpose(r)) @ m.T  # world angular velocity, Global
        bone = m @ r @ self.rig.bone_frames
        sensor = bone @ self._mount
        sensor_t = transpose(sensor)
        gravity = np.array([0.0, 0.0, 1.0])
        f = a / STANDARD_GRAVITY + (gravity if self.export.gravity == "down" else -gravity)
        if self.export.acceleration == "sensor":
            f = (sensor_t @ f[..., None])[..., 0]
        if self.export.gyro == "sensor":
            omega = (sensor_t @ omega[..., None])[..., 0]
        orientation = self.export.orientation
        if orientation == "sensor-global":
            q_rot = sensor
        elif orientation == "bone-global":
            q_rot = bone
        elif orientation == "bone-local":
            q_rot = bone.copy()
            q_rot[:, 1:] = transpose(bone[:, self.rig.parents[1:]]) @ bone[:, 1:]
        elif orientation == "bvh-global":
            q_rot = r
        else:
            q_rot = local.reshape(count, 5, n, 3, 3)[:, 2]
        data = np.empty((count, n, 16))
        data[..., 0:3] = p
        data[..., 3:6] = v
        data[..., 6:10] = matrix_to_quat(q_rot)
        data[..., 10:13] = f
        data[..., 13:16] = omega
        height = offset[2] - p[:, self._feet, 2] - ANKLE_HEIGHT
        speed = np.linalg.norm(v[:, self._feet, :], axis=-1)
        contacts = ((height < CONTACT_HEIGHT) & (speed < CONTACT_SPEED)).astype(np.float64)
        return Sample(data=data, contacts=contacts)

    # -- frames ----------------------------------------------------------------------

    def _frame(
        self, data: NDArray[np.float32], contacts: tuple[float, float], index: int
    ) -> Frame:
        if self.noise > 0:
            data = data + self._noise(index).astype(np.float32)
        return Frame(
            avatar=self.avatar,
            name=self.name,
            frame_index=index % (1 << 32),
            data=data,
            contacts=contacts,
            tokens=self.tokens,
            contact_placement=self.contact_placement,
        )

    def _noise(self, index: int) -> NDArray[np.float64]:
        block = index // BLOCK
        if self._noise_block is None or self._noise_block[0] != block:
            rng = np.random.default_rng([self.seed, self.avatar, block])
            draws = rng.standard_normal((BLOCK, self.rig.n, 6))
            draws[..., :3] *= ACCEL_NOISE * self.noise
            draws[..., 3:] *= GYRO_NOISE * self.noise
            self._noise_block = (block, draws)
        out = np.zeros((self.rig.n, 16))
        out[:, 10:16] = self._noise_block[1][index % BLOCK]
        return out

    def frame_at(self, t: float, frame_index: int | None = None) -> Frame:
        """The frame at time ``t`` (s); ``frame_index`` defaults to a running count."""
        if frame_index is None:
            frame_index = self._count
            self._count += 1
        s = self.sample([t])
        data = s.data[0].astype(np.float32)
        return self._frame(data, (float(s.contacts[0, 0]), float(s.contacts[0, 1])), frame_index)

    def frame(self, index: int) -> Frame:
        """Frame ``index`` at ``index / rate`` (needs ``rate``), from a cache of whole
        loops: each frame of the loop is computed once, in blocks of :data:`BLOCK`."""
        if self.rate is None or self.loop_frames is None:
            raise ValueError("Performer.frame needs a rate")
        key = (index + self._frame_shift) % self.loop_frames
        block = key // BLOCK
        data, contacts = self._block(block)
        i = key - block * BLOCK
        frame_data = data[i]
        if self._offset.any():
            frame_data = frame_data.copy()
            frame_data[:, 0:3] += self._offset.astype(np.float32)
        return self._frame(frame_data, (float(contacts[i, 0]), float(contacts[i, 1])), index)

    def _block(self, block: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Frames ``block * BLOCK ...`` of the loop at phase 0 and no offset (cached)."""
        assert self.rate is not None and self.loop_frames is not None
        cached = self._cache.get(block)
        if cached is None:
            first = block * BLOCK
            count = min(BLOCK, self.loop_frames - first)
            s = self._sample((first + np.arange(count)) / self.rate, 0.0, np.zeros(3))
            data = s.data.astype(np.float32)
            contacts = s.contacts.astype(np.float32)
            data.setflags(write=False)
            cached = (data, contacts)
            self._cache[block] = cached
            while len(self._cache) > self._cache_blocks:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(block)
        return cached

    def precompute(
        self,
        avatars: Sequence[Performer] = (),
        stop: Callable[[], bool] = lambda: False,
    ) -> int:
        """Compute the whole loop now, if it fits the cache; the frames computed.

        Blocks are computed in the order this performer and ``avatars`` (its
        :meth:`with_avatar` clones) will need them from frame 0, so it can run in a worker
        thread while frames are served (a block both need is computed twice at worst).
        ``stop()`` is checked between blocks."""
        if self.rate is None or self.loop_frames is None:
            raise ValueError("Performer.precompute needs a rate")
        n = self.loop_frames
        blocks = -(-n // BLOCK)
        if blocks > self._cache_blocks:
            return 0
        shifts = [self._frame_shift, *(a._frame_shift for a in avatars)]
        done = 0
        for first in range(0, n, BLOCK):
            for shift in shifts:
                block = ((first + shift) % n) // BLOCK
                if block not in self._cache:
                    if stop():
                        return done
                    self._block(block)
                    done += min(BLOCK, n - block * BLOCK)
        return done
