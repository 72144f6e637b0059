"""Coordinate contracts (coordinates.md): parsing, resolving and converting whole frames.

INTERFACE SEED: the API below is the contract other modules code against. The coords
issue (#3) fills in every preset, custom axes, units, local rotations, world vectors and
Euler angles; until then only the identity contract converts.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from relay.skeleton import Skeleton

CONTRACT_OPTIONS = (
    "coords",
    "axes",
    "heading",
    "units",
    "accel",
    "quat",
    "rotations",
    "vectors",
    "gravity",
    "euler",
)

Orientation = Literal["sensor-global", "bone-global", "bone-local", "bvh-global", "bvh-local"]
VectorFrame = Literal["sensor", "global"]


class ContractError(ValueError):
    """An unknown, malformed or impossible contract option."""

    def __init__(self, option: str, value: str, allowed: str) -> None:
        self.option = option
        self.value = value
        self.allowed = allowed
        super().__init__(f"{option}={value!r}: {allowed}")


@dataclass(frozen=True, slots=True)
class Export:
    """What a source sends (coordinates.md section 1); nothing in a frame says it."""

    orientation: Orientation = "sensor-global"
    acceleration: VectorFrame = "sensor"
    gyro: VectorFrame = "sensor"
    gravity: Literal["up", "down"] = "up"
    """Which way a resting accelerometer's 1 g reads (coordinates.md section 5)."""


@dataclass(frozen=True, slots=True)
class Contract:
    """A subscriber's frame contract: hashable, equal contracts share converted frames."""

    coords: str = "native"
    axes: tuple[str, str, str] | None = None
    heading: float = 0.0
    units: Literal["m", "cm", "mm"] | None = None
    accel: Literal["g", "m/s2"] = "g"
    quat: Literal["wxyz", "xyzw"] = "wxyz"
    rotations: Literal["global", "local"] = "global"
    vectors: Literal["sensor", "world"] = "sensor"
    gravity: Literal["keep", "remove"] = "keep"
    euler: str | None = None


NATIVE = Contract()


def parse_contract(options: Mapping[str, str]) -> Contract:
    """The contract from subscription options; ignores keys not in CONTRACT_OPTIONS."""
    for key in CONTRACT_OPTIONS:
        value = options.get(key)
        if value is not None and not (key == "coords" and value == "native"):
            raise ContractError(key, value, "not implemented yet")
    return NATIVE


def describe(contract: Contract) -> dict[str, object]:
    """The resolved contract for the hello message (axes as words, handedness, ...)."""
    return {
        "coords": contract.coords,
        "axes": ["north", "east", "down"],
        "handedness": "right",
        "units": "m",
        "accel": contract.accel,
        "quat": contract.quat,
        "rotations": contract.rotations,
        "vectors": contract.vectors,
        "gravity": contract.gravity,
        "heading": contract.heading,
        "euler": contract.euler,
    }


@dataclass(frozen=True, slots=True)
class Converted:
    """A converted payload: ``data`` in the frame layout (quaternion columns 6-9 in the
    contract's order), ``euler`` the ``(bones, 3)`` degrees when the contract asks."""

    data: NDArray[np.float32]
    euler: NDArray[np.float32] | None = None


class Converter:
    """Converts whole ``(bones, 16)`` payloads from a source's export to a contract."""

    def __init__(self, contract: Contract, export: Export, skeleton: Skeleton) -> None:
        self.contract = contract
        self.export = export
        self.skeleton = skeleton
        self.is_identity = contract == NATIVE

    def convert(self, data: NDArray[np.float32]) -> Converted:
        """The payload in the contract; the identity contract returns ``data`` itself."""
        return Converted(data)
