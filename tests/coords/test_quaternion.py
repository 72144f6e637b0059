"""relay.quaternion against scipy's Rotation (an independent implementation)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relay import quaternion as quat

from .helpers import same_rotation


def _random(n: int, seed: int) -> tuple[Rotation, np.ndarray]:
    r = Rotation.random(n, random_state=seed)
    return r, r.as_quat(scalar_first=True)


def test_multiply_is_composition() -> None:
    (ra, a), (rb, b) = _random(200, 1), _random(200, 2)
    same_rotation(quat.multiply(a, b), (ra * rb).as_quat(scalar_first=True), atol=1e-12)
    # Hamilton's rules: i j = k, j i = -k, i i = -1
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_array_equal(quat.multiply(i, j), k)
    np.testing.assert_array_equal(quat.multiply(j, i), -k)
    np.testing.assert_array_equal(quat.multiply(i, i), -np.eye(4)[0])


def test_product_tensor_with_conjugate_left() -> None:
    (ra, a), (rb, b) = _random(50, 3), _random(50, 4)
    got = quat.outer(a, b) @ quat.product_tensor(conj_left=True)
    same_rotation(got, (ra.inv() * rb).as_quat(scalar_first=True), atol=1e-12)
    np.testing.assert_allclose(got, quat.multiply(quat.conjugate(a), b), atol=1e-15)


def test_matrix_and_rotate() -> None:
    r, q = _random(100, 5)
    np.testing.assert_allclose(quat.to_matrix(q), r.as_matrix(), atol=1e-12)
    v = np.random.default_rng(6).normal(size=(100, 3))
    np.testing.assert_allclose(quat.rotate(q, v), r.apply(v), atol=1e-12)
    # float32 in, float32 out
    assert quat.rotate(q.astype(np.float32), v.astype(np.float32)).dtype == np.float32


def test_axis_angle() -> None:
    axes = np.random.default_rng(7).normal(size=(20, 3))
    angles = np.linspace(-3, 3, 20)
    q = quat.from_axis_angle(axes, angles)
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    expect = Rotation.from_rotvec(unit * angles[:, None]).as_quat(scalar_first=True)
    same_rotation(q, expect, atol=1e-12)


@pytest.mark.parametrize("order", [*quat.EULER_ORDERS, *(o.lower() for o in quat.EULER_ORDERS)])
def test_euler(order: str) -> None:
    r, q = _random(300, 8)
    np.testing.assert_allclose(quat.to_euler(q, order), r.as_euler(order, degrees=True), atol=1e-9)
    rad = quat.to_euler(q, order, degrees=False)
    np.testing.assert_allclose(rad, r.as_euler(order), atol=1e-11)
    np.testing.assert_allclose(
        quat.EulerPlan(order).degrees(q.T).T, r.as_euler(order, True), atol=1e-9
    )


def test_euler_of_one_axis() -> None:
    q = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(30.0))
    np.testing.assert_allclose(quat.to_euler(q, "YXZ"), [30.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat.to_euler(q, "xyz"), [0.0, 30.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("order", ["XYX", "XYZX", "xYz", "", "ABC", "XY"])
def test_bad_orders(order: str) -> None:
    assert not quat.check_euler_order(order)
    with pytest.raises(ValueError, match="euler order"):
        quat.EulerPlan(order)
    with pytest.raises(ValueError, match="euler order"):
        quat.to_euler(np.array([1.0, 0, 0, 0]), order)


def test_topology_refuses_a_cycle() -> None:
    with pytest.raises(ValueError, match="cycle"):
        quat.Topology([-1, 2, 1])


def test_topology_round_trip_on_a_long_chain() -> None:
    n = 40  # one chain, depth 40: six pointer-jumping steps
    top = quat.Topology([-1, *range(n - 1)])
    r, q = _random(n, 9)
    local = top.to_local(q.T.astype(np.float32))
    np.testing.assert_allclose(top.to_global(local), q.T, atol=2e-5)
    expect = r[0]
    for k in range(1, n):
        expect = expect * Rotation.from_quat(local[:, k].astype(np.float64), scalar_first=True)
    same_rotation(top.to_global(local)[:, -1][None], expect.as_quat(scalar_first=True)[None], 2e-5)
