"""Walking and idle motion: contacts, planted feet, loops, the recording, the rig."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relay.coords import Export
from relay.motion import Performer
from relay.motion.bvh import load_recording, parse_bvh
from relay.motion.idle import CROSSFADE
from relay.skeleton import get_skeleton


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs of the runs of ones (end exclusive)."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def test_walking_contacts_alternate_and_planted_feet_do_not_slide() -> None:
    p = Performer(bones=21, motion="walk", seed=4, heading_deg=75.0)
    rate = 240.0
    s = p.sample(np.arange(0, p.period, 1 / rate))
    cycle = p.period / 10
    starts = {}
    for side, col, bone in (("left", 0, "LeftFoot"), ("right", 1, "RightFoot")):
        flags = s.contacts[:, col]
        runs = [r for r in _runs(flags == 1) if r[0] > 0 and r[1] < len(flags)]
        # one stance per gait cycle (10 cycles per lap; the lap's ends cut one)
        assert len(runs) >= 9
        durations = np.array([(b - a) / rate for a, b in runs])
        assert np.all((durations > 0.45 * cycle) & (durations < 0.75 * cycle))
        foot = s.data[:, p.rig.index(bone)]
        for a, b in runs:
            # bound: 0.25 m/s horizontally, and under 5 mm of travel over a whole stance
            speed = np.linalg.norm(foot[a:b, 3:5], axis=-1)
            assert speed.max() < 0.25
            assert np.linalg.norm(foot[b - 1, 0:2] - foot[a, 0:2]) < 0.005
        # in swing the foot leaves the ground and moves fast
        swing = flags == 0
        assert (-foot[swing, 2]).max() > 0.15 and np.linalg.norm(
            foot[swing, 3:5], axis=-1
        ).max() > 2
        starts[side] = np.array([a for a, _ in runs]) / rate
    # the feet alternate: each right touch-down falls between two left ones, half a cycle on
    lag = (starts["right"][:, None] - starts["left"][None, :]) % cycle
    assert np.abs(lag[:, 0] - cycle / 2).max() < 0.05 * cycle
    # both feet on the ground only in double support, never both in the air
    assert (s.contacts.sum(axis=1) >= 1).all()


def test_walk_travels_round_a_loop_along_its_heading() -> None:
    p = Performer(bones=59, motion="walk", seed=0, heading_deg=90.0)  # east
    s = p.sample(np.array([0.0, 0.5, p.period / 2]))
    hips = s.data[:, 0]
    v0 = hips[0, 3:6]
    assert v0[1] > 0.5 and abs(v0[0]) < 0.3 * v0[1]  # moving east
    assert -hips[0, 2] > 0.8  # hips about 0.85 m up (Z down)
    # half a lap later it is on the far side of its circle, a few metres away
    assert 2.0 < np.linalg.norm(hips[2, 0:2] - hips[0, 0:2]) < 5.0


@pytest.mark.parametrize("motion", ["walk", "idle"])
def test_loops_without_a_jump(motion: str) -> None:
    p = Performer(bones=59, motion=motion, seed=7, rate=120.0)  # type: ignore[arg-type]
    n = p.loop_frames
    assert n is not None and n == round(p.period * 120)
    t = np.array([0.0, 0.123, 3.3])
    a, b = p.sample(t).data, p.sample(t + p.period).data
    np.testing.assert_allclose(a, b, atol=1e-9)
    # frames across the seam change no more than frames elsewhere
    d = p.sample(np.arange(-60, 60) / 120.0).data
    step = np.abs(np.diff(d[:, :, :6], axis=0)).max(axis=(1, 2))
    seam = step[59]
    assert seam <= 1.5 * np.median(step) + 1e-6 or seam <= np.percentile(step, 95)
    # cached frames: frame k and frame k + n are the same numbers
    np.testing.assert_array_equal(p.frame(5).data, p.frame(5 + n).data)
    assert p.frame(5 + n).frame_index == 5 + n


def _recording_fk(frame: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Independent BVH forward kinematics with scipy: name -> (position m, rotation)."""
    bvh = load_recording()
    row = bvh.motion[frame]
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    col = 0
    for joint in bvh.joints:
        if len(joint.channels) == 6:
            pos = row[col : col + 3] / 100
            ang = row[col + 3 : col + 6]
        else:
            ang = row[col : col + 3]
        col += len(joint.channels)
        local = Rotation.from_euler("YXZ", ang, degrees=True)
        if joint.parent < 0:
            out[joint.name] = (pos, local)
        else:
            pp, pr = out[bvh.joints[joint.parent].name]
            out[joint.name] = (pp + pr.apply(np.array(joint.offset) / 100), pr * local)
    return out


def test_idle_left_arm_follows_the_recording() -> None:
    # bvh-global orientations, positions mapped back to BVH axes (heading 0: forward is
    # north, left is west, up is -Z)
    p = Performer(bones=59, motion="idle", export=Export(orientation="bvh-global"))
    m = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # BVH axes -> Global
    names = ["LeftForeArm", "LeftHand", "LeftHandIndex3", "LeftHandThumb3", "LeftHandPinky2"]
    fade = round(CROSSFADE / 0.008)
    frames = np.arange(fade + 10, 2156 - fade - 10, 37)
    s = p.sample(frames * 0.008).data
    errors = []
    for i, k in enumerate(frames):
        rec = _recording_fk(int(k))
        sp, sr = rec["LeftShoulder"]
        shoulder = p.rig.index("LeftShoulder")
        q = s[i, shoulder, 6:10]
        out_r = Rotation.from_quat([q[1], q[2], q[3], q[0]])
        for name in names:
            b = p.rig.index(name)
            expected = sr.inv().apply(rec[name][0] - sp)
            got = out_r.inv().apply(m.T @ (s[i, b, 0:3] - s[i, shoulder, 0:3]))
            errors.append(np.linalg.norm(got - expected))
    errors_cm = np.array(errors) * 100
    # the loop is the recording low-passed (20 ms Gaussian): close, not equal
    assert np.median(errors_cm) < 0.2 and errors_cm.max() < 2.0
    # and it really moves: the hand travels tens of centimetres over the recording
    hand = s[:, p.rig.index("LeftHand"), 0:3]
    assert np.ptp(hand, axis=0).max() > 0.2


def test_rig_uses_the_recordings_proportions_in_calc_order() -> None:
    p = Performer(bones=59, motion="idle")
    rig = p.rig
    assert rig.names == get_skeleton("axis-neuron", 59).bones
    # leg lengths from the OFFSET lines: 41.87 cm each; arm 26.5 cm; hips 93.02 cm up
    d = p.sample([0.0]).data[0]
    knee, ankle = d[rig.index("LeftLeg"), 0:3], d[rig.index("LeftFoot"), 0:3]
    assert np.linalg.norm(ankle - knee) == pytest.approx(0.4187, abs=1e-6)
    shoulder, elbow = d[rig.index("RightArm"), 0:3], d[rig.index("RightForeArm"), 0:3]
    assert np.linalg.norm(elbow - shoulder) == pytest.approx(0.265, abs=1e-6)
    # the performer faces north (heading 0): the left hip is west (-Y) of the right one
    assert d[rig.index("LeftUpLeg"), 1] < d[rig.index("RightUpLeg"), 1]


def test_exports_relate_as_documented() -> None:
    t = np.linspace(0.0, 3.0, 7)
    kinds = ("sensor-global", "bone-global", "bone-local", "bvh-global", "bvh-local")
    q = {
        k: Performer(bones=59, motion="walk", export=Export(orientation=k))
        .sample(t)
        .data[..., 6:10]
        for k in kinds
    }  # type: ignore[arg-type]
    rig = Performer(bones=59).rig
    rot = {k: Rotation.from_quat(v.reshape(-1, 4)[:, [1, 2, 3, 0]]) for k, v in q.items()}
    n = len(t) * rig.n
    mount = Rotation.from_matrix(
        np.broadcast_to(rig.sensor_mounts, (len(t), rig.n, 3, 3)).reshape(n, 3, 3)
    )
    b0 = Rotation.from_matrix(
        np.broadcast_to(rig.bone_frames, (len(t), rig.n, 3, 3)).reshape(n, 3, 3)
    )
    m = Rotation.from_matrix([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    # sensor = bone * mount, and the mounts really differ from identity
    assert np.allclose(
        (rot["bone-global"] * mount * rot["sensor-global"].inv()).magnitude(), 0, atol=1e-6
    )
    assert (mount.magnitude() > math.radians(5)).all()
    # bone-global = M * bvh-global * B0
    assert np.allclose(
        (m * rot["bvh-global"] * b0 * rot["bone-global"].inv()).magnitude(), 0, atol=1e-6
    )
    # locals compose to globals along the parents
    for glob, loc in (("bone-global", "bone-local"), ("bvh-global", "bvh-local")):
        g = rot[glob].as_quat().reshape(len(t), rig.n, 4)
        lo = rot[loc].as_quat().reshape(len(t), rig.n, 4)
        for i in range(1, rig.n):
            par = int(rig.parents[i])
            composed = Rotation.from_quat(g[:, par]) * Rotation.from_quat(lo[:, i])
            assert np.allclose(
                (composed * Rotation.from_quat(g[:, i]).inv()).magnitude(), 0, atol=1e-6
            )


def test_seeds_are_deterministic_and_differ() -> None:
    t = np.array([0.3, 1.7])
    a = Performer(bones=21, seed=5).sample(t).data
    b = Performer(bones=21, seed=5).sample(t).data
    c = Performer(bones=21, seed=6).sample(t).data
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_noise_is_seeded_and_only_on_the_sensors() -> None:
    quiet = Performer(bones=21, seed=1, rate=120.0)
    noisy = [Performer(bones=21, seed=1, rate=120.0, noise=1.0) for _ in range(2)]
    f0, f1, f2 = quiet.frame(10).data, noisy[0].frame(10).data, noisy[1].frame(10).data
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(f0[:, :10], f1[:, :10])
    diff = (f1 - f0)[:, 10:]
    assert 0.001 < np.std(diff[:, :3]) < 0.05 and 0.002 < np.std(diff[:, 3:]) < 0.1


def test_bad_performer_options_are_refused() -> None:
    with pytest.raises(ValueError, match="bones"):
        Performer(bones=22)
    with pytest.raises(ValueError, match="motion"):
        Performer(motion="run")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rate"):
        Performer(rate=0.0)
    with pytest.raises(ValueError, match="noise"):
        Performer(noise=-1.0)
    with pytest.raises(ValueError, match="needs a rate"):
        Performer().frame(0)


def test_bvh_parser_reads_the_recording_and_refuses_garbage() -> None:
    bvh = load_recording()
    assert len(bvh.joints) == 59 and bvh.motion.shape == (2156, 180)
    assert bvh.frame_time == pytest.approx(0.008)
    with pytest.raises(ValueError, match="motion values"):
        parse_bvh(
            "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 0\n}\n"
            "MOTION\nFrames: 2\nFrame Time: 0.1\n1 2\n"
        )
    with pytest.raises(ValueError, match="HIERARCHY"):
        parse_bvh("not a bvh")


def test_cached_frames_and_avatars_share_one_loop() -> None:
    p = Performer(bones=59, motion="walk", seed=2, rate=120.0, phase=0.25)
    n = p.loop_frames
    assert n is not None
    for k in (0, 7, 100, n + 3):
        a, b = p.frame(k).data, p.frame_at(k / 120.0, frame_index=k).data
        np.testing.assert_allclose(a, b, atol=1e-6)
    other = p.with_avatar(1, phase=0.5, offset=(0.0, 2.0, 0.0))
    assert (other.avatar, other.name) == (1, "Avatar01")
    assert other._cache is p._cache  # one computed loop for every avatar
    half = round(n * 0.5)
    a, b = other.frame(10).data, p.frame(10 + half).data
    np.testing.assert_allclose(
        a[:, 0:3] - b[:, 0:3], np.broadcast_to([0, 2.0, 0], (59, 3)), atol=1e-5
    )
    np.testing.assert_array_equal(a[:, 3:], b[:, 3:])
    np.testing.assert_allclose(other.frame(10).data, other.frame_at(10 / 120.0).data, atol=1e-5)
    fresh = Performer(bones=21, motion="idle", rate=60.0)
    assert fresh.precompute() == fresh.loop_frames  # the whole loop, once
    assert fresh.precompute() == 0
    assert Performer(bones=21, rate=1000.0, cache_frames=1000).precompute() == 0  # too long
