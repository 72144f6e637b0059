"""The simulated performer is physically consistent (calc-stream.md section 9): velocity
is the derivative of position, the accelerometer reads the second derivative minus
gravity in its own frame, the gyro is the rate of the sensor's orientation.

Frames are compared as a subscriber sees them (float32), sampled densely; each check
states its tolerance and why it is far above the error of the finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relay.coords import Export
from relay.motion import Performer

G = 9.80665


def frames(p: Performer, t0: float, dt: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Float32 payloads and contacts at ``t0 + i dt`` (what frame_at returns)."""
    s = p.sample(t0 + dt * np.arange(count))
    return s.data.astype(np.float32).astype(np.float64), s.contacts


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors by wxyz quaternions with scipy (an independent implementation)."""
    shape = v.shape
    r = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])
    return r.apply(v.reshape(-1, 3)).reshape(shape)


WINDOWS = [
    pytest.param("walk", 0.0, id="walk-start"),
    pytest.param("walk", 5.3, id="walk-mid"),
    pytest.param("idle", 3.0, id="idle"),
    pytest.param("idle", -0.4, id="idle-loop-seam"),
]


def _at(motion: str, t0: float) -> tuple[Performer, float]:
    p = Performer(bones=59, motion=motion, seed=3)  # type: ignore[arg-type]
    return p, (t0 % p.period if t0 >= 0 else p.period + t0)


def test_frame_at_is_the_float32_sample() -> None:
    p = Performer(bones=59, motion="walk", seed=1)
    f = p.frame_at(0.37, frame_index=5)
    assert f.frame_index == 5 and f.name == "Avatar00" and f.data.dtype == np.float32
    np.testing.assert_array_equal(f.data, p.sample([0.37]).data[0].astype(np.float32))
    assert p.frame_at(0.1).frame_index == 0 and p.frame_at(0.2).frame_index == 1


@pytest.mark.parametrize(("motion", "t0"), WINDOWS)
def test_velocity_is_the_derivative_of_position(motion: str, t0: float) -> None:
    # central differences at dt = 1 ms: truncation dt^2/6 |p'''| < 2e-4 m/s for jerks up
    # to 1000 m/s^3 (a swinging foot), float32 positions add < 1e-4 m/s; bound 2e-3 m/s
    p, t0 = _at(motion, t0)
    dt = 1e-3
    d, _ = frames(p, t0, dt, 2001)
    fd = (d[2:, :, 0:3] - d[:-2, :, 0:3]) / (2 * dt)
    err = np.abs(fd - d[1:-1, :, 3:6]).max()
    assert err < 2e-3
    assert np.abs(d[:, :, 3:6]).max() > 0.5  # something moves fast


@pytest.mark.parametrize(("motion", "t0"), WINDOWS)
def test_accelerometer_is_acceleration_minus_gravity(motion: str, t0: float) -> None:
    # the world reading is the sensor reading turned by the sensor-global orientation;
    # plus gravity (0, 0, +1 g, Z down) it is the acceleration. Central differences of
    # velocity at dt = 0.25 ms: jumps of jerk (foot touch-down) cost dt |dj| / 4 < 0.1
    # m/s^2, float32 velocities < 0.01 m/s^2; bound 0.02 g
    p, t0 = _at(motion, t0)
    dt = 2.5e-4
    d, _ = frames(p, t0, dt, 4001)
    world = rotate(d[:, :, 6:10], d[:, :, 10:13])
    accel = (world + np.array([0.0, 0.0, 1.0])) * G
    fd = (d[2:, :, 3:6] - d[:-2, :, 3:6]) / (2 * dt)
    err = np.abs(fd - accel[1:-1]).max() / G
    assert err < 0.02
    assert np.abs(accel).max() > 1.0


@pytest.mark.parametrize(("motion", "t0"), WINDOWS)
def test_gyro_is_the_rate_of_the_sensor_orientation(motion: str, t0: float) -> None:
    # body-frame rate 2 conj(q) dq/dt from central differences at dt = 1 ms (signs aligned):
    # truncation < 1e-3 rad/s, float32 quaternions < 1e-4 rad/s; bound 0.01 rad/s
    p, t0 = _at(motion, t0)
    dt = 1e-3
    d, _ = frames(p, t0, dt, 2001)
    q = d[:, :, 6:10]
    q_mid, q_prev, q_next = q[1:-1], q[:-2], q[2:]
    # the stream's quaternions have w >= 0: align both neighbours with the middle one
    q_prev = np.where(np.sum(q_prev * q_mid, -1, keepdims=True) < 0, -q_prev, q_prev)
    q_next = np.where(np.sum(q_next * q_mid, -1, keepdims=True) < 0, -q_next, q_next)
    dq = (q_next - q_prev) / (2 * dt)
    w, v = q[1:-1, :, :1], -q[1:-1, :, 1:]
    dw, dv = dq[..., :1], dq[..., 1:]
    # vector part of conj(q) * dq
    vec = w * dv + dw * v + np.cross(v, dv)
    err = np.abs(2 * vec - d[1:-1, :, 13:16]).max()
    assert err < 0.01
    assert np.abs(d[:, :, 13:16]).max() > 1.0


@pytest.mark.parametrize(
    "orientation", ["sensor-global", "bone-global", "bone-local", "bvh-global", "bvh-local"]
)
@pytest.mark.parametrize("motion", ["walk", "idle"])
def test_quaternions_are_unit(orientation: str, motion: str) -> None:
    p = Performer(bones=59, motion=motion, export=Export(orientation=orientation))  # type: ignore[arg-type]
    d, _ = frames(p, 0.2, 0.05, 200)
    norms = np.linalg.norm(d[:, :, 6:10], axis=-1)
    assert np.abs(norms - 1).max() < 1e-6
    assert (d[:, :, 6] >= 0).all()


def test_resting_sensors_read_one_g_upwards() -> None:
    p = Performer(bones=59, motion="idle", heading_deg=30.0)
    d, contacts = frames(p, 1.0, 0.5, 20)
    still = [
        p.rig.index(n)
        for n in (
            "Hips",
            *(f"{s}{b}" for s in ("Left", "Right") for b in ("UpLeg", "Leg", "Foot")),
        )
    ]
    f = d[:, still, 10:13]
    assert np.abs(np.linalg.norm(f, axis=-1) - 1).max() < 1e-6
    up_world = rotate(d[:, still, 6:10], f)
    np.testing.assert_allclose(up_world, np.broadcast_to([0, 0, -1.0], up_world.shape), atol=1e-6)
    # the reading in the sensor frame is not the world's: the sensors are mounted askew
    assert np.abs(f - np.array([0, 0, -1.0])).max() > 0.1
    assert np.abs(d[:, still, 3:6]).max() < 1e-6 and np.abs(d[:, still, 13:16]).max() < 1e-6
    assert (contacts == 1).all()
    # hips stand 0.93 m above the ground (Z down) and the feet are on it
    assert d[0, 0, 2] == pytest.approx(-0.9302, abs=1e-3)


def test_global_vectors_and_gravity_down_exports() -> None:
    base = Performer(bones=21, motion="walk", seed=2)
    glob = Performer(
        bones=21, motion="walk", seed=2, export=Export(acceleration="global", gyro="global")
    )
    down = Performer(bones=21, motion="walk", seed=2, export=Export(gravity="down"))
    t = np.linspace(0.0, 2.0, 50)
    b, g, dn = base.sample(t).data, glob.sample(t).data, down.sample(t).data
    np.testing.assert_allclose(rotate(b[..., 6:10], b[..., 10:13]), g[..., 10:13], atol=1e-9)
    np.testing.assert_allclose(rotate(b[..., 6:10], b[..., 13:16]), g[..., 13:16], atol=1e-9)
    # gravity "down": the reading is a + g, i.e. the "up" reading plus 2 g downwards
    np.testing.assert_allclose(
        rotate(dn[..., 6:10], dn[..., 10:13]) - rotate(b[..., 6:10], b[..., 10:13]),
        np.broadcast_to([0, 0, 2.0], b[..., 10:13].shape),
        atol=1e-9,
    )
