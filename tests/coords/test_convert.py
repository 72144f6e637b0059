"""The orders of operation of coordinates.md section 5, the export refusals, and an
independent implementation (scipy's Rotation) agreeing on rotations, compositions, local
rotations and Euler angles."""

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relay import quaternion as quat
from relay.coords import (
    NATIVE,
    Contract,
    ContractError,
    Converter,
    Export,
    parse_contract,
    target_matrix,
)
from relay.skeleton import get_skeleton

from .helpers import EXPORTS, contract_options, random_frame, same_rotation

SKELETON = get_skeleton("axis-neuron", 59)
STUDIO = get_skeleton("axis-studio", 21)
PARENTS = np.array(SKELETON.parents)


def _converter(options: dict[str, str], export: Export) -> Converter | None:
    try:
        return Converter(parse_contract(options), export, SKELETON)
    except ContractError:
        return None  # refused: test_refusals checks which


@pytest.mark.parametrize("export", EXPORTS, ids=repr)
def test_round_trip(export: Export) -> None:
    data = random_frame(59, 1)
    tried = 0
    for options in contract_options():
        conv = _converter(options, export)
        if conv is None:
            continue
        tried += 1
        out = conv.convert(data).data
        assert out.dtype == np.float32
        back = conv.invert(out)
        assert back.dtype == np.float32
        scale = max(1.0, float(np.abs(out).max()))
        np.testing.assert_allclose(back, data, atol=2e-6 * scale, err_msg=str(options))
    assert tried >= 30


def test_to_and_back_through_two_contracts() -> None:
    # unity out, then the unity numbers declared as a bvh-ish source are not a thing; but a
    # contract's inverse composed with another contract is: data -> ros -> data -> unity.
    data = random_frame(59, 2)
    ros = Converter(parse_contract({"coords": "ros", "rotations": "local"}), Export(), SKELETON)
    unity = Converter(parse_contract({"coords": "unity"}), Export(), SKELETON)
    again = unity.convert(ros.invert(ros.convert(data).data)).data
    np.testing.assert_allclose(again, unity.convert(data).data, atol=1e-5)


@pytest.mark.parametrize(
    "options",
    [{"coords": p, "heading": "25"} for p in ("ned", "enu", "ros", "bvh", "unity", "unreal")]
    + [{"axes": "left,down,back"}],
    ids=str,
)
@pytest.mark.parametrize("bvh", [False, True])
def test_local_then_convert_equals_convert_then_local(options: dict[str, str], bvh: bool) -> None:
    data = random_frame(59, 3)
    glob = Export(orientation="bvh-global" if bvh else "sensor-global")
    loc = Export(orientation="bvh-local" if bvh else "bone-local")
    # convert then local: one converter doing both
    both = Converter(parse_contract({**options, "rotations": "local"}), glob, SKELETON)
    # local then convert: native local rotations, then the same numbers as a local export
    local_first = Converter(parse_contract({"rotations": "local"}), glob, SKELETON)
    convert_after = Converter(parse_contract({**options, "rotations": "local"}), loc, SKELETON)
    a = both.convert(data).data
    b = convert_after.convert(local_first.convert(data).data).data
    np.testing.assert_allclose(a, b, atol=2e-5)
    # and the other way: global from local composes the same as converting globals
    to_global = Converter(parse_contract(options), loc, SKELETON)
    direct = Converter(parse_contract(options), glob, SKELETON)
    c = to_global.convert(local_first.convert(data).data).data
    d = direct.convert(data).data
    np.testing.assert_allclose(c[:, :6], d[:, :6], atol=2e-5)
    same_rotation(c[:, 6:10], d[:, 6:10], atol=5e-6)


@pytest.mark.parametrize(
    "options",
    [
        {"coords": p, "heading": h}
        for p in ("enu", "ros", "unity", "unreal", "blender")
        for h in ("0", "-71")
    ]
    + [{"axes": "west,up,south"}],
    ids=str,
)
def test_rotation_commutes_with_the_change_of_basis(options: dict[str, str]) -> None:
    """rotate(q', C v) == C rotate(q, v), checked with scipy as the rotation."""
    data = random_frame(59, 4)
    contract = parse_contract({**options, "units": "m"})
    c = target_matrix(contract)
    assert c is not None
    q_new = Converter(contract, Export(), SKELETON).convert(data).data[:, 6:10]
    v = np.random.default_rng(5).normal(size=(59, 3))
    r = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    r_new = Rotation.from_quat(q_new.astype(np.float64), scalar_first=True)
    lhs = r_new.apply(v @ c.T)
    rhs = r.apply(v) @ c.T
    np.testing.assert_allclose(lhs, rhs, atol=3e-6)
    # the same with relay's own helper, and as matrices: R' = C R C^T
    np.testing.assert_allclose(quat.rotate(q_new, v @ c.T), rhs, atol=3e-6)
    np.testing.assert_allclose(r_new.as_matrix(), c @ r.as_matrix() @ c.T, atol=3e-6)


def _scipy_local(r: Rotation, parents: np.ndarray) -> np.ndarray:
    out = []
    for k, p in enumerate(parents):
        out.append((r[p].inv() * r[k] if p >= 0 else r[k]).as_quat(scalar_first=True))
    return np.array(out)


@pytest.mark.parametrize("skeleton", [SKELETON, STUDIO], ids=lambda s: f"{s.name}-{len(s)}")
@pytest.mark.parametrize("preset", ["native", "unity", "ros", "blender"])
def test_local_rotations_agree_with_scipy(skeleton: object, preset: str) -> None:
    from relay.skeleton import Skeleton

    assert isinstance(skeleton, Skeleton)
    n = len(skeleton)
    data = random_frame(n, 6)
    parents = np.array(skeleton.parents)
    contract = parse_contract({"coords": preset, "heading": "12", "rotations": "local"})
    out = Converter(contract, Export(), skeleton).convert(data).data
    c = target_matrix(contract)
    r = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    if c is not None:
        r = Rotation.from_matrix(c @ r.as_matrix() @ c.T)
    same_rotation(out[:, 6:10], _scipy_local(r, parents), atol=2e-6)
    # the root keeps its global rotation
    same_rotation(out[:1, 6:10], r[0].as_quat(scalar_first=True)[None], atol=2e-7)


@pytest.mark.parametrize("bvh", [False, True])
def test_composition_agrees_with_scipy(bvh: bool) -> None:
    """Global from a local export: scipy composes each chain from the root down."""
    data = random_frame(59, 7)
    export = Export(orientation="bvh-local" if bvh else "bone-local")
    out = Converter(parse_contract({"coords": "ros"}), export, SKELETON).convert(data).data
    local = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    glob: list[Rotation] = [Rotation.identity()] * 59
    for k in range(59):  # Calc order is not topological: walk each chain explicitly
        chain = [k]
        while PARENTS[chain[-1]] >= 0:
            chain.append(int(PARENTS[chain[-1]]))
        g = Rotation.identity()
        for bone in reversed(chain):
            g = g * local[bone]
        glob[k] = g
    g_all = Rotation.concatenate(glob)
    c = target_matrix(parse_contract({"coords": "ros"}))
    assert c is not None
    if bvh:  # BVH axes: X left, Y up, Z forward; ros: forward, left, up -> (z, x, y)
        c = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    expect = Rotation.from_matrix(c @ g_all.as_matrix() @ c.T).as_quat(scalar_first=True)
    same_rotation(out[:, 6:10], expect, atol=5e-6)


def test_random_rotations_agree_with_scipy_in_every_preset() -> None:
    data = random_frame(59, 8)
    r = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    for preset in ("ned", "enu", "ros", "bvh", "gltf", "unity", "unreal", "blender"):
        contract = parse_contract({"coords": preset, "heading": "-133"})
        c = target_matrix(contract)
        assert c is not None
        out = Converter(contract, Export(), SKELETON).convert(data).data
        expect = Rotation.from_matrix(c @ r.as_matrix() @ c.T).as_quat(scalar_first=True)
        same_rotation(out[:, 6:10], expect, atol=2e-6)
        np.testing.assert_allclose(np.linalg.norm(out[:, 6:10], axis=1), 1.0, atol=1e-6)


ORDERS = [*quat.EULER_ORDERS, *(o.lower() for o in quat.EULER_ORDERS)]


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("options", [{"coords": "unity"}, {"coords": "bvh", "rotations": "local"}])
def test_euler_agrees_with_scipy(order: str, options: dict[str, str]) -> None:
    data = random_frame(59, 9)
    conv = Converter(parse_contract({**options, "euler": order}), Export(), SKELETON)
    out = conv.convert(data)
    assert out.euler is not None
    assert out.euler.shape == (59, 3) and out.euler.dtype == np.float32
    r = Rotation.from_quat(out.data[:, 6:10].astype(np.float64), scalar_first=True)
    expect = r.as_euler(order, degrees=True)
    # compare angles modulo 360 (both take the middle angle in [-90, 90])
    diff = (out.euler - expect + 180.0) % 360.0 - 180.0
    assert np.abs(diff).max() < 2e-3
    # and they rebuild the rotation
    back = Rotation.from_euler(order, out.euler.astype(np.float64), degrees=True)
    same_rotation(back.as_quat(scalar_first=True), r.as_quat(scalar_first=True), atol=2e-6)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_at_gimbal_lock_rebuilds_the_rotation(order: str) -> None:
    angles = np.array([[30.0, 90.0, 0.0], [-50.0, -90.0, 20.0], [0.0, 90.0, 45.0]])
    r = Rotation.from_euler(order, angles, degrees=True)
    got = quat.to_euler(r.as_quat(scalar_first=True), order)
    assert np.abs(np.abs(got[:, 1]) - 90.0).max() < 1e-4
    back = Rotation.from_euler(order, got, degrees=True)
    same_rotation(back.as_quat(scalar_first=True), r.as_quat(scalar_first=True), atol=1e-6)
    plan = quat.EulerPlan(order)
    np.testing.assert_allclose(plan.degrees(r.as_quat(scalar_first=True).T).T, got, atol=1e-9)


def test_euler_of_a_known_pose() -> None:
    # 90 degrees about down (Global Z): in ned, intrinsic ZYX is yaw 90, pitch 0, roll 0
    data = random_frame(21, 10)
    data[:, 6:10] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    conv = Converter(parse_contract({"coords": "ned", "euler": "ZYX"}), Export(), STUDIO)
    np.testing.assert_allclose(conv.convert(data).euler, [[90.0, 0.0, 0.0]] * 21, atol=1e-4)
    # in ros (up is +Z) the same turn is -90 about Z
    conv = Converter(parse_contract({"coords": "ros", "euler": "ZYX"}), Export(), STUDIO)
    np.testing.assert_allclose(conv.convert(data).euler, [[-90.0, 0.0, 0.0]] * 21, atol=1e-4)
    # with quat=xyzw the Euler angles are still of the same rotation
    conv = Converter(
        parse_contract({"coords": "ros", "euler": "ZYX", "quat": "xyzw"}), Export(), STUDIO
    )
    out = conv.convert(data)
    np.testing.assert_allclose(out.euler, [[-90.0, 0.0, 0.0]] * 21, atol=1e-4)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(out.data[:, 6:10], [[0, 0, -s, s]] * 21, atol=1e-6)


def test_no_euler_unless_asked() -> None:
    conv = Converter(parse_contract({"coords": "unity"}), Export(), SKELETON)
    assert conv.convert(random_frame(59, 11)).euler is None


# --- what an export cannot give ------------------------------------------------------------


@pytest.mark.parametrize("orientation", ["bone-global", "bone-local", "bvh-global", "bvh-local"])
@pytest.mark.parametrize("coords", ["native", "unity"])
def test_world_vectors_need_sensor_global(orientation: str, coords: str) -> None:
    with pytest.raises(ContractError) as info:
        Converter(
            parse_contract({"coords": coords, "vectors": "world"}),
            Export(orientation=orientation),  # type: ignore[arg-type]
            SKELETON,
        )
    err = info.value
    assert err.option == "vectors" and err.value == "world"
    assert "sensor-global" in err.allowed and "vectors=sensor" in err.allowed
    assert orientation in err.allowed


def test_world_vectors_from_a_global_export_need_no_orientation() -> None:
    export = Export(orientation="bone-local", acceleration="global", gyro="global")
    conv = Converter(parse_contract({"coords": "unity", "vectors": "world"}), export, SKELETON)
    assert not conv.is_identity


def test_sensor_vectors_from_a_global_export() -> None:
    # refused without the sensor's orientation ...
    export = Export(orientation="bone-global", acceleration="global")
    with pytest.raises(ContractError) as info:
        Converter(parse_contract({"coords": "unity"}), export, SKELETON)
    assert info.value.option == "vectors" and "vectors=world" in info.value.allowed
    # ... but the native contract is what the source sends, whatever it is
    assert Converter(NATIVE, export, SKELETON).is_identity
    # and with sensor-global orientations it rotates the world vectors into the sensor
    data = random_frame(59, 12)
    export = Export(acceleration="global", gyro="global")
    out = Converter(parse_contract({"coords": "unity"}), export, SKELETON).convert(data).data
    r = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    np.testing.assert_allclose(out[:, 10:13], r.inv().apply(data[:, 10:13]), atol=3e-6)
    np.testing.assert_allclose(out[:, 13:16], r.inv().apply(data[:, 13:16]), atol=3e-6)


@pytest.mark.parametrize("preset", ["native", "ned", "enu", "unity", "unreal", "blender"])
def test_world_vectors_from_the_sensor(preset: str) -> None:
    data = random_frame(59, 13)
    contract = parse_contract({"coords": preset, "heading": "50", "vectors": "world"})
    out = Converter(contract, Export(), SKELETON).convert(data).data
    c = target_matrix(contract)
    c = np.eye(3) if c is None else c
    d = np.linalg.det(c)
    r = Rotation.from_quat(data[:, 6:10].astype(np.float64), scalar_first=True)
    np.testing.assert_allclose(out[:, 10:13], r.apply(data[:, 10:13]) @ c.T, atol=3e-6)
    np.testing.assert_allclose(out[:, 13:16], d * r.apply(data[:, 13:16]) @ c.T, atol=3e-6)


@pytest.mark.parametrize(
    ("sign", "reading"),
    [("up", (0.0, 0.0, -1.0)), ("down", (0.0, 0.0, 1.0))],
)
def test_gravity_removal_follows_the_export_sign(sign: str, reading: tuple[float, ...]) -> None:
    """A resting sensor, level: it reads 1 g up (or down, if the export says so)."""
    data = random_frame(21, 14)
    data[:, 6:10] = (1.0, 0.0, 0.0, 0.0)  # sensor frame = Global
    data[:, 10:13] = reading
    export = Export(gravity=sign)  # type: ignore[arg-type]
    for preset, up in (("unity", (0, 1, 0)), ("ros", (0, 0, 1)), ("ned", (0, 0, -1))):
        keep = parse_contract({"coords": preset, "vectors": "world", "accel": "m/s2"})
        remove = parse_contract({**_opts(keep), "gravity": "remove"})
        a_keep = Converter(keep, export, STUDIO).convert(data).data[:, 10:13]
        a_rest = Converter(remove, export, STUDIO).convert(data).data[:, 10:13]
        np.testing.assert_allclose(a_rest, 0.0, atol=1e-5)
        expected = np.array(up) * 9.80665 * (1 if sign == "up" else -1)
        np.testing.assert_allclose(a_keep, np.tile(expected, (21, 1)), atol=1e-5)


def _opts(contract: Contract) -> dict[str, str]:
    return {"coords": contract.coords, "vectors": "world", "accel": "m/s2"}


def test_payload_sizes_for_local_rotations() -> None:
    # a 21-bone body through a 59-bone table: its first 21 bones are a skeleton
    data = random_frame(21, 15)
    for options, export in (
        ({"rotations": "local"}, Export()),
        ({"coords": "unity"}, Export(orientation="bone-local")),
    ):
        big = Converter(parse_contract(options), export, SKELETON).convert(data).data
        body = get_skeleton("axis-neuron", 21)
        small = Converter(parse_contract(options), export, body).convert(data).data
        np.testing.assert_array_equal(big, small)
    conv = Converter(parse_contract({"rotations": "local"}), Export(), SKELETON)
    with pytest.raises(ValueError, match="60 bones"):
        conv.convert(random_frame(60, 15))
    with pytest.raises(ValueError, match="10 bones"):  # bone 7's parent is bone 17
        conv.convert(random_frame(10, 15))
    # without local rotations the size does not matter
    conv = Converter(parse_contract({"coords": "unity"}), Export(), SKELETON)
    assert conv.convert(random_frame(60, 15)).data.shape == (60, 16)


def test_all_combinations_construct_or_refuse_cleanly() -> None:
    built = 0
    refused: list[str] = []
    for export, options in itertools.product(EXPORTS, contract_options()):
        try:
            Converter(parse_contract(options), export, SKELETON)
            built += 1
        except ContractError as err:
            refused.append(err.option)
    assert built > 100 and len(refused) > 10
    assert set(refused) == {"vectors"}
