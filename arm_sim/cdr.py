"""CDR (little-endian XCDR1, what ROS 2 puts on the wire and in bags) of the control loop's messages.

No ROS and no rosbags here: struct and numpy only.  Why: at every control step the simulator publishes
an ArmState and records it with a JointState and the applied MuscleCommand, and the controller reads
that state and publishes a command.  Building a typed rclpy message costs ~80 us (ArmState, numpy to
array fields, nested Points), rclpy's deserialisation ~23 us, and the rosbags serialiser ~45 us for a
state and its JointState; these encoders take a few us and give the same bytes (test/test_cdr.py checks
them byte for byte against rclpy and rosbags), so the nodes publish and take raw CDR on the hot path
(`publisher.publish(bytes)`, `create_subscription(..., raw=True)`) and the recorder writes the bytes
as they are.  Other subscribers see ordinary typed messages: the wire format is the same.

Layouts follow the .msg files (msg/ArmState.msg, msg/MuscleCommand.msg, sensor_msgs/JointState):
alignment of each primitive to its size, counted from the end of the 4-byte encapsulation header; a
string is a uint32 length (with its NUL) then the bytes and the NUL; a sequence a uint32 count then the
elements; fixed arrays have no count.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import NamedTuple

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"        # CDR_LE, no options
_U32 = struct.Struct("<I")
_TAIL = struct.Struct("<IIB")               # ArmState: episode_id, step, in_goal
_CMD_TAIL = struct.Struct("<III")           # MuscleCommand: policy_version, episode_id, step
N_STATE_DOUBLES = 2 + 2 + 6 + 3 + 3 + 3    # q, qd, activation, hand, hand_velocity, target


class CdrError(ValueError):
    """Bytes that are not a well-formed message of the expected type."""


def _pad(offset: int, size: int) -> int:
    return (-offset) % size


def _string(body: bytearray, text: bytes) -> None:
    body += _pad(len(body), 4) * b"\x00"
    body += _U32.pack(len(text) + 1)
    body += text
    body += b"\x00"


def _doubles(body: bytearray, values: np.ndarray, sequence: bool) -> None:
    if sequence:
        body += _pad(len(body), 4) * b"\x00"
        body += _U32.pack(values.size)
        if not values.size:
            return
    body += _pad(len(body), 8) * b"\x00"
    body += np.ascontiguousarray(values, dtype="<f8").tobytes()


def _header(body: bytearray, stamp_ns: int, frame: bytes) -> None:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    body += struct.pack("<iI", sec, nanosec)
    _string(body, frame)


@lru_cache(maxsize=8)
def _state_offsets(frame_len: int) -> tuple[int, int]:
    """(offset of the 19 doubles, offset of episode_id) in an ArmState body with that frame_id."""
    end = 8 + 4 + frame_len + 1
    doubles = end + _pad(end, 8)
    return doubles, doubles + 8 * N_STATE_DOUBLES


# Fixed layouts: a JointState or MuscleCommand whose strings and sequence lengths are given has every
# field at a fixed offset, so their encoders copy a template made once (by the generic builders, the
# reference) and write the stamp and numbers into it: ~1.5x faster than building the body field by
# field (the recorder encodes both at every step).  (ArmState's numbers are most of its cost already.)
_STAMP = struct.Struct("<iI")


def _stamp(stamp_ns: int) -> tuple[int, int]:
    return divmod(int(stamp_ns), 1_000_000_000)


def encode_arm_state(stamp_ns: int, q, qd, activation, hand, hand_velocity, target, episode_id: int,
                     step: int, in_goal: bool, frame_id: str = "world") -> bytes:
    """adaptive_reach/msg/ArmState (hand, hand_velocity, target: x, y with z = 0)."""
    body = bytearray()
    frame = frame_id.encode()
    _header(body, stamp_ns, frame)
    start, _ = _state_offsets(len(frame))
    body += (start - len(body)) * b"\x00"
    v = np.zeros(N_STATE_DOUBLES)
    v[0:2], v[2:4], v[4:10] = q, qd, activation
    v[10:12], v[13:15], v[16:18] = hand, hand_velocity, target
    body += v.astype("<f8", copy=False).tobytes()
    body += _TAIL.pack(int(episode_id), int(step), 1 if in_goal else 0)
    return ENCAPSULATION + bytes(body)


def decode_arm_state(data: bytes) -> dict:
    """An ArmState's CDR as the dict of arm_sim.convert.state_arrays (plus 'stamp_ns')."""
    try:
        if data[:4] != ENCAPSULATION:
            raise CdrError(f"not little-endian CDR (encapsulation {bytes(data[:4]).hex()})")
        body = memoryview(data)[4:]
        sec, nanosec, frame_len = struct.unpack_from("<iII", body, 0)
        if not 1 <= frame_len <= 256:
            raise CdrError(f"frame_id length {frame_len}")
        start, tail = _state_offsets(frame_len - 1)
        v = np.frombuffer(body, dtype="<f8", count=N_STATE_DOUBLES, offset=start).astype(float)
        episode_id, step, in_goal = _TAIL.unpack_from(body, tail)
    except (struct.error, ValueError) as exc:
        if isinstance(exc, CdrError):
            raise
        raise CdrError(f"truncated ArmState ({len(data)} bytes): {exc}") from None
    return {"q": v[0:2], "qd": v[2:4], "a": v[4:10], "hand": v[10:12], "hand_velocity": v[13:15],
            "target": v[16:18], "step": step, "episode_id": episode_id, "in_goal": bool(in_goal),
            "stamp_ns": sec * 1_000_000_000 + nanosec}


def encode_joint_state(stamp_ns: int, names: tuple, position, velocity, frame_id: str = "") -> bytes:
    """sensor_msgs/msg/JointState with no effort."""
    position = np.asarray(position, dtype=float).reshape(-1)
    velocity = np.asarray(velocity, dtype=float).reshape(-1)
    if not position.size or not velocity.size:
        return _encode_joint_state_generic(stamp_ns, names, position, velocity, frame_id)
    template, pos, vel = _joint_state_layout(tuple(names), frame_id, position.size, velocity.size)
    buf = bytearray(template)
    _STAMP.pack_into(buf, 4, *_stamp(stamp_ns))
    buf[pos:pos + 8 * position.size] = position.astype("<f8", copy=False).tobytes()
    buf[vel:vel + 8 * velocity.size] = velocity.astype("<f8", copy=False).tobytes()
    return bytes(buf)


@lru_cache(maxsize=16)
def _joint_state_layout(names: tuple, frame_id: str, n_pos: int, n_vel: int) -> tuple[bytes, int, int]:
    """(template, offset of the positions, of the velocities) in the whole message."""
    body = bytearray()
    _header(body, 0, frame_id.encode())
    body += _pad(len(body), 4) * b"\x00"
    body += _U32.pack(len(names))
    for n in names:
        _string(body, n.encode())
    _doubles(body, np.zeros(n_pos), sequence=True)
    pos = len(body) - 8 * n_pos
    _doubles(body, np.zeros(n_vel), sequence=True)
    vel = len(body) - 8 * n_vel
    _doubles(body, np.zeros(0), sequence=True)
    return ENCAPSULATION + bytes(body), 4 + pos, 4 + vel


def _encode_joint_state_generic(stamp_ns: int, names: tuple, position, velocity, frame_id: str = "") -> bytes:
    """encode_joint_state built field by field (the reference of the template)."""
    body = bytearray()
    _header(body, stamp_ns, frame_id.encode())
    body += _pad(len(body), 4) * b"\x00"
    body += _U32.pack(len(names))
    for n in names:
        _string(body, n.encode())
    _doubles(body, np.asarray(position, dtype=float), sequence=True)
    _doubles(body, np.asarray(velocity, dtype=float), sequence=True)
    _doubles(body, np.zeros(0), sequence=True)
    return ENCAPSULATION + bytes(body)


class Command(NamedTuple):
    """A decoded MuscleCommand."""

    stamp_ns: int
    excitation: np.ndarray
    controller: str
    policy_version: int
    episode_id: int
    step: int


def encode_muscle_command(stamp_ns: int, excitation, controller: str, policy_version: int = 0,
                          episode_id: int = 0, step: int = 0, frame_id: str = "") -> bytes:
    """adaptive_reach/msg/MuscleCommand."""
    u = np.asarray(excitation, dtype=float).reshape(-1)
    if not u.size:
        return _encode_muscle_command_generic(stamp_ns, u, controller, policy_version, episode_id, step,
                                              frame_id)
    template, off, tail = _muscle_command_layout(frame_id, u.size, controller)
    buf = bytearray(template)
    _STAMP.pack_into(buf, 4, *_stamp(stamp_ns))
    buf[off:off + 8 * u.size] = u.astype("<f8", copy=False).tobytes()
    _CMD_TAIL.pack_into(buf, tail, int(policy_version), int(episode_id), int(step))
    return bytes(buf)


@lru_cache(maxsize=64)
def _muscle_command_layout(frame_id: str, n: int, controller: str) -> tuple[bytes, int, int]:
    """(template, offset of the excitations, of the tail) in the whole message."""
    template = _encode_muscle_command_generic(0, np.zeros(n), controller, 0, 0, 0, frame_id)
    body = bytearray()
    _header(body, 0, frame_id.encode())
    _doubles(body, np.zeros(n), sequence=True)
    return template, 4 + len(body) - 8 * n, len(template) - _CMD_TAIL.size


def _encode_muscle_command_generic(stamp_ns: int, excitation, controller: str, policy_version: int = 0,
                                   episode_id: int = 0, step: int = 0, frame_id: str = "") -> bytes:
    """encode_muscle_command built field by field (the reference of the template)."""
    body = bytearray()
    _header(body, stamp_ns, frame_id.encode())
    _doubles(body, np.asarray(excitation, dtype=float).reshape(-1), sequence=True)
    _string(body, controller.encode())
    body += _pad(len(body), 4) * b"\x00"
    body += _CMD_TAIL.pack(int(policy_version), int(episode_id), int(step))
    return ENCAPSULATION + bytes(body)


def decode_muscle_command(data: bytes, max_excitations: int = 64) -> Command:
    """A MuscleCommand's CDR; CdrError if malformed (a count or length running past the end)."""
    try:
        if data[:4] != ENCAPSULATION:
            raise CdrError(f"not little-endian CDR (encapsulation {bytes(data[:4]).hex()})")
        body = memoryview(data)[4:]
        sec, nanosec, frame_len = struct.unpack_from("<iII", body, 0)
        off = 12 + frame_len
        off += _pad(off, 4)
        (n,) = _U32.unpack_from(body, off)
        off += 4
        if n > max_excitations:
            raise CdrError(f"{n} excitations")
        if n:
            off += _pad(off, 8)
        if off + 8 * n > len(body):
            raise CdrError("excitation runs past the end")
        u = np.frombuffer(body, dtype="<f8", count=n, offset=off).astype(float)
        off += 8 * n
        off += _pad(off, 4)
        (clen,) = _U32.unpack_from(body, off)
        if not 1 <= clen <= len(body) - off - 4:
            raise CdrError(f"controller length {clen}")
        controller = bytes(body[off + 4:off + 3 + clen]).decode("utf-8", "replace")
        off += 4 + clen
        off += _pad(off, 4)
        version, episode_id, step = _CMD_TAIL.unpack_from(body, off)
    except (struct.error, ValueError) as exc:
        if isinstance(exc, CdrError):
            raise
        raise CdrError(f"truncated MuscleCommand ({len(data)} bytes): {exc}") from None
    return Command(sec * 1_000_000_000 + nanosec, u, controller, version, episode_id, step)
