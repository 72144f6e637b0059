"""Physics survives every contract (coordinates.md section 5), on analytic rigid-body
motion built here: velocity is the derivative of position; with ``vectors=world`` the
world acceleration minus gravity is the derivative of velocity and the world angular
velocity is the orientation's rate.

The motion, per bone, in Global (north-east-down, so up is -Z), SI units:

- ``p(t) = p0 + A sin(f t + phase)`` per axis, ``v = A f cos(...)``, ``a = -A f^2 sin(...)``;
- ``q(t) = exp(W1 t / 2) * exp(W2 t / 2) * q0``: world angular velocity
  ``w(t) = W1 + R(exp(W1 t / 2)) W2``; the gyro reads it in the sensor frame, ``R(q)^T w``;
- the accelerometer reads the specific force in the sensor frame, in g:
  ``R(q)^T (a - g) / 9.80665`` with ``g = (0, 0, +9.80665)`` (down): +1 g up at rest.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relay import quaternion as quat
from relay.coords import STANDARD_GRAVITY, Converter, Export, parse_contract, target_matrix
from relay.skeleton import get_skeleton

from .helpers import PRESETS

SKELETON = get_skeleton("axis-neuron", 21)
N = len(SKELETON)
G = np.array([0.0, 0.0, STANDARD_GRAVITY])  # gravity acceleration, NED: down
DT = 1e-3


class Motion:
    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.p0 = rng.uniform(-1, 1, (N, 3))
        self.amp = rng.uniform(0.05, 0.5, (N, 3))
        self.freq = rng.uniform(1.0, 6.0, (N, 3))
        self.phase = rng.uniform(0, 2 * np.pi, (N, 3))
        self.w1 = rng.normal(0, 2.0, (N, 3))
        self.w2 = rng.normal(0, 2.0, (N, 3))
        self.q0 = Rotation.random(N, random_state=seed)

    def frame(self, t: float) -> np.ndarray:
        arg = self.freq * t + self.phase
        p = self.p0 + self.amp * np.sin(arg)
        v = self.amp * self.freq * np.cos(arg)
        a = -self.amp * self.freq**2 * np.sin(arg)
        r1 = Rotation.from_rotvec(self.w1 * t)
        r2 = Rotation.from_rotvec(self.w2 * t)
        r = r1 * r2 * self.q0
        w_world = self.w1 + r1.apply(self.w2)
        data = np.empty((N, 16))
        data[:, 0:3] = p
        data[:, 3:6] = v
        data[:, 6:10] = r.as_quat(scalar_first=True)
        data[:, 10:13] = r.inv().apply(a - G) / STANDARD_GRAVITY
        data[:, 13:16] = r.inv().apply(w_world)
        return data.astype(np.float32)


TIMES = (0.0, 0.37, 1.9)


def _rate(q_prev: np.ndarray, q_next: np.ndarray, q: np.ndarray) -> np.ndarray:
    """World angular velocity from a quaternion's central difference: 2 vec(dq conj(q))."""
    dq = (q_next.astype(np.float64) - q_prev.astype(np.float64)) / (2 * DT)
    return 2.0 * quat.multiply(dq, quat.conjugate(q.astype(np.float64)))[:, 1:]


def test_the_motion_is_consistent() -> None:
    """The fixture itself: body rates and positions are what they claim (in Global)."""
    m = Motion(0)
    for t in TIMES:
        before, now, after = m.frame(t - DT), m.frame(t), m.frame(t + DT)
        np.testing.assert_allclose(
            (after[:, 0:3] - before[:, 0:3]) / (2 * DT), now[:, 3:6], atol=2e-3
        )
        w_world = Rotation.from_quat(now[:, 6:10], scalar_first=True).apply(now[:, 13:16])
        np.testing.assert_allclose(
            _rate(before[:, 6:10], after[:, 6:10], now[:, 6:10]), w_world, atol=5e-3
        )
    rest = Motion(1)
    rest.amp[:] = 0.0
    rest.w1[:] = 0.0
    rest.w2[:] = 0.0
    still = rest.frame(0.5)
    up = Rotation.from_quat(still[:, 6:10], scalar_first=True).apply(still[:, 10:13])
    np.testing.assert_allclose(up, np.tile([0.0, 0.0, -1.0], (N, 1)), atol=1e-6)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("heading", ["0", "-64"])
@pytest.mark.parametrize("accel", ["m/s2", "g"])
def test_physics_survives(preset: str, heading: str, accel: str) -> None:
    options = {
        "coords": preset,
        "heading": heading,
        "vectors": "world",
        "gravity": "remove",
        "accel": accel,
    }
    contract = parse_contract(options)
    conv = Converter(contract, Export(), SKELETON)
    keep = Converter(parse_contract({**options, "gravity": "keep"}), Export(), SKELETON)
    scale = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[contract.units]
    # lengths/s2 per unit of the acceleration columns (m/s2 means the contract's lengths)
    per_accel_unit = STANDARD_GRAVITY * scale if accel == "g" else 1.0
    m = Motion(2)
    for t in TIMES:
        before, now, after = (conv.convert(m.frame(t + k * DT)).data for k in (-1, 0, 1))
        # velocity is the derivative of position (both in the contract's lengths)
        dp = (after[:, 0:3] - before[:, 0:3]) / (2 * DT)
        np.testing.assert_allclose(dp, now[:, 3:6], atol=3e-3 * scale)
        # world acceleration with gravity removed is the derivative of velocity
        dv = (after[:, 3:6] - before[:, 3:6]) / (2 * DT)
        np.testing.assert_allclose(now[:, 10:13] * per_accel_unit, dv, atol=3e-2 * scale)
        # the world angular velocity is the rate of the (converted) orientation
        rate = _rate(before[:, 6:10], after[:, 6:10], now[:, 6:10])
        np.testing.assert_allclose(now[:, 13:16], rate, atol=1e-2)
        # with gravity kept, the difference is 1 g along the target's up
        diff = keep.convert(m.frame(t)).data[:, 10:13] - now[:, 10:13]
        c = target_matrix(contract)
        up = (np.eye(3) if c is None else c) @ np.array([0.0, 0.0, -1.0])
        np.testing.assert_allclose(
            diff * per_accel_unit,
            np.tile(up * STANDARD_GRAVITY * scale, (N, 1)),
            atol=1e-3 * scale,
        )


# The up axis of every preset, by hand (coordinates.md section 4).
UP = {
    "ned": (0, 0, -1),
    "enu": (0, 0, 1),
    "ros": (0, 0, 1),
    "bvh": (0, 1, 0),
    "gltf": (0, 1, 0),
    "threejs": (0, 1, 0),
    "unity": (0, 1, 0),
    "unreal": (0, 0, 1),
    "blender": (0, 0, 1),
    "native": (0, 0, -1),
}


@pytest.mark.parametrize("preset", PRESETS)
def test_at_rest_the_accelerometer_points_up(preset: str) -> None:
    m = Motion(3)
    m.amp[:] = 0.0
    m.w1[:] = 0.0
    m.w2[:] = 0.0
    conv = Converter(parse_contract({"coords": preset, "vectors": "world"}), Export(), SKELETON)
    out = conv.convert(m.frame(0.25)).data
    np.testing.assert_allclose(out[:, 10:13], np.tile(UP[preset], (N, 1)), atol=1e-6)
    np.testing.assert_allclose(out[:, 13:16], 0.0, atol=1e-7)
    np.testing.assert_allclose(out[:, 3:6], 0.0, atol=1e-7)


@pytest.mark.parametrize("preset", ["unity", "ros", "bvh"])
def test_sensor_vectors_stay_what_the_sensor_measured(preset: str) -> None:
    m = Motion(4)
    data = m.frame(0.8)
    out = Converter(parse_contract({"coords": preset}), Export(), SKELETON).convert(data).data
    np.testing.assert_array_equal(out[:, 10:16], data[:, 10:16])
    # and the body rate is still the rate of the sensor's orientation seen from its body:
    # 2 vec(conj(q) dq), invariant under the change of world axes for proper targets
    before, after = (
        Converter(parse_contract({"coords": preset}), Export(), SKELETON)
        .convert(m.frame(0.8 + k * DT))
        .data
        for k in (-1, 1)
    )
    dq = (after[:, 6:10].astype(np.float64) - before[:, 6:10]) / (2 * DT)
    body = 2.0 * quat.multiply(quat.conjugate(out[:, 6:10].astype(np.float64)), dq)[:, 1:]
    det = np.linalg.det(target_matrix(parse_contract({"coords": preset})))
    c = target_matrix(parse_contract({"coords": preset}))
    assert c is not None
    # the converted orientation's body is the sensor re-expressed by C: body rate d C w_s
    np.testing.assert_allclose(body, det * out[:, 13:16] @ c.T, atol=1e-2)
