"""arm_sim.cdr: the hot path's hand-written CDR gives rosbags' bytes exactly, and rclpy reads it (and it
reads rclpy's) field for field.  rclpy's own bytes are not compared whole: Fast CDR leaves its padding
bytes uninitialised and may add trailing padding."""

import math

import numpy as np
import pytest

from arm_sim import cdr
from arm_sim.interfaces import typestore
from arm_sim.params import JOINT_NAMES

rng = np.random.default_rng(0)
Q, QD, A, HAND, HV, TGT = (rng.normal(size=2), rng.normal(size=2), rng.random(6), rng.normal(size=2),
                           rng.normal(size=2), rng.normal(size=2))
STAMP = 5_000_000_123


def _rosbags(msgtype, **fields):
    st = typestore()
    t = st.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=5, nanosec=123),
                                      frame_id=fields.pop("frame_id"))
    return bytes(st.serialize_cdr(t[msgtype](header=header, **fields), msgtype))


def _point(xy):
    return typestore().types["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=0.0)


@pytest.mark.parametrize("frame", ["world", "", "ab", "abcdefgh"])
def test_arm_state_is_rosbags_byte_for_byte_and_round_trips(frame):
    st = typestore().types
    ref = _rosbags("adaptive_reach/msg/ArmState", frame_id=frame, q=Q, qd=QD, activation=A, hand=_point(HAND),
                   hand_velocity=st["geometry_msgs/msg/Vector3"](x=HV[0], y=HV[1], z=0.0),
                   target=_point(TGT), episode_id=7, step=12, in_goal=True)
    mine = cdr.encode_arm_state(STAMP, Q, QD, A, HAND, HV, TGT, 7, 12, True, frame)
    assert mine == ref
    d = cdr.decode_arm_state(mine)
    for key, v in (("q", Q), ("qd", QD), ("a", A), ("hand", HAND), ("hand_velocity", HV), ("target", TGT)):
        assert np.array_equal(d[key], v), key
    assert (d["episode_id"], d["step"], d["in_goal"], d["stamp_ns"]) == (7, 12, True, STAMP)


def test_nan_target_survives():
    d = cdr.decode_arm_state(cdr.encode_arm_state(0, Q, QD, A, HAND, HV, (math.nan, math.nan), 0, 0, False))
    assert np.all(np.isnan(d["target"])) and d["in_goal"] is False


@pytest.mark.parametrize("n", [0, 1, 6, 7])
@pytest.mark.parametrize("controller", ["policy", "", "nops"])
def test_muscle_command_is_rosbags_byte_for_byte_and_round_trips(n, controller):
    u = rng.random(n)
    ref = _rosbags("adaptive_reach/msg/MuscleCommand", frame_id="", excitation=u, controller=controller,
                   policy_version=4, episode_id=5, step=6)
    mine = cdr.encode_muscle_command(STAMP, u, controller, 4, 5, 6)
    assert mine == ref
    c = cdr.decode_muscle_command(mine)
    assert np.array_equal(c.excitation, u)
    assert (c.stamp_ns, c.controller, c.policy_version, c.episode_id, c.step) == (STAMP, controller, 4, 5, 6)


def test_joint_state_is_rosbags_byte_for_byte():
    ref = _rosbags("sensor_msgs/msg/JointState", frame_id="", name=list(JOINT_NAMES), position=Q, velocity=QD,
                   effort=np.zeros(0))
    assert cdr.encode_joint_state(STAMP, JOINT_NAMES, Q, QD) == ref


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00", b"\x00\x00\x00\x00" + bytes(200),
                                  cdr.encode_arm_state(0, Q, QD, A, HAND, HV, TGT, 1, 1, False)[:60]])
def test_malformed_state_is_a_clear_error(data):
    with pytest.raises(cdr.CdrError):
        cdr.decode_arm_state(data)


def test_malformed_commands_are_clear_errors():
    good = cdr.encode_muscle_command(STAMP, rng.random(6), "policy", 1, 2, 3)
    for bad in (good[:30], good[:-2], b"\x00\x01\x00\x00" + bytes(12) + b"\xff\xff\xff\x7f"):
        with pytest.raises(cdr.CdrError):
            cdr.decode_muscle_command(bad)


def test_rclpy_reads_ours_and_we_read_rclpys():
    rclpy_serialization = pytest.importorskip("rclpy.serialization")
    msgs = pytest.importorskip("adaptive_reach.msg")
    from builtin_interfaces.msg import Time

    state = rclpy_serialization.deserialize_message(
        cdr.encode_arm_state(STAMP, Q, QD, A, HAND, HV, TGT, 7, 12, True), msgs.ArmState)
    assert np.array_equal(state.q, Q) and np.array_equal(state.activation, A)
    assert (state.hand.x, state.hand.y, state.target.x, state.target.y) == (HAND[0], HAND[1], TGT[0], TGT[1])
    assert (state.episode_id, state.step, state.in_goal, state.header.frame_id) == (7, 12, True, "world")
    assert state.header.stamp.sec == 5 and state.header.stamp.nanosec == 123

    cmd = msgs.MuscleCommand()
    cmd.header.stamp = Time(sec=5, nanosec=123)
    cmd.excitation = list(A)
    cmd.controller, cmd.policy_version, cmd.episode_id, cmd.step = "policy", 3, 9, 44
    c = cdr.decode_muscle_command(rclpy_serialization.serialize_message(cmd))
    assert np.array_equal(c.excitation, A) and (c.controller, c.policy_version, c.episode_id, c.step) == \
        ("policy", 3, 9, 44)
    back = rclpy_serialization.deserialize_message(cdr.encode_muscle_command(STAMP, A, "nops", 1, 2, 3),
                                                   msgs.MuscleCommand)
    assert list(back.excitation) == list(A) and back.controller == "nops" and back.step == 3


@pytest.mark.parametrize("frame", ["", "world", "abc", "abcdefgh"])
def test_template_encoders_match_rosbags_for_every_layout_and_repeated_use(frame):
    """JointState and MuscleCommand are copied from a template per layout (strings, lengths): every
    layout and every reuse of one must give rosbags' bytes (stamps, numbers and counters change)."""
    for names, n in ((JOINT_NAMES, 2), (("a",), 1), (("shoulder", "elbow", "x"), 3)):
        for k in range(3):
            pos, vel = rng.normal(size=n), rng.normal(size=n)
            stamp = STAMP + k * 1_000_000_007
            st = typestore()
            t = st.types
            header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
                sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000), frame_id=frame)
            ref = bytes(st.serialize_cdr(t["sensor_msgs/msg/JointState"](
                header=header, name=list(names), position=pos, velocity=vel, effort=np.zeros(0)),
                "sensor_msgs/msg/JointState"))
            assert cdr.encode_joint_state(stamp, names, pos, vel, frame) == ref
            assert cdr._encode_joint_state_generic(stamp, names, pos, vel, frame) == ref
    for controller in ("policy", "nops", "", "x" * 13):
        for n in (1, 6, 7):
            for k in range(3):
                u = rng.random(n)
                stamp = STAMP + k * 999_999_999
                ref = cdr._encode_muscle_command_generic(stamp, u, controller, k, 100 + k, 7 * k, frame)
                assert cdr.encode_muscle_command(stamp, u, controller, k, 100 + k, 7 * k, frame) == ref
                c = cdr.decode_muscle_command(ref)
                assert np.array_equal(c.excitation, u) and (c.policy_version, c.episode_id, c.step) == \
                    (k, 100 + k, 7 * k) and c.controller == controller and c.stamp_ns == stamp
