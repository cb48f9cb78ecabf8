"""Episode bags: one reader/writer for the simulator node, demonstrations and training.

An episode bag is a rosbag2 (v9) MCAP folder, zstd chunks with their CRCs, written from CDR bytes
with the `mcap` library's Writer, readable by rosbags, `ros2 bag` (apt Jazzy) and Foxglove.
Topics, in time order:

    /arm/episode_info    std_msgs/String (JSON)       first message: format, parameters, who drives
    /arm/state           adaptive_reach/ArmState      K + 1 states (step 0 = the start)
    /joint_states        sensor_msgs/JointState       the same states for standard tools
    /arm/command         adaptive_reach/MuscleCommand K commands as applied
    /arm/label           adaptive_reach/MuscleCommand optional: a planner's command at each state
    /arm/episode_result  adaptive_reach/EpisodeResult last message (absent if the episode was cut)

The parameters are also in metadata.yaml's custom_data.  Because the info message comes first and
chunks are flushed while recording, a process killed mid-episode leaves a folder whose complete
chunks `read_episodes` still reads (the episode then has no result) and that `repair_bag` rewrites
whole.  Shapes: K control steps; q, qd, hand, hand_velocity (K+1, 2); a (K+1, 6); u, labels (K, 6);
t (K+1,) s.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter

from . import cdr
from .interfaces import typestore
from .params import JOINT_NAMES, ArmParams

BAG_FORMAT = "adaptive_reach.episode"
BAG_FORMAT_VERSION = 1
TOPICS = {
    "/arm/episode_info": "std_msgs/msg/String",
    "/arm/state": "adaptive_reach/msg/ArmState",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/arm/command": "adaptive_reach/msg/MuscleCommand",
    "/arm/label": "adaptive_reach/msg/MuscleCommand",
    "/arm/episode_result": "adaptive_reach/msg/EpisodeResult",
}
#: Deterministic clock origin of offline episodes (ns): 2011-07-12, the GECCO 2011 paper's
#: conference.
OFFLINE_EPOCH_NS = 1_310_428_800 * 1_000_000_000


# -------------------------------------------------------------------------------------------------
# metadata.yaml without ruamel
# -------------------------------------------------------------------------------------------------
_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_./-]*")
_YAML_WORDS = {"true", "false", "yes", "no", "on", "off", "null", "y", "n", "~"}


def _scalar(v) -> str:
    return _scalar_str(v) if type(v) is str else _scalar_text(v)


# 64 holds the few dozen strings every bag repeats; each bag's own file name and info JSON, seen
# once, would otherwise fill a larger cache (4,096 entries: ~5.5 MB in a long-running recorder).
@lru_cache(maxsize=64)
def _scalar_str(v: str) -> str:
    """_scalar_text of a string, cached: a bag's metadata.yaml repeats the same names, types and
    QoS values in every bag.  (Strings only: numbers such as 0.0 and -0.0 are equal keys with
    different texts.)"""
    return _scalar_text(v)


def _scalar_text(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    text = str(v)
    if _PLAIN.fullmatch(text) and text.lower() not in _YAML_WORDS:
        return text
    return json.dumps(text)          # a JSON string is a YAML double-quoted scalar


def _inline(v) -> str:
    if isinstance(v, dict):
        return "{}"
    if isinstance(v, list):
        return "[]"
    return _scalar(v)


def yaml_block(data, indent: int = 0) -> str:
    """Block-style YAML of dicts, lists, strings, numbers, booleans and None (what rosbag2 metadata
    holds): strings plain where YAML reads them back as the same string, else double-quoted."""
    pad = " " * indent
    out = []
    if isinstance(data, dict) and data:
        for k, v in data.items():
            if isinstance(v, (dict, list)) and v:
                out.append(f"{pad}{_scalar(k)}:\n{yaml_block(v, indent + 2)}")
            else:
                out.append(f"{pad}{_scalar(k)}: {_inline(v)}\n")
    elif isinstance(data, list) and data:
        for v in data:
            if isinstance(v, (dict, list)) and v:
                # the first line goes after the dash
                out.append(f"{pad}- {yaml_block(v, indent + 2)[indent + 2:]}")
            else:
                out.append(f"{pad}- {_inline(v)}\n")
    else:
        out.append(pad + _inline(data) + "\n")
    return "".join(out)


class BagError(ValueError):
    """A bag that cannot be read: corrupt, foreign, or from a newer format version."""


@dataclass
class EpisodeSummary:
    """The EpisodeResult of one episode."""

    target: np.ndarray
    cost: float
    effort: float
    duration: float
    reached: bool
    steps: int
    final_distance: float
    controller: str = ""
    policy_version: int = 0
    episode_id: int = 0
    missed_deadlines: int = 0
    bag_path: str = ""
    outcome: str = ""

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["target"] = [float(v) for v in self.target]
        return d


@dataclass
class Episode:
    """One recorded episode (arrays as in the module docstring)."""

    episode_id: int
    target: np.ndarray
    controller: str
    policy_version: int
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    a: np.ndarray
    hand: np.ndarray
    hand_velocity: np.ndarray
    u: np.ndarray
    labels: Optional[np.ndarray] = None
    labeller: str = ""
    result: Optional[EpisodeSummary] = None
    info: dict = field(default_factory=dict)
    path: str = ""
    #: why the recording is not whole (a damaged chunk dropped, states missing inside); "" if it is
    damage: str = ""

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def complete(self) -> bool:
        """True when the episode's result was recorded."""
        return self.result is not None

    def params(self) -> Optional[ArmParams]:
        """The plant parameters the episode was recorded with, if stored."""
        d = self.info.get("params")
        return ArmParams.from_dict(d) if d else None


# -------------------------------------------------------------------------------------------------
# Writing
# -------------------------------------------------------------------------------------------------
def _point(store, xy, z: float = 0.0):
    return store.types["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=float(z))


@lru_cache(maxsize=None)
def _definition(msgtype: str) -> tuple[str, str]:
    """(ros2msg definition, RIHS01 hash) of a message type, generated once per process rather
    than for every connection of every bag."""
    store = typestore()
    return store.generate_msgdef(msgtype, ros_version=2)[0], store.hash_rihs01(msgtype)


#: The chunk size at which the writer closes a chunk by itself (as rosbag2 and rosbags do).
CHUNK_BYTES = 1 << 20
#: The writers close a chunk once it holds CHUNK_BYTES; a chunk declaring more than this
#: (uncompressed) is damaged, and is refused before anything is allocated for it.
MAX_CHUNK_BYTES = 1 << 26
#: rosbag2's metadata version written to metadata.yaml (Jazzy's).
ROSBAG2_VERSION = 9
#: The MCAP header's library field: who wrote the file.
WRITER_LIBRARY = f"adaptive_reach episode bags {BAG_FORMAT_VERSION}; {LIBRARY_IDENTIFIER}"


class Rosbag2McapWriter:
    """A rosbag2 folder holding one MCAP file (the "ros2" profile), written with the `mcap`
    library's public Writer, and its metadata.yaml: what `ros2 bag` and rosbags' Writer write for
    the same messages (test/test_bags.py reads both with rosbags' AnyReader and compares them).

    Every chunk carries the CRC-32 of its uncompressed bytes, so a reader can tell a damaged chunk
    from a good one.  flush() closes the pending chunk and hands it to the OS: a process killed
    after it leaves a file whose chunks up to there read back (read_bag_file, repair_bag).
    path: the bag folder, which must not exist.  compress: zstd chunks (else uncompressed).
    name: the MCAP file's name without .mcap (default: the folder's, as rosbag2 names it).
    custom_data: metadata.yaml's custom_data (string values), set before close().
    """

    def __init__(self, path: str | os.PathLike, compress: bool = True, name: str = ""):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.mkdir()                    # FileExistsError: bags are never overwritten
        self.file = self.path / f"{name or self.path.name}.mcap"
        self._fh = open(self.file, "xb")
        compression = CompressionType.ZSTD if compress else CompressionType.NONE
        self._mcap = McapWriter(self._fh, chunk_size=CHUNK_BYTES, compression=compression,
                                enable_crcs=True)
        self._mcap.start(profile="ros2", library=WRITER_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._topics: list[tuple[str, str, str, int]] = []   # (topic, msgtype, RIHS01, channel)
        self._counts: dict[int, int] = {}
        self._start, self._end = 2**63 - 1, 0
        self.custom_data: dict[str, str] = {}
        self._closed = False

    def add_connection(self, topic: str, msgtype: str) -> int:
        """Register a topic of a type the typestore knows; returns its channel id."""
        msgdef, rihs01 = _definition(msgtype)
        schema_id = self._schemas.get(msgtype)
        if schema_id is None:
            schema_id = self._mcap.register_schema(msgtype, "ros2msg", msgdef.encode())
            self._schemas[msgtype] = schema_id
        # No QoS is recorded: rosbag2 then writes "[]" (an empty list of offered profiles).
        cid = self._mcap.register_channel(topic, "cdr", schema_id, {"offered_qos_profiles": "[]"})
        self._topics.append((topic, msgtype, rihs01, cid))
        self._counts[cid] = 0
        return cid

    def write(self, channel_id: int, t_ns: int, data: bytes) -> None:
        """One message's CDR bytes, stamped t_ns (log and publish time)."""
        self._mcap.add_message(channel_id, t_ns, data, t_ns)
        self._counts[channel_id] += 1
        if t_ns < self._start:
            self._start = t_ns
        if t_ns > self._end:
            self._end = t_ns

    def flush(self, fsync: bool = False) -> None:
        """Close the pending chunk (if any) and hand the file's bytes to the OS; fsync: to disk."""
        self._mcap.flush()
        if fsync:
            os.fsync(self._fh.fileno())

    def metadata(self) -> dict:
        """The rosbag2_bagfile_information document of metadata.yaml (rosbag2 version 9)."""
        count = sum(self._counts.values())
        duration = max(0, self._end - self._start)
        return {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [self.file.name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": self._start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": [], "type_description_hash": rihs01},
                 "message_count": self._counts[cid]}
                for topic, msgtype, rihs01, cid in self._topics],
            "compression_format": "",       # chunk compression is the storage's, not rosbag2's
            "compression_mode": "",
            "files": [{"path": self.file.name,
                       "starting_time": {"nanoseconds_since_epoch": self._start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": dict(self.custom_data) or None,
            "ros_distro": "jazzy",
        }

    def close(self) -> None:
        """Write the last chunk, the "rosbag2" metadata record, the summary and footer, then
        metadata.yaml (through a temporary file, so it never exists half written)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.flush()
            info = self.metadata()
            self._mcap.add_metadata("rosbag2", {"serialized_metadata": yaml_block(info).strip()})
            self._mcap.finish()
        finally:
            self._fh.close()
        meta = self.path / "metadata.yaml"
        tmp = meta.with_suffix(".yaml.tmp")
        tmp.write_text(yaml_block({"rosbag2_bagfile_information": info}), encoding="utf-8")
        tmp.replace(meta)


class EpisodeBagWriter:
    """Streams one episode into a new rosbag2 MCAP folder.

    Use as a context manager or call close().
    info: JSON-able dict (controller, policy_version, episode_id, target, anything else); params:
    the plant parameters, stored in the info message and in metadata.yaml.
    flush_every: messages per chunk (each flush() closes the pending chunk and hands it to the OS).
    fsync: also os.fsync at every flush (power-loss safety, milliseconds each).  A flushed chunk
    survives a kill of the process without it (the page cache does), so a live recorder passes
    False and syncs once at the end with close(sync=True).
    """

    def __init__(self, path: str | os.PathLike, params: ArmParams, info: dict,
                 flush_every: int = 50, compress: bool = True, fsync: bool = True):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already; bags are never overwritten")
        self._store = typestore()
        self._info = {"format": BAG_FORMAT, "format_version": BAG_FORMAT_VERSION,
                      "params": params.to_dict(), **_jsonable(info)}
        self._writer = Rosbag2McapWriter(self.path, compress=compress)
        self._writer.custom_data["adaptive_reach.format"] = f"{BAG_FORMAT}/{BAG_FORMAT_VERSION}"
        self._writer.custom_data["adaptive_reach.info"] = json.dumps(self._info, sort_keys=True)
        self._conns = {topic: self._writer.add_connection(topic, msgtype)
                       for topic, msgtype in TOPICS.items()}
        self._flush_every = max(1, int(flush_every))
        self.fsync = bool(fsync)
        self._since_flush = 0
        self._closed = False
        self.episode_id = int(info.get("episode_id", 0))
        self.target = np.asarray(info.get("target", (math.nan, math.nan)), dtype=float)
        self._t0 = None

    # -- low level --
    def _write(self, topic: str, t_ns: int, msg) -> None:
        self._write_bytes(topic, t_ns, self._store.serialize_cdr(msg, TOPICS[topic]))

    def _write_bytes(self, topic: str, t_ns: int, data: bytes) -> None:
        """One message's CDR (states and commands: arm_sim.cdr, the same bytes as rosbags'
        serialiser in a tenth of the time; the rest through rosbags)."""
        self._writer.write(self._conns[topic], int(t_ns), data)
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            self.flush()

    @property
    def pending(self) -> int:
        """Messages written since the last flush (lost if the process is killed now)."""
        return self._since_flush

    def flush(self) -> None:
        """Close the pending chunk and hand it to the OS, so a kill of the process loses nothing
        written before; with fsync=True also os.fsync it (survives a power loss)."""
        if self._since_flush:
            self._writer.flush(fsync=self.fsync)
        self._since_flush = 0

    # -- messages --
    def info(self, t_ns: int) -> None:
        """The episode_info message; write it first."""
        self._t0 = int(t_ns)
        text = json.dumps(self._info, sort_keys=True)
        self._write("/arm/episode_info", t_ns, self._store.types["std_msgs/msg/String"](data=text))
        self.flush()

    def state(self, t_ns: int, step: int, q, qd, a, hand, hand_velocity, in_goal: bool,
              data: Optional[bytes] = None) -> None:
        """One ArmState (and the matching JointState).  data: the ArmState's CDR if the caller
        encoded it already (the simulator node records the bytes it publishes: cdr.encode_arm_state
        of these values with this bag's target and episode id), written as given."""
        if data is None:
            data = cdr.encode_arm_state(t_ns, q, qd, a, hand, hand_velocity, self.target,
                                        self.episode_id, step, in_goal)
        self._write_bytes("/arm/state", t_ns, data)
        self._write_bytes("/joint_states", t_ns, cdr.encode_joint_state(t_ns, JOINT_NAMES, q, qd))

    def command(self, t_ns: int, step: int, u, controller: str, policy_version: int = 0,
                topic: str = "/arm/command") -> None:
        """One MuscleCommand as applied (or, with topic='/arm/label', a planner's label)."""
        self._write_bytes(topic, t_ns, cdr.encode_muscle_command(
            t_ns, u, str(controller), policy_version, self.episode_id, step, frame_id="world"))

    def result(self, t_ns: int, summary: EpisodeSummary) -> None:
        """The EpisodeResult; write it last."""
        msg = self._store.types["adaptive_reach/msg/EpisodeResult"](
            target=_point(self._store, summary.target), cost=float(summary.cost),
            effort=float(summary.effort), duration=float(summary.duration),
            reached=bool(summary.reached), steps=int(summary.steps),
            final_distance=float(summary.final_distance), controller=str(summary.controller),
            policy_version=int(summary.policy_version), episode_id=int(summary.episode_id),
            missed_deadlines=int(summary.missed_deadlines), bag_path=str(summary.bag_path),
            outcome=str(summary.outcome))
        self._write("/arm/episode_result", t_ns, msg)

    def close(self, sync: bool = False) -> None:
        """Finish the bag (index, footer, metadata.yaml).  sync: then os.fsync its files and folder
        once, the durability a writer with fsync=False gets at the end."""
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        if sync:
            self.sync()

    def sync(self) -> None:
        """os.fsync the closed bag's files and folder (survives a power loss from here)."""
        for f in [*self.path.glob("*.mcap"), self.path / "metadata.yaml", self.path]:
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_episode(path: str | os.PathLike, params: ArmParams, episode: Episode,
                  t0_ns: Optional[int] = None, extra_info: Optional[dict] = None) -> Path:
    """Write a whole Episode as a bag folder (offline demonstrations, relabelled data); returns
    path.

    Timestamps: t0_ns (default: a deterministic offline clock from the episode id) + episode.t.
    """
    if t0_ns is None:
        t0_ns = OFFLINE_EPOCH_NS + int(episode.episode_id) * 10_000_000_000
    info = {**episode.info, **(extra_info or {}), "controller": episode.controller,
            "policy_version": int(episode.policy_version), "episode_id": int(episode.episode_id),
            "target": [float(v) for v in episode.target]}
    if episode.labeller:
        info["labeller"] = episode.labeller
    info.pop("params", None)
    info.pop("format", None)
    info.pop("format_version", None)
    ts = t0_ns + np.round(np.asarray(episode.t) * 1e9).astype(np.int64)
    from .plant import PlantState
    from .task import in_goal
    goal = in_goal(params, PlantState(episode.q, episode.qd, episode.a),
                   np.broadcast_to(episode.target, (episode.q.shape[0], 2)))
    with EpisodeBagWriter(path, params, info) as w:
        w.info(t0_ns)
        for k in range(episode.q.shape[0]):
            w.state(ts[k], k, episode.q[k], episode.qd[k], episode.a[k], episode.hand[k],
                    episode.hand_velocity[k], goal[k])
            if k < episode.steps:
                w.command(ts[k], k, episode.u[k], episode.controller, episode.policy_version)
                if episode.labels is not None:
                    w.command(ts[k], k, episode.labels[k], episode.labeller or "label",
                              topic="/arm/label")
        if episode.result is not None:
            w.result(ts[-1], episode.result)
    return Path(path)


# -------------------------------------------------------------------------------------------------
# Reading
# -------------------------------------------------------------------------------------------------
@dataclass
class BagContents:
    """What one bag file holds: its episodes, messages per topic, whether it was cut short."""

    path: Path
    episodes: list
    topic_counts: dict
    topic_types: dict
    truncated: bool
    error: str = ""
    raw: list = field(default_factory=list)   # (topic, msgtype, t_ns, cdr bytes) if requested
    damage: list = field(default_factory=list)   # why each dropped chunk or record was dropped


def find_bag_files(path: str | os.PathLike) -> list[Path]:
    """The .mcap files of a bag folder, a bare .mcap file, or a folder of bag folders (sorted)."""
    if not str(path):
        raise FileNotFoundError("no bag path given (the episode was not recorded)")
    path = Path(path)
    try:
        exists = path.exists()
    except OSError as exc:          # a name too long, a path through a file, ...
        raise FileNotFoundError(f"no bag at {str(path)[:200]} ({exc.strerror or exc})") from None
    if not exists:
        raise FileNotFoundError(f"no bag at {str(path)[:200]}")
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: not an MCAP file (expected a .mcap file or a rosbag2 folder)")
        return [path]
    files = _mcap_files_below(path)
    if not files:
        raise BagError(f"{path}: no .mcap files inside (is this a rosbag2 MCAP folder?)")
    return files


_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")          # opcode, record length
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x02


def _one_record(head: bytes, body: bytes, **options) -> list:
    """The records mcap's StreamReader reads from one top-level record held in memory (a chunk:
    the records inside it, its CRC checked when it has one).  Every read is bounded by the
    record's bytes, so a damaged length field cannot make the reader allocate more than the file
    holds."""
    import io
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    stream = io.BytesIO(head + body)
    out = []
    try:
        reader = StreamReader(stream, skip_magic=True, record_size_limit=len(body), **options)
        for rec in reader.records:
            out.append(rec)
    except EndOfFile:
        if stream.tell() < len(head) + len(body):
            raise
    return out


def _chunk_problem(chunk) -> str:
    """Why a chunk cannot be decompressed safely ("" if it can): the size it declares, its
    compression."""
    if chunk.compression not in ("", "zstd", "lz4"):
        return f"unknown compression {chunk.compression[:40]!r}"
    if not 0 <= chunk.uncompressed_size <= MAX_CHUNK_BYTES:
        return (f"declares {chunk.uncompressed_size} bytes uncompressed (at most "
                f"{MAX_CHUNK_BYTES} are read)")
    if chunk.compression == "zstd":
        import zstandard
        try:
            size = zstandard.frame_content_size(chunk.data)
        except zstandard.ZstdError as exc:
            return f"not a zstd frame ({exc})"
        if size >= 0 and size != chunk.uncompressed_size:
            return (f"its zstd frame holds {size} bytes, the chunk declares "
                    f"{chunk.uncompressed_size}")
    elif chunk.compression == "" and len(chunk.data) != chunk.uncompressed_size:
        return f"holds {len(chunk.data)} bytes, declares {chunk.uncompressed_size}"
    return ""


#: How deep below a folder find_bag_files looks (a bag folder, a folder of bag folders, one more
#: level).
BAG_SEARCH_DEPTH = 3


def _mcap_files_below(root: Path) -> list[Path]:
    """The .mcap files at most BAG_SEARCH_DEPTH folders below root, hidden folders skipped
    (sorted): `bag info .` in a checkout or `bag info /` does not walk a whole tree (.venv,
    /usr)."""
    out = []
    base = len(root.parts)
    for folder, dirs, names in os.walk(root):
        depth = len(Path(folder).parts) - base
        dirs[:] = [] if depth >= BAG_SEARCH_DEPTH else [d for d in dirs if not d.startswith(".")]
        out += [Path(folder) / n for n in names if n.endswith(".mcap")]
    return sorted(out)


def _iter_records(fh, size: int):
    """("record", Schema | Channel | Message), ("footer", None), ("damaged", reason) for a chunk or
    a record that is dropped (the reading goes on after it), and ("error", reason) where the
    readable part ends (a cut or a length field that points past the end of the file).

    The top-level records are framed here (opcode, length: the MCAP format) and each is parsed by
    mcap's StreamReader from its own bytes; a chunk's CRC (written by EpisodeBagWriter; 0 in bags
    written before, which are then not checked) is verified before any of its messages is used."""
    from mcap.records import Channel, Chunk, Message, Schema

    pos = len(_MAGIC)
    fh.seek(pos)
    while True:
        head = fh.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            where = f"cut at byte {pos} of {size}"
            yield ("error", f"{where}: no MCAP footer (the writer did not close the file)"
                   if not head else f"{where}, inside a record header")
            return
        opcode, length = _RECORD_HEAD.unpack(head)
        left = size - pos - _RECORD_HEAD.size
        if length > left:
            yield ("error", f"record at byte {pos} (opcode 0x{opcode:02x}) declares {length} "
                   f"bytes, {left} are left: the file is cut or this length is damaged")
            return
        body = fh.read(length)
        pos += _RECORD_HEAD.size + length
        if opcode == _OP_FOOTER:
            yield ("footer", None)
            return
        if opcode not in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK):
            continue                      # indexes, statistics, metadata: rebuilt from the data
        try:
            if opcode == _OP_CHUNK:
                (chunk,) = _one_record(head, body, emit_chunks=True)
                if not isinstance(chunk, Chunk):
                    raise ValueError("not a chunk")
                problem = _chunk_problem(chunk)
                if problem:
                    start = pos - length - _RECORD_HEAD.size
                    yield ("damaged", f"chunk at byte {start} dropped: {problem}")
                    continue
                recs = _one_record(head, body, validate_crcs=True)
            else:
                recs = _one_record(head, body)
        # any decoder error: this record is damaged, the next is read
        except Exception as exc:  # noqa: BLE001
            what = "chunk" if opcode == _OP_CHUNK else "record"
            yield ("damaged", f"{what} at byte {pos - length - _RECORD_HEAD.size} dropped: "
                   f"{type(exc).__name__}: {str(exc)[:200]}")
            continue
        for rec in recs:
            if isinstance(rec, (Schema, Channel, Message)):
                yield ("record", rec)


def read_bag_file(path: str | os.PathLike, keep_raw: bool = False) -> BagContents:
    """Read one .mcap file of episode bags, tolerating a cut tail and damaged chunks.

    A cut or a damage that ends the readable part sets truncated (error: why); a damaged chunk or
    record is dropped, named in `damage`, and the reading goes on after it (truncated is set too:
    the file was not read whole).  The episodes of a file with damage carry it (Episode.damage)."""
    path = Path(path)
    store = typestore()
    schemas, channels = {}, {}
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    msgs: list[tuple[str, int, object]] = []
    raw = []
    pending = []
    damage: list[str] = []
    truncated, error, footer = False, "", False
    size = path.stat().st_size
    with open(path, "rb") as fh:
        if fh.read(len(_MAGIC)) != _MAGIC:
            raise BagError(f"{path}: not an MCAP file (bad magic)")
        for kind, rec in _iter_records(fh, size):
            if kind == "error":
                truncated, error = True, rec
                break
            if kind == "damaged":
                damage.append(rec)
                continue
            if kind == "footer":
                footer = True
                continue
            name = type(rec).__name__
            if name == "Schema":
                schemas.setdefault(rec.id, rec)
            elif name == "Channel":
                channels.setdefault(rec.id, rec)
            else:
                pending.append(rec)
    # Channels are resolved once the whole file is read: the summary section repeats every schema
    # and channel, so messages after a damaged first chunk keep theirs.
    for rec in pending:
        ch = channels.get(rec.channel_id)
        if ch is None:
            continue
        msgtype = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
        counts[ch.topic] = counts.get(ch.topic, 0) + 1
        types[ch.topic] = msgtype
        if keep_raw:
            raw.append((ch.topic, msgtype, rec.log_time, bytes(rec.data)))
        if ch.topic in TOPICS and msgtype == TOPICS[ch.topic]:
            try:
                msg = store.deserialize_cdr(bytes(rec.data), msgtype)
            except Exception as exc:  # noqa: BLE001 - an undecodable message: damage, not a crash
                damage.append(f"{ch.topic} message at {rec.log_time} ns undecodable: "
                              f"{type(exc).__name__}")
                continue
            msgs.append((ch.topic, rec.log_time, msg))
    if not footer and not truncated:
        truncated, error = True, "no MCAP footer (the writer did not close the file)"
    if damage:
        truncated = True
        error = error or damage[0]
    episodes = _assemble(msgs, path)
    for e in episodes:
        reasons = damage + ([e.damage] if e.damage else [])
        if reasons:
            more = f" (and {len(reasons) - 3} more)" if len(reasons) > 3 else ""
            e.damage = "; ".join(reasons[:3]) + more
    return BagContents(path=path, episodes=episodes, topic_counts=counts, topic_types=types,
                       truncated=truncated, error=error, raw=raw, damage=damage)


def _step_gap(steps) -> str:
    """Why an episode's recorded state steps (sorted) are not 0, 1, ... whole, or ""."""
    if not steps or steps == list(range(len(steps))):
        return ""
    missing = sorted(set(range(int(steps[-1]) + 1)) - set(steps))
    if missing:
        more = " ..." if len(missing) > 5 else ""
        return f"states missing inside the episode (steps {missing[:5]}{more})"
    return "states recorded twice or not from step 0"


def _assemble(msgs, path: Path) -> list[Episode]:
    """Group decoded messages into Episodes (by episode id, in time order)."""
    infos, states, cmds, labels, results = {}, {}, {}, {}, {}
    current = None
    for topic, t_ns, m in msgs:
        if topic == "/arm/episode_info":
            try:
                info = json.loads(m.data)
            except json.JSONDecodeError as exc:
                raise BagError(f"{path}: episode_info is not JSON ({exc})") from None
            if info.get("format") != BAG_FORMAT:
                raise BagError(f"{path}: not an adaptive_reach episode bag "
                               f"(format {info.get('format')!r})")
            version = info.get("format_version")
            if not isinstance(version, int) or version > BAG_FORMAT_VERSION:
                raise BagError(f"{path}: episode bag format version {version!r} is newer than "
                               f"this software reads ({BAG_FORMAT_VERSION}); update "
                               "adaptive_reach")
            current = int(info.get("episode_id", 0))
            infos[current] = (t_ns, info)
        elif topic == "/arm/state":
            states.setdefault(m.episode_id, []).append((t_ns, m))
        elif topic == "/arm/command":
            cmds.setdefault(m.episode_id, []).append(m)
        elif topic == "/arm/label":
            labels.setdefault(m.episode_id, []).append(m)
        elif topic == "/arm/episode_result":
            results[m.episode_id] = m
    episodes = []
    for eid in sorted(set(infos) | set(states)):
        t0, info = infos.get(eid, (None, {}))
        st = states.get(eid, [])
        if not st:
            # Cut before its first state was flushed: the episode is known, with nothing recorded.
            target = np.asarray(info.get("target", [math.nan, math.nan]), dtype=float)
            e2, e6 = np.zeros((0, 2)), np.zeros((0, 6))
            episodes.append(Episode(
                episode_id=eid, target=target, controller=info.get("controller", ""),
                policy_version=int(info.get("policy_version", 0)), t=np.zeros(0), q=e2, qd=e2,
                a=e6, hand=e2, hand_velocity=e2, u=e6, info=info, path=str(path)))
            continue
        st.sort(key=lambda x: x[1].step)
        gap = _step_gap([int(m.step) for _, m in st])
        q = np.array([m.q for _, m in st], dtype=float)
        qd = np.array([m.qd for _, m in st], dtype=float)
        a = np.array([m.activation for _, m in st], dtype=float)
        hand = np.array([[m.hand.x, m.hand.y] for _, m in st], dtype=float)
        hv = np.array([[m.hand_velocity.x, m.hand_velocity.y] for _, m in st], dtype=float)
        t = np.array([(ts - st[0][0]) * 1e-9 for ts, _ in st])
        c = sorted(cmds.get(eid, []), key=lambda m: m.step)
        n_states = len(st)
        lab = sorted(labels.get(eid, []), key=lambda m: m.step)
        # A relabelled episode pairs every (visited) state with a label; a trajectory's last state
        # has no command, and a cut recording can hold a command without its resulting state:
        # whole steps only.
        last = n_states if lab else n_states - 1
        c = [m for m in c if m.step < last]
        u = np.array([np.asarray(m.excitation, dtype=float) for m in c]).reshape(-1, 6)
        k = min(u.shape[0], last)
        lab_u = None
        labeller = info.get("labeller", "")
        if lab:
            lab_u = np.array([np.asarray(m.excitation, dtype=float) for m in lab]).reshape(-1, 6)
            k = min(k, lab_u.shape[0])
            lab_u = lab_u[:k]
            labeller = labeller or lab[0].controller
        res = results.get(eid)
        summary = None
        if res is not None:
            summary = EpisodeSummary(
                target=np.array([res.target.x, res.target.y]), cost=res.cost, effort=res.effort,
                duration=res.duration, reached=bool(res.reached), steps=int(res.steps),
                final_distance=res.final_distance, controller=res.controller,
                policy_version=int(res.policy_version), episode_id=int(res.episode_id),
                missed_deadlines=int(res.missed_deadlines), bag_path=res.bag_path,
                outcome=res.outcome)
        first = st[0][1].target
        target = np.asarray(info.get("target", [first.x, first.y]), dtype=float)
        controller = info.get("controller", c[0].controller if c else "")
        episodes.append(Episode(
            episode_id=eid, target=target, controller=controller,
            policy_version=int(info.get("policy_version", 0)), t=t[:k + 1], q=q[:k + 1],
            qd=qd[:k + 1],
            a=a[:k + 1], hand=hand[:k + 1], hand_velocity=hv[:k + 1], u=u[:k], labels=lab_u,
            labeller=labeller, result=summary, info=info, path=str(path), damage=gap))
    return episodes


def read_episodes(path: str | os.PathLike, complete_only: bool = False,
                  allow_damaged: bool = True) -> list[Episode]:
    """All episodes of a bag folder, a .mcap file or a directory of bag folders, in path order.

    Cut recordings give their whole steps (result None); complete_only=True keeps finished
    episodes.
    A damaged chunk is dropped with its reason in Episode.damage; allow_damaged=False refuses such
    an episode instead (BagError naming the bag and the damage: training must not learn from it).
    Raises BagError for corrupt or foreign files and bags of a newer format version.
    """
    out = []
    for f in find_bag_files(path):
        contents = read_bag_file(f)
        for e in contents.episodes:
            if complete_only and not e.complete:
                continue
            if e.damage and not allow_damaged:
                raise BagError(f"{f}: episode {e.episode_id} is damaged ({e.damage}); "
                               "`adaptive-reach bag repair` keeps its readable part, or remove "
                               "the bag")
            out.append(e)
    return out


def bag_info(path: str | os.PathLike) -> str:
    """A human-readable listing of a bag's files, topics and episodes."""
    lines = []
    for f in find_bag_files(path):
        c = read_bag_file(f)
        size = f.stat().st_size
        if c.damage:
            state = f"DAMAGED: {len(c.damage)} part(s) dropped"
        elif c.truncated:
            state = "cut short: " + c.error
        else:
            state = "complete"
        lines.append(f"{f}  ({size / 1024:.1f} KiB, {state})")
        for d in c.damage[:10]:
            lines.append(f"  damaged: {d}")
        if len(c.damage) > 10:
            lines.append(f"  damaged: ... {len(c.damage) - 10} more")
        if c.damage and c.error and c.error not in c.damage:
            lines.append(f"  cut short: {c.error}")
        for topic in sorted(c.topic_counts):
            kind = c.topic_types.get(topic, "")
            lines.append(f"  {topic:<22} {kind:<36} {c.topic_counts[topic]:>6} msgs")
        for e in c.episodes:
            head = f"  episode {e.episode_id}: target ({e.target[0]:+.3f}, {e.target[1]:+.3f}) "
            who = e.controller or "?"
            if e.result is not None:
                r = e.result
                how = "reached" if r.reached else r.outcome or "not reached"
                lines.append(f"{head}controller {who} v{e.policy_version}  J={r.cost:+.5f} {how} "
                             f"in {r.duration:.2f} s, effort {r.effort:.3g}")
            else:
                lines.append(f"{head}controller {who}  {e.steps} steps recorded, no result "
                             f"(recording was cut)")
            if e.damage:
                lines.append(f"    damaged: {e.damage}")
    return "\n".join(lines)


def _file_state(c: BagContents) -> str:
    if c.damage:
        return "DAMAGED"
    return "cut short" if c.truncated else "complete"


def _episode_line(e: Episode) -> str:
    r = e.result
    if r is None and e.labels is not None:        # relabelled states: recorded without a result
        return f"{e.controller or '?'} {len(e.labels)} states labelled by {e.labeller or '?'}"
    if r is None:
        return f"{e.controller or '?'} {e.steps} steps, no result (cut)"
    how = "reached" if r.reached else r.outcome or "not reached"
    return f"{e.controller or '?'} J={r.cost:+.5f} {how} in {r.duration:.2f} s"


def bag_summary(path: str | os.PathLike, limit: int = 10) -> str:
    """bag_info's summary of a folder of bags: totals first (files, size, complete / cut / damaged,
    episodes, controllers, reached, J and durations, messages per topic), then every file that is
    cut or damaged, then one line for each of the first `limit` files.  One bag file: its whole
    bag_info listing."""
    files = find_bag_files(path)
    if len(files) == 1:
        return bag_info(path)
    contents = [read_bag_file(f) for f in files]
    states = [_file_state(c) for c in contents]
    size = sum(f.stat().st_size for f in files)
    episodes = [e for c in contents for e in c.episodes]
    done = [e for e in episodes if e.result is not None]
    controllers: dict[str, int] = {}
    for e in episodes:
        controllers[e.controller or "?"] = controllers.get(e.controller or "?", 0) + 1
    topics: dict[str, int] = {}
    for c in contents:
        for t, n in c.topic_counts.items():
            topics[t] = topics.get(t, 0) + n
    lines = [f"{path}: {len(files)} bag files, {size / 2**20:.1f} MiB; "
             f"{states.count('complete')} complete, {states.count('cut short')} cut short, "
             f"{states.count('DAMAGED')} damaged",
             f"  episodes: {len(episodes)}, {len(done)} with a result, "
             f"{sum(e.result.reached for e in done)} reached, "
             f"{sum(len(e.labels) for e in episodes if e.labels is not None):,} labelled states; "
             "controllers: " + ", ".join(f"{k} ({n})" for k, n in sorted(controllers.items()))]
    if done:
        J = np.array([e.result.cost for e in done])
        d = np.array([e.result.duration for e in done])
        lines.append(f"  J: mean {J.mean():+.5f}, min {J.min():+.5f}, max {J.max():+.5f}; "
                     f"duration: mean {d.mean():.2f} s, max {d.max():.2f} s")
    lines.append("  messages: " + ", ".join(f"{t} {n:,}" for t, n in sorted(topics.items())))
    bad = [(f, c, st) for f, c, st in zip(files, contents, states) if st != "complete"]
    for f, c, st in bad:
        lines.append(f"  {st}: {f} ({(c.damage[0] if c.damage else c.error)[:160]})")
    shown = files[:max(0, int(limit))]
    if shown:
        lines.append(f"{'first ' + str(len(shown)) + ' of ' if len(shown) < len(files) else ''}"
                     f"{len(files)} bag files (--verbose: every file, topic and episode):")
    for f, c, st in zip(shown, contents, states):
        eps = "; ".join(f"episode {e.episode_id}: {_episode_line(e)}" for e in c.episodes[:2])
        more = f" (+{len(c.episodes) - 2} more)" if len(c.episodes) > 2 else ""
        lines.append(f"  {f.parent.name if f.parent != Path(path) else f.name}  {st}  {eps}{more}")
    return "\n".join(lines)


def repair_bag(path: str | os.PathLike, out: Optional[str | os.PathLike] = None) -> Path:
    """Rewrite a cut, index-less or damaged bag as a complete rosbag2 folder holding every readable
    message (a damaged chunk's messages are lost; everything else is kept).

    path: the bag folder (or its .mcap).  out: where to write (default: replace path in place, the
    original folder kept as <name>.orig; a repair of a folder repaired before keeps that first
    original and moves the folder it replaces to <name>.orig.2, .3, ...: nothing is deleted).
    Returns the repaired folder.
    """
    path = Path(path)
    folder = path.parent if path.is_file() else path
    files = find_bag_files(path)
    contents = [read_bag_file(f, keep_raw=True) for f in files]
    info_json = None
    for c in contents:
        for topic, _, _, data in c.raw:
            if topic == "/arm/episode_info":
                info_json = typestore().deserialize_cdr(data, TOPICS[topic]).data
                break
    in_place = out is None
    target = Path(out) if out is not None else folder.with_name(folder.name + ".repairing")
    if target.exists():
        raise FileExistsError(f"{target} exists already")
    store = typestore()
    # In place, the file gets the folder's final name (the temporary folder is renamed to it).
    writer = Rosbag2McapWriter(target, compress=True, name=folder.name if in_place else "")
    if info_json:
        writer.custom_data["adaptive_reach.info"] = info_json
        writer.custom_data["adaptive_reach.format"] = f"{BAG_FORMAT}/{BAG_FORMAT_VERSION}"
    conns = {}
    try:
        for c in contents:
            for topic, msgtype, t_ns, data in c.raw:
                if topic not in conns:
                    # A channel whose schema was lost or is foreign to the typestore: nothing to
                    # write it with.
                    known = msgtype in store.types
                    conns[topic] = writer.add_connection(topic, msgtype) if known else None
                if conns[topic] is not None:
                    writer.write(conns[topic], t_ns, data)
    finally:
        writer.close()
    if in_place:
        final = folder
        backup = folder.with_name(folder.name + ".orig")
        n = 2
        while backup.exists():
            backup = folder.with_name(f"{folder.name}.orig.{n}")
            n += 1
        folder.rename(backup)
        target.rename(final)
        return final
    return target


def episodes_from_rollout(p: ArmParams, res, controller: str, policy_version: int = 0,
                          first_id: int = 1, info: Optional[dict] = None) -> list[Episode]:
    """Episodes (with results) from a recorded arm_sim.task.RolloutResult (rollout(...,
    record=True))."""
    from .plant import hand_velocity

    if res.trajectories is None:
        raise ValueError("the rollout was not recorded (call rollout(..., record=True))")
    out = []
    for b in range(res.J.shape[0]):
        n = int(res.steps[b])
        tr = res.trajectories.episode(b, n)
        eid = first_id + b
        summary = EpisodeSummary(
            target=np.array(res.targets[b]), cost=float(res.J[b]), effort=float(res.effort[b]),
            duration=float(res.duration[b]), reached=bool(res.reached[b]), steps=n,
            final_distance=float(res.final_distance[b]), controller=controller,
            policy_version=int(policy_version), episode_id=eid,
            outcome="reached" if res.reached[b] else "timeout")
        out.append(Episode(
            episode_id=eid, target=np.array(res.targets[b]), controller=controller,
            policy_version=int(policy_version), t=np.arange(n + 1) * p.dt_control, q=tr["q"],
            qd=tr["qd"], a=tr["a"], hand=tr["hand"],
            hand_velocity=hand_velocity(p, tr["q"], tr["qd"]), u=tr["u"], result=summary,
            info=dict(info or {})))
    return out


def episode_dirname(prefix: str, episode_id: int, target: Iterable[float]) -> str:
    """A bag folder name: <prefix>_<id>_<x>_<y> (target in mm, so names sort and stay readable)."""
    x, y = (int(round(1000 * float(v))) for v in target)
    return f"{prefix}_{int(episode_id):05d}_x{x:+05d}_y{y:+05d}"


def _jsonable(d: dict) -> dict:
    def conv(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, (np.floating, np.integer, np.bool_)):
            return v.item()
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v
    return conv(dict(d))
