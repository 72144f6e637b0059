"""A walking loop on a circle, in BVH axes (X left, Y up, Z forward at t = 0).

The hips travel anticlockwise (turning left) round a circle of ``strides`` strides, so the
whole motion repeats exactly after ``strides`` gait cycles (:attr:`Walk.period`). Every
other quantity is a periodic function of the gait phase ``u = t / cycle``:

- the feet follow planted footprints on two circles (the left foot inside, at the hips'
  half-width): during stance (the first ``duty`` of the foot's cycle) the foot is flat and
  fixed; during swing it moves to the next footprint along a minimum-jerk profile, lifted
  by ``64 s^3 (1-s)^3`` and pitched toe-down then toe-up, so position, velocity and
  acceleration are continuous at lift-off and touch-down;
- the legs are solved by two-bone inverse kinematics (knee a hinge, bending forward), so
  a planted foot does not slide;
- the pelvis bobs (highest at mid-stance), sways over the stance foot, turns and lists;
  the spine twists against the pelvis, the head stays level, the arms swing opposite the
  legs with the elbows bent, and the fingers curl (the recording's relaxed right hand,
  mirrored for the left) and flex a little with the swing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relay.motion.bvh import load_recording
from relay.motion.rig import Rig
from relay.motion.rotations import Array, euler_yxz, rot_x, rot_y, rot_z, transpose

TAU = 2.0 * math.pi
ANKLE_HEIGHT = 0.0769
"""Height of the ankle (foot bone origin) over the ground with the foot flat (m)."""


def _min_jerk(s: Array) -> Array:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


@dataclass(frozen=True, slots=True)
class WalkParams:
    cycle: float = 1.1
    """Gait cycle (s): two steps."""
    stride: float = 1.05
    """Hips travel per cycle (m)."""
    strides: int = 10
    """Cycles per lap of the circle."""
    duty: float = 0.6
    lift: float = 0.12
    toe_pitch: float = math.radians(20.0)
    bob: float = 0.015
    sway: float = 0.02
    pelvis_turn: float = math.radians(5.0)
    pelvis_list: float = math.radians(3.0)
    shoulder_turn: float = math.radians(6.0)
    lean: float = math.radians(3.0)
    arm_drop: float = math.radians(78.0)
    arm_swing: float = math.radians(16.0)
    elbow: float = math.radians(22.0)
    elbow_swing: float = math.radians(10.0)
    finger_flex: float = 0.25

    @classmethod
    def from_seed(cls, seed: int) -> WalkParams:
        """Slightly different walkers for different seeds (deterministic)."""
        rng = np.random.default_rng([seed, 0x57A1])
        u = rng.uniform(-1.0, 1.0, 6)
        return cls(
            cycle=1.1 * (1 + 0.05 * u[0]),
            stride=1.05 * (1 + 0.04 * u[1]),
            arm_swing=math.radians(16.0 * (1 + 0.25 * u[2])),
            elbow=math.radians(22.0 * (1 + 0.2 * u[3])),
            shoulder_turn=math.radians(6.0 * (1 + 0.3 * u[4])),
            finger_flex=0.25 * (1 + 0.3 * u[5]),
        )


class Walk:
    """The walking performer's pose as a function of time."""

    def __init__(self, rig: Rig, params: WalkParams, *, period: float | None = None) -> None:
        self.rig = rig
        self.p = params
        self.cycle = params.cycle if period is None else period / params.strides
        self.period = self.cycle * params.strides
        self.radius = params.stride * params.strides / TAU
        self.speed = params.stride / self.cycle
        n = rig.n
        self._idx = {name: rig.index(name) for name in rig.names}
        hip_l = rig.offsets[self._idx["LeftUpLeg"]]
        self.half_width = float(hip_l[0])
        self.hip_drop = float(-hip_l[1])
        self.thigh = float(-rig.offsets[self._idx["LeftLeg"]][1])
        self.shin = float(-rig.offsets[self._idx["LeftFoot"]][1])
        self.hips_height = self._hips_height()
        # The relaxed right hand of the recording, mirrored for the left (Y, Z negated).
        self._fingers: list[tuple[int, Array]] = []
        if n > 21:
            bvh = load_recording()
            euler = np.radians(bvh.rotations_deg()[0])
            names = bvh.names()
            for i in range(21, n):
                name = rig.names[i]
                right = name.replace("Left", "Right")
                e = euler[names.index(right)].copy()
                if name.startswith("Left"):
                    e[0], e[2] = -e[0], -e[2]
                self._fingers.append((i, e))

    def _hips_height(self) -> float:
        """The highest mean hips height that keeps each stance leg below 98% of its
        length (a straight knee would make the IK singular)."""
        p = self.p
        reach = 0.98 * (self.thigh + self.shin)
        u = np.linspace(0.0, 1.0, 2001)
        best = np.inf
        for u0 in (0.0, 0.5):
            s = (u - u0) % 1.0
            stance = s < p.duty
            # the outer foot's footprints are further apart than the hips' strides
            outer = 1.0 + self.half_width / (p.stride * p.strides / TAU)
            x = p.stride * outer * (p.duty / 2 - s[stance])
            x = np.abs(x) + self.half_width * math.sin(p.pelvis_turn)
            allowed = ANKLE_HEIGHT + self.hip_drop + np.sqrt(reach**2 - x**2 - p.sway**2)
            bob = p.bob * np.cos(2 * TAU * (u[stance] - p.duty / 2))
            best = min(best, float(np.min(allowed - bob)))
        return best

    def phase(self, t: Array) -> Array:
        return t / self.cycle

    def pose(self, t: Array) -> tuple[Array, Array]:
        """``(T, 3)`` hips positions and ``(T, n, 3, 3)`` joint rotations (BVH axes)."""
        p, rig, ix = self.p, self.rig, self._idx
        t = np.asarray(t, dtype=np.float64)
        cyc = self.phase(t)
        u = cyc % 1.0
        w = TAU * u
        local = np.broadcast_to(np.eye(3), (*t.shape, rig.n, 3, 3)).copy()
        # Hips: on the circle, bobbing, swaying towards the stance foot.
        theta = (self.speed * t / self.radius) % TAU
        sway = p.sway * np.cos(w - TAU * p.duty / 2)
        r = self.radius - sway
        height = self.hips_height + p.bob * np.cos(2 * w - TAU * p.duty)
        root = np.stack([self.radius - r * np.cos(theta), height, r * np.sin(theta)], axis=-1)
        turn = -p.pelvis_turn * np.cos(w)
        roll = p.pelvis_list * np.cos(w - TAU * p.duty / 2)
        hips = rot_y(theta + turn) @ rot_x(np.full_like(t, p.lean * 0.3)) @ rot_z(roll)
        local[..., 0, :, :] = hips
        # Spine: twist against the pelvis, undo the list, lean a little.
        twist = (p.pelvis_turn + p.shoulder_turn) * np.cos(w) / 4
        for name in ("Spine", "Spine1", "Spine2", "Spine3"):
            local[..., ix[name], :, :] = (
                rot_y(twist) @ rot_x(np.full_like(t, p.lean * 0.15)) @ rot_z(-roll / 4)
            )
        local[..., ix["Neck"], :, :] = rot_y(-p.shoulder_turn * np.cos(w) / 2)
        local[..., ix["Head"], :, :] = rot_y(-p.shoulder_turn * np.cos(w) / 2) @ rot_x(
            np.full_like(t, -p.lean * 0.9)
        )
        # Arms: hang, swing opposite the legs, elbows bent more when forward.
        arms: tuple[tuple[str, float, float], ...] = (("Left", -1.0, 0.5), ("Right", 1.0, 0.0))
        for side, sign, offset in arms:
            c = np.cos(w - TAU * offset)
            swing = -p.arm_swing * c - math.radians(4.0)
            local[..., ix[f"{side}Arm"], :, :] = rot_x(swing) @ rot_z(
                np.full_like(t, sign * p.arm_drop)
            )
            flex = p.elbow + p.elbow_swing * (c + 1) / 2
            local[..., ix[f"{side}ForeArm"], :, :] = rot_y(sign * flex)
            local[..., ix[f"{side}Hand"], :, :] = rot_z(np.full_like(t, sign * math.radians(10.0)))
        if self._fingers:
            idx = np.array([i for i, _ in self._fingers], dtype=np.intp)
            euler = np.stack([e for _, e in self._fingers])  # (f, 3)
            lag = np.array([0.5 if rig.names[i].startswith("Left") else 0.0 for i in idx])
            scale = 1.0 + p.finger_flex * np.cos(w[..., None] - TAU * lag)  # (T, f)
            local[..., idx, :, :] = euler_yxz(scale[..., None] * euler)
        # Legs: feet on their footprints, knees by inverse kinematics.
        legs: tuple[tuple[str, float, float], ...] = (
            ("Left", 0.0, self.radius - self.half_width),
            ("Right", 0.5, self.radius + self.half_width),
        )
        for side, u0, r_foot in legs:
            ankle, foot = self._foot(cyc, u0, r_foot)
            self._leg(local, root, hips, ankle=ankle, foot=foot, side=side)
        return root, local

    def _foot(self, cyc: Array, u0: float, r_foot: float) -> tuple[Array, Array]:
        """The ankle's position and the foot's global rotation for a foot whose cycle
        starts (touch-down) at phase ``u0``."""
        p = self.p
        k = np.floor(cyc - u0)
        s = cyc - u0 - k
        swing = np.clip((s - p.duty) / (1.0 - p.duty), 0.0, 1.0)
        step = p.stride / self.radius
        angle = (k + u0 + p.duty / 2 + _min_jerk(swing)) * step
        bump = swing * (1.0 - swing)
        lift = p.lift * 64.0 * bump**3
        pitch = p.toe_pitch * np.sin(TAU * swing) * 16.0 * bump**2
        ankle = np.stack(
            [
                self.radius - r_foot * np.cos(angle),
                ANKLE_HEIGHT + lift,
                r_foot * np.sin(angle),
            ],
            axis=-1,
        )
        return ankle, rot_y(angle) @ rot_x(pitch)

    def _leg(
        self, local: Array, root: Array, hips: Array, *, ankle: Array, foot: Array, side: str
    ) -> None:
        ix = self._idx
        up_leg, leg, foot_i = ix[f"{side}UpLeg"], ix[f"{side}Leg"], ix[f"{side}Foot"]
        hip = root + (hips @ self.rig.offsets[up_leg])
        d = ankle - hip
        dist = np.linalg.norm(d, axis=-1, keepdims=True)
        dn = d / dist
        fwd = foot[..., :, 2].copy()
        fwd[..., 1] = 0.0
        e = fwd - np.sum(fwd * dn, axis=-1, keepdims=True) * dn
        e = e / np.linalg.norm(e, axis=-1, keepdims=True)
        a, b = self.thigh, self.shin
        cos_hip = np.clip((a * a + dist * dist - b * b) / (2 * a * dist), -1.0, 1.0)
        knee = hip + a * (cos_hip * dn + np.sqrt(1.0 - cos_hip * cos_hip) * e)
        thigh_r = _hanging(knee - hip, fwd)
        shin_r = _hanging(ankle - knee, fwd)
        local[..., up_leg, :, :] = transpose(hips) @ thigh_r
        local[..., leg, :, :] = transpose(thigh_r) @ shin_r
        local[..., foot_i, :, :] = transpose(shin_r) @ foot


def _hanging(direction: Array, forward: Array) -> Array:
    """The rotation of a bone that hangs along -Y at rest so that it points along
    ``direction`` with its Z axis towards ``forward``: columns X = Y x Z, Y = -direction."""
    y = -direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    z = forward - np.sum(forward * y, axis=-1, keepdims=True) * y
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)
