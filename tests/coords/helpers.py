"""Shared test material: random frames and every contract worth trying."""

import itertools

import numpy as np
from scipy.spatial.transform import Rotation

from relay.coords import Export

PRESETS = ("native", "ned", "enu", "ros", "bvh", "gltf", "threejs", "unity", "unreal", "blender")

EXPORTS = (
    Export(),
    Export(orientation="bone-global"),
    Export(orientation="bone-local"),
    Export(orientation="bvh-global", position="bvh"),
    Export(orientation="bvh-local"),
    Export(acceleration="global", gyro="global"),
    Export(acceleration="global", gyro="sensor", gravity="down"),
)


def random_frame(n: int, seed: int) -> np.ndarray:
    """A ``(n, 16)`` float32 payload: random vectors, random unit quaternions."""
    rng = np.random.default_rng(seed)
    data = rng.uniform(-2.0, 2.0, size=(n, 16)).astype(np.float32)
    data[:, 6:10] = Rotation.random(n, random_state=seed).as_quat(scalar_first=True)
    return data


def contract_options() -> list[dict[str, str]]:
    """A spread of contracts: every preset, headings, units, orders, spaces, Euler."""
    out: list[dict[str, str]] = []
    for preset, heading in itertools.product(PRESETS, ("0", "37.5")):
        out.append({"coords": preset, "heading": heading})
    extras = [
        {"units": "mm", "accel": "m/s2"},
        {"quat": "xyzw"},
        {"rotations": "local"},
        {"rotations": "local", "quat": "xyzw", "units": "cm"},
        {"vectors": "world"},
        {"vectors": "world", "gravity": "remove", "accel": "m/s2"},
        {"euler": "YXZ"},
        {"euler": "zxy", "rotations": "local", "vectors": "world"},
    ]
    for preset, extra in itertools.product(("native", "unity", "ros", "blender"), extras):
        out.append({"coords": preset, "heading": "-20", **extra})
    out.append({"axes": "left,down,back", "heading": "15", "rotations": "local"})
    return out


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """Quaternions equal up to sign, row by row."""
    err = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    assert err.max() <= atol, f"max difference {err.max()}"
