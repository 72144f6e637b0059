"""Every preset maps a known pose to numbers written by hand from coordinates.md
sections 4-5 (Global: X north, Y east, Z down; heading 0: forward north, right east, up
-Z), and Noitom's own BVH mappings hold."""

import math

import numpy as np
import pytest

from relay.coords import NATIVE, Converter, Export, parse_contract
from relay.skeleton import get_skeleton

SKELETON = get_skeleton("axis-neuron", 21)

POSITION = (1.0, 2.0, 3.0)  # north 1, east 2, down 3
VELOCITY = (4.0, 5.0, 6.0)
QUAT = (0.5, 0.1, 0.7, 0.5)  # unit: .25 + .01 + .49 + .25
ACCEL = (0.1, 0.2, 0.3)  # g
GYRO = (1.0, 2.0, 3.0)  # rad/s

# Worked out by hand. Position (x, y, z) = (north, east, down) = (1, 2, 3); the quaternion's
# vector part and the gyro are axial (times det C: -1 in unity and unreal).
EXPECTED = {
    # preset: position, velocity, quaternion (w, x, y, z), world accel, world gyro
    "ned": ((1, 2, 3), (4, 5, 6), (0.5, 0.1, 0.7, 0.5), (0.1, 0.2, 0.3), (1, 2, 3)),
    "enu": ((2, 1, -3), (5, 4, -6), (0.5, 0.7, 0.1, -0.5), (0.2, 0.1, -0.3), (2, 1, -3)),
    "ros": ((1, -2, -3), (4, -5, -6), (0.5, 0.1, -0.7, -0.5), (0.1, -0.2, -0.3), (1, -2, -3)),
    "bvh": (
        (-200, -300, 100),
        (-500, -600, 400),
        (0.5, -0.7, -0.5, 0.1),
        (-0.2, -0.3, 0.1),
        (-2, -3, 1),
    ),
    "gltf": ((-2, -3, 1), (-5, -6, 4), (0.5, -0.7, -0.5, 0.1), (-0.2, -0.3, 0.1), (-2, -3, 1)),
    "threejs": (
        (-2, -3, 1),
        (-5, -6, 4),
        (0.5, -0.7, -0.5, 0.1),
        (-0.2, -0.3, 0.1),
        (-2, -3, 1),
    ),
    "unity": ((2, -3, 1), (5, -6, 4), (0.5, -0.7, 0.5, -0.1), (0.2, -0.3, 0.1), (-2, 3, -1)),
    "unreal": (
        (100, 200, -300),
        (400, 500, -600),
        (0.5, -0.1, -0.7, 0.5),
        (0.1, 0.2, -0.3),
        (-1, -2, 3),
    ),
    "blender": (
        (-2, -1, -3),
        (-5, -4, -6),
        (0.5, -0.7, -0.1, -0.5),
        (-0.2, -0.1, -0.3),
        (-2, -1, -3),
    ),
}


def pose(n: int = 21) -> np.ndarray:
    row = np.array([*POSITION, *VELOCITY, *QUAT, *ACCEL, *GYRO], dtype=np.float32)
    return np.tile(row, (n, 1))


def convert(options: dict[str, str], export: Export | None = None) -> np.ndarray:
    conv = Converter(parse_contract(options), export or Export(), SKELETON)
    out = conv.convert(pose()).data
    assert out.dtype == np.float32 and out.shape == (21, 16)
    # every bone the same, no bone left behind (numpy's SIMD lanes and its scalar tail
    # may round one float32 ulp apart)
    np.testing.assert_allclose(out, np.broadcast_to(out[0], out.shape), rtol=4e-7, atol=1e-7)
    return out[0]


@pytest.mark.parametrize("preset", sorted(EXPECTED))
def test_preset_known_pose(preset: str) -> None:
    p, v, q, _, _ = EXPECTED[preset]
    out = convert({"coords": preset})
    np.testing.assert_allclose(out[0:3], p, atol=1e-5)
    np.testing.assert_allclose(out[3:6], v, atol=1e-5)
    np.testing.assert_allclose(out[6:10], q, atol=1e-7)
    # vectors=sensor: the sensor frame is not the world, C leaves them alone
    np.testing.assert_allclose(out[10:13], ACCEL, atol=1e-7)
    np.testing.assert_allclose(out[13:16], GYRO, atol=1e-7)


@pytest.mark.parametrize("preset", sorted(EXPECTED))
def test_preset_world_vectors_from_a_global_export(preset: str) -> None:
    _, _, _, a, w = EXPECTED[preset]
    export = Export(orientation="bone-global", acceleration="global", gyro="global")
    out = convert({"coords": preset, "vectors": "world"}, export)
    np.testing.assert_allclose(out[10:13], a, atol=1e-7)  # polar: C a, in g whatever units
    np.testing.assert_allclose(out[13:16], w, atol=1e-6)  # axial: det(C) C w


@pytest.mark.parametrize("preset", sorted(EXPECTED))
def test_preset_xyzw(preset: str) -> None:
    _, _, (w, x, y, z), _, _ = EXPECTED[preset]
    out = convert({"coords": preset, "quat": "xyzw"})
    np.testing.assert_allclose(out[6:10], (x, y, z, w), atol=1e-7)


def test_units_and_accel() -> None:
    out = convert({"coords": "ned", "units": "mm", "accel": "m/s2"})
    np.testing.assert_allclose(out[0:3], (1000, 2000, 3000), rtol=1e-6)
    np.testing.assert_allclose(out[3:6], (4000, 5000, 6000), rtol=1e-6)
    # sensor-frame acceleration: 0.1 g = 980.665 mm/s2; gyro stays rad/s
    np.testing.assert_allclose(out[10:13], (980.665, 1961.33, 2941.995), rtol=1e-6)
    np.testing.assert_allclose(out[13:16], GYRO, rtol=1e-7)
    out = convert({"coords": "unreal", "accel": "m/s2"})  # unreal: cm
    np.testing.assert_allclose(out[10:13], (98.0665, 196.133, 294.1995), rtol=1e-6)
    out = convert({"coords": "native", "units": "cm"})
    np.testing.assert_allclose(out[0:3], (100, 200, 300), rtol=1e-6)
    np.testing.assert_allclose(out[6:10], QUAT, rtol=1e-7)


C30, S30 = math.cos(math.radians(30)), math.sin(math.radians(30))


@pytest.mark.parametrize(
    ("options", "position"),
    [
        # heading 90: forward = east, right = south, left = north
        ({"coords": "ned", "heading": "90"}, (2, -1, 3)),
        ({"coords": "ros", "heading": "90"}, (2, 1, -3)),
        ({"coords": "unity", "heading": "90"}, (-1, -3, 2)),
        ({"coords": "ned", "heading": "180"}, (-1, -2, 3)),
        # heading -90 = 270: forward = west, right = north
        ({"coords": "ned", "heading": "-90"}, (-2, 1, 3)),
        # heading 30: forward = (cos 30, sin 30, 0), right = (-sin 30, cos 30, 0)
        ({"coords": "ned", "heading": "30"}, (C30 + 2 * S30, -S30 + 2 * C30, 3)),
        # enu is absolute: the heading does not turn it
        ({"coords": "enu", "heading": "90"}, (2, 1, -3)),
        ({"coords": "enu", "heading": "33"}, (2, 1, -3)),
        ({"axes": "east,south,down", "heading": "90"}, (2, -1, 3)),
        ({"axes": "up,north,west"}, (-3, 1, -2)),
    ],
)
def test_heading(options: dict[str, str], position: tuple[float, ...]) -> None:
    np.testing.assert_allclose(convert(options)[0:3], position, atol=1e-6)


def test_heading_turns_quaternions_too() -> None:
    # a turn of 90 degrees about down (yaw right): in ned at heading 90 its axis is still down
    s = math.sqrt(0.5)
    data = pose()
    data[:, 6:10] = (s, 0, 0, s)
    conv = Converter(parse_contract({"coords": "ros", "heading": "90"}), Export(), SKELETON)
    np.testing.assert_allclose(conv.convert(data).data[0, 6:10], (s, 0, 0, -s), atol=1e-7)
    # a turn about north: at heading 90 north is left, ros +Y
    data[:, 6:10] = (s, s, 0, 0)
    np.testing.assert_allclose(conv.convert(data).data[0, 6:10], (s, 0, s, 0), atol=1e-7)


# Noitom's integrations: BVH -> Unity maps position (x, y, z) -> (-x, y, z) and the
# quaternion (w, x, y, z) -> (w, x, -y, -z); BVH -> ROS maps both (x, y, z) -> (z, x, y).
BVH_EXPORT = Export(orientation="bvh-global", position="bvh")


@pytest.mark.parametrize("heading", ["0", "90", "-37.5"])
def test_noitom_bvh_to_unity(heading: str) -> None:
    out = convert({"coords": "unity", "heading": heading}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:3], (-1, 2, 3), atol=1e-6)
    np.testing.assert_allclose(out[3:6], (-4, 5, 6), atol=1e-6)
    np.testing.assert_allclose(out[6:10], (0.5, 0.1, -0.7, -0.5), atol=1e-6)


@pytest.mark.parametrize("heading", ["0", "90", "-37.5"])
def test_noitom_bvh_to_ros(heading: str) -> None:
    out = convert({"coords": "ros", "heading": heading}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:3], (3, 1, 2), atol=1e-6)
    np.testing.assert_allclose(out[3:6], (6, 4, 5), atol=1e-6)
    np.testing.assert_allclose(out[6:10], (0.5, 0.5, 0.1, 0.7), atol=1e-6)


def test_bvh_to_bvh_only_scales() -> None:
    out = convert({"coords": "bvh"}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:3], (100, 200, 300), atol=1e-4)
    np.testing.assert_allclose(out[6:10], QUAT, atol=1e-7)
    out = convert({"coords": "gltf"}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:10], (*POSITION, *VELOCITY, *QUAT), atol=1e-6)


def test_bvh_export_to_global_frames() -> None:
    # BVH X = left, Y = up, Z = forward; at heading 0, in ned: (z, -x, -y)
    out = convert({"coords": "ned"}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:3], (3, -1, -2), atol=1e-6)
    np.testing.assert_allclose(out[6:10], (0.5, 0.5, -0.1, -0.7), atol=1e-6)
    # at heading 90 the performer faces east: BVH forward (z) is east, left (x) is north
    out = convert({"coords": "enu", "heading": "90"}, BVH_EXPORT)
    np.testing.assert_allclose(out[0:3], (3, 1, 2), atol=1e-6)


def test_bvh_orientation_with_global_positions() -> None:
    # Calc positions stay in Global while the quaternions are BVH's
    out = convert({"coords": "unity"}, Export(orientation="bvh-global"))
    np.testing.assert_allclose(out[0:3], EXPECTED["unity"][0], atol=1e-6)
    np.testing.assert_allclose(out[6:10], (0.5, 0.1, -0.7, -0.5), atol=1e-6)


@pytest.mark.parametrize(
    "export",
    [
        Export(),
        Export(orientation="bone-global"),
        Export(orientation="bone-local"),
        Export(orientation="bvh-global", position="bvh"),
        Export(orientation="bvh-local", acceleration="global", gyro="global"),
    ],
)
def test_native_is_the_input_itself(export: Export) -> None:
    data = pose()
    conv = Converter(NATIVE, export, SKELETON)
    assert conv.is_identity
    out = conv.convert(data)
    assert out.data is data
    assert out.euler is None
    assert conv.invert(data) is data


def test_equivalent_custom_contract_is_identity_too() -> None:
    conv = Converter(parse_contract({"axes": "north,east,down"}), Export(), SKELETON)
    assert conv.is_identity
    data = pose()
    assert conv.convert(data).data is data
    # ned at heading 0 in metres is Global itself
    assert Converter(parse_contract({"coords": "ned"}), Export(), SKELETON).is_identity
    assert not Converter(
        parse_contract({"coords": "ned", "heading": "1"}), Export(), SKELETON
    ).is_identity


def test_non_identity_never_writes_the_input() -> None:
    data = pose()
    before = data.copy()
    for options in (
        {"coords": "unity"},
        {"coords": "unity", "rotations": "local", "quat": "xyzw", "euler": "ZXY"},
        {"coords": "ros", "vectors": "world", "gravity": "remove"},
    ):
        conv = Converter(parse_contract(options), Export(), SKELETON)
        assert not conv.is_identity
        out = conv.convert(data).data
        assert out is not data and not np.shares_memory(out, data)
        np.testing.assert_array_equal(data, before)
