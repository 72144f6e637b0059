"""Contracts from subscription options (coordinates.md sections 3-4), the hello's resolved
contract, and every bad value refused with the option, the value and what is allowed."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relay.coords import (
    CONTRACT_OPTIONS,
    NATIVE,
    Contract,
    ContractError,
    Export,
    describe,
    parse_contract,
    parse_export,
)

# coordinates.md section 4, copied by hand: X, Y, Z, handedness, lengths.
PRESET_TABLE = {
    "ned": (["forward", "right", "down"], "right", "m"),
    "enu": (["east", "north", "up"], "right", "m"),
    "ros": (["forward", "left", "up"], "right", "m"),
    "bvh": (["left", "up", "forward"], "right", "cm"),
    "gltf": (["left", "up", "forward"], "right", "m"),
    "threejs": (["left", "up", "forward"], "right", "m"),
    "unity": (["right", "up", "forward"], "left", "m"),
    "unreal": (["forward", "right", "up"], "left", "cm"),
    "blender": (["left", "back", "up"], "right", "m"),
}


def test_no_options_is_native() -> None:
    assert parse_contract({}) == NATIVE
    assert parse_contract({"coords": "native"}) == NATIVE
    assert parse_contract({"coords": "native", "units": "m", "quat": "wxyz"}) == NATIVE
    # keys that are not contract options are the subscription parser's business
    assert parse_contract({"format": "json", "bones": "all"}) == NATIVE


@pytest.mark.parametrize("preset", sorted(PRESET_TABLE))
def test_presets_resolve(preset: str) -> None:
    axes, hand, units = PRESET_TABLE[preset]
    d = describe(parse_contract({"coords": preset}))
    assert d["axes"] == axes
    assert d["handedness"] == hand
    assert d["units"] == units
    assert d["coords"] == ("gltf" if preset == "threejs" else preset)
    assert d["accel"] == "g" and d["quat"] == "wxyz"
    assert d["rotations"] == "global" and d["vectors"] == "sensor"
    assert d["gravity"] == "keep" and d["euler"] is None and d["heading"] == 0.0


def test_describe_native() -> None:
    d = describe(NATIVE)
    assert d["axes"] == ["north", "east", "down"]
    assert d["handedness"] == "right" and d["units"] == "m" and d["coords"] == "native"
    d = describe(NATIVE, Export(orientation="bvh-global", position="bvh"))
    assert d["axes"] == ["left", "up", "forward"]
    assert d["source"] == {
        "orientation": "bvh-global",
        "acceleration": "sensor",
        "gyro": "sensor",
        "gravity": "up",
        "position": "bvh",
    }


def test_every_option_reaches_the_contract() -> None:
    c = parse_contract(
        {
            "coords": "unity",
            "heading": "45",
            "units": "mm",
            "accel": "m/s2",
            "quat": "xyzw",
            "rotations": "local",
            "vectors": "world",
            "gravity": "remove",
            "euler": "zxy",
        }
    )
    d = describe(c)
    assert d == {
        "coords": "unity",
        "axes": ["right", "up", "forward"],
        "handedness": "left",
        "units": "mm",
        "accel": "m/s2",
        "accel_unit": "mm/s2",
        "quat": "xyzw",
        "rotations": "local",
        "vectors": "world",
        "gravity": "remove",
        "heading": 45.0,
        "euler": "zxy",
    }
    assert set(CONTRACT_OPTIONS) <= set(d)


def test_units_override_the_preset() -> None:
    assert parse_contract({"coords": "bvh", "units": "m"}).units == "m"
    assert parse_contract({"coords": "unity", "units": "cm"}).units == "cm"
    assert parse_contract({"coords": "unreal"}).units == "cm"


@pytest.mark.parametrize(
    ("axes", "hand"),
    [
        ("left,up,forward", "right"),
        ("right,up,forward", "left"),
        ("forward,left,up", "right"),
        ("back,right,up", "right"),
        ("down,forward,right", "right"),
        ("north,east,down", "right"),
        ("east,north,up", "right"),
        ("west,up,south", "left"),
        ("forward,west,up", "right"),
    ],
)
def test_custom_axes(axes: str, hand: str) -> None:
    c = parse_contract({"axes": axes})
    assert c.coords == "custom"
    d = describe(c)
    assert d["axes"] == axes.split(",")
    assert d["handedness"] == hand
    assert d["units"] == "m"


def test_custom_axes_tolerate_case_and_spaces() -> None:
    assert parse_contract({"axes": " Left, UP ,forward"}) == parse_contract(
        {"axes": "left,up,forward"}
    )


def test_equal_meanings_give_equal_contracts() -> None:
    assert parse_contract({"coords": "threejs"}) == parse_contract({"coords": "gltf"})
    assert parse_contract({"coords": "UNITY"}) == parse_contract({"coords": "unity"})
    for same in ("360", "0.0", "-360", "-0", "+0"):
        assert parse_contract({"coords": "ned", "heading": same}) == parse_contract(
            {"coords": "ned"}
        )
    assert parse_contract({"coords": "ned", "heading": "-90"}).heading == 270.0
    assert parse_contract({"coords": "ned", "heading": "90"}) == parse_contract(
        {"coords": "ned", "heading": "90.0"}
    )
    # preset axes given again, in the preset's words or in equivalent ones
    assert parse_contract({"coords": "unity", "axes": "right,up,forward"}) == parse_contract(
        {"coords": "unity"}
    )
    assert parse_contract({"coords": "enu", "axes": "east,north,up"}) == parse_contract(
        {"coords": "enu"}
    )
    assert parse_contract({"coords": "ros", "axes": "north,west,up"}) == parse_contract(
        {"coords": "ros"}
    )


def test_contracts_are_hashable_and_frozen() -> None:
    contracts = {parse_contract({"coords": p}) for p in PRESET_TABLE}
    assert len(contracts) == len(PRESET_TABLE) - 1  # threejs is gltf
    c = parse_contract({"coords": "unity"})
    with pytest.raises(AttributeError):
        c.units = "cm"  # type: ignore[misc]
    assert hash(c) == hash(parse_contract({"coords": "unity"}))


def test_heading_values() -> None:
    assert parse_contract({"coords": "ned", "heading": "12.5"}).heading == 12.5
    assert parse_contract({"coords": "ned", "heading": "1e2"}).heading == 100.0
    assert parse_contract({"coords": "ros", "heading": "-45"}).heading == 315.0


BAD = [
    ("coords", "", "coords"),
    ("coords", "nedd", "coords"),
    ("coords", "unity2", "coords"),
    ("coords", "custom", "coords"),
    ("coords", "native;drop", "coords"),
    ("axes", "", "axes"),
    ("axes", "left,up", "axes"),
    ("axes", "left,up,forward,down", "axes"),
    ("axes", "left,left,up", "axes"),
    ("axes", "left,right,up", "axes"),
    ("axes", "up,down,left", "axes"),
    ("axes", "forward,back,up", "axes"),
    ("axes", "north,south,up", "axes"),
    ("axes", "forward,north,up", "axes"),
    ("axes", "x,y,z", "axes"),
    ("axes", "left,up,forwards", "axes"),
    ("axes", ",,", "axes"),
    ("heading", "", "heading"),
    ("heading", "abc", "heading"),
    ("heading", "nan", "heading"),
    ("heading", "NaN", "heading"),
    ("heading", "inf", "heading"),
    ("heading", "-inf", "heading"),
    ("heading", "1e400", "heading"),
    ("heading", "361", "heading"),
    ("heading", "-1000", "heading"),
    ("heading", "1e300", "heading"),
    ("heading", "90deg", "heading"),
    ("heading", "0x10", "heading"),
    ("heading", "1_0", "heading"),
    ("heading", "9 0", "heading"),
    ("units", "", "units"),
    ("units", "km", "units"),
    ("units", "inch", "units"),
    ("units", "1", "units"),
    ("accel", "", "accel"),
    ("accel", "m/s", "accel"),
    ("accel", "ms2", "accel"),
    ("accel", "9.81", "accel"),
    ("quat", "", "quat"),
    ("quat", "xyz", "quat"),
    ("quat", "zyxw", "quat"),
    ("rotations", "", "rotations"),
    ("rotations", "parent", "rotations"),
    ("vectors", "", "vectors"),
    ("vectors", "global", "vectors"),
    ("gravity", "", "gravity"),
    ("gravity", "subtract", "gravity"),
    ("euler", "", "euler"),
    ("euler", "XYZX", "euler"),
    ("euler", "XYX", "euler"),
    ("euler", "XXY", "euler"),
    ("euler", "XY", "euler"),
    ("euler", "xYz", "euler"),
    ("euler", "ABC", "euler"),
    ("euler", "123", "euler"),
]


@pytest.mark.parametrize(("option", "value", "named"), BAD)
def test_bad_values_are_refused(option: str, value: str, named: str) -> None:
    options = {"coords": "unity", option: value} if option not in ("coords", "axes") else {}
    options[option] = value
    with pytest.raises(ContractError) as info:
        parse_contract(options)
    err = info.value
    assert err.option == named
    assert err.value == value
    assert err.allowed
    assert f"{named}=" in str(err) and repr(value) in str(err)


def test_errors_say_what_is_allowed() -> None:
    with pytest.raises(ContractError) as info:
        parse_contract({"units": "km"})
    assert "m, cm, mm" in info.value.allowed
    with pytest.raises(ContractError) as info:
        parse_contract({"coords": "bogus"})
    for preset in PRESET_TABLE:
        assert preset in info.value.allowed
    with pytest.raises(ContractError) as info:
        parse_contract({"euler": "XYZX"})
    assert "XYZ" in info.value.allowed and "ZYX" in info.value.allowed


@pytest.mark.parametrize(
    ("options", "option", "value"),
    [
        ({"coords": "unity", "axes": "left,up,forward"}, "axes", "left,up,forward"),
        ({"coords": "enu", "axes": "forward,left,up"}, "axes", "forward,left,up"),
        ({"coords": "ned", "axes": "forward,left,up"}, "axes", "forward,left,up"),
        ({"coords": "native", "axes": "north,east,down"}, "axes", "north,east,down"),
        # forward and east are perpendicular only at heading 0 and 180
        ({"axes": "forward,east,down", "heading": "30"}, "axes", "forward,east,down"),
        ({"vectors": "sensor", "gravity": "remove"}, "gravity", "remove"),
        ({"coords": "unity", "gravity": "remove"}, "gravity", "remove"),
    ],
)
def test_contradictions_are_refused(options: dict[str, str], option: str, value: str) -> None:
    with pytest.raises(ContractError) as info:
        parse_contract(options)
    assert (info.value.option, info.value.value) == (option, value)
    assert info.value.allowed


def test_forward_east_ok_at_heading_zero() -> None:
    assert describe(parse_contract({"axes": "forward,east,down"}))["handedness"] == "right"


def test_long_garbage_is_shortened_in_the_message() -> None:
    junk = "x" * 10_000
    with pytest.raises(ContractError) as info:
        parse_contract({"coords": junk})
    assert info.value.value == junk
    assert len(str(info.value)) < 1000


def test_non_string_values() -> None:
    assert parse_contract({"coords": "ned", "heading": 90}).heading == 90.0  # type: ignore[dict-item]
    with pytest.raises(ContractError) as info:
        parse_contract({"coords": None, "units": ["m"]})  # type: ignore[dict-item]
    assert info.value.option == "units"


def test_parse_export() -> None:
    assert parse_export({}) == Export()
    e = parse_export({"orientation": "bvh-local", "acceleration": "global", "gravity": "down"})
    assert e == Export(orientation="bvh-local", acceleration="global", gravity="down")
    with pytest.raises(ContractError) as info:
        parse_export({"orientation": "sensor"})
    assert info.value.option == "orientation" and "sensor-global" in info.value.allowed
    with pytest.raises(ValueError, match="gyro"):
        Export(gyro="world")  # type: ignore[arg-type]


def test_contract_fields_default_to_native() -> None:
    assert Contract() == NATIVE
    assert NATIVE.target_axes is None
    assert Contract(coords="unity").target_axes == ("right", "up", "forward")


@pytest.mark.parametrize(
    ("options", "says"),
    [
        ({"axes": "left,right,up"}, "left and right are on one line"),
        ({"axes": "up,north,down"}, "up and down are on one line"),
        ({"axes": "forward,north,up"}, "forward and north are on one line at heading 0"),
        ({"axes": "forward,east,up", "heading": "30"}, "not perpendicular at heading 30"),
        ({"axes": "forward,forward,up"}, "a word given twice"),
    ],
)
def test_axes_errors_say_why(options: dict[str, str], says: str) -> None:
    with pytest.raises(ContractError, match=says):
        parse_contract(options)


VALUES = st.one_of(
    st.text(max_size=20),
    st.sampled_from(
        [
            "unity",
            "native",
            "left,up,forward",
            "90",
            "nan",
            "cm",
            "m/s2",
            "xyzw",
            "local",
            "world",
            "remove",
            "ZXY",
            "1e999",
            "-0",
            " ",
            ",",
            "forward,,up",
        ]
    ),
)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(CONTRACT_OPTIONS), VALUES, max_size=6))
def test_any_options_give_a_contract_or_a_contract_error(options: dict[str, str]) -> None:
    error: ContractError | None = None
    try:
        contract = parse_contract(options)
    except ContractError as err:
        error = err
    if error is not None:
        assert error.option in CONTRACT_OPTIONS
        assert error.value == options[error.option]
        assert error.allowed
        return
    assert hash(contract) == hash(parse_contract(options))
    d = describe(contract)
    assert len(d["axes"]) == 3  # type: ignore[arg-type]
    assert d["handedness"] in ("right", "left")
