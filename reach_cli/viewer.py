"""The Foxglove WebSocket view (`adaptive-reach view`): the live system or episode bags as Foxglove channels.

No ROS here: this module holds the server (foxglove-sdk, the WebSocket protocol Foxglove's app and its
open-source fork Lichtblick speak), the channels, the 3D scene made from ArmState, the client's goals and
the playback of bags.  reach_cli.cmd_view adds the ROS node of the live bridge.

Channels (topic names are contracts, like the ROS topics they mirror):
    /arm/state, /joint_states, /arm/episode_result, /arm/markers, /policy/version, /policy/parameters,
    /arm/episode_info, /arm/command, /arm/label
        the ROS 2 messages as their CDR bytes, schema = the ros2msg definition (Foxglove decodes them as
        it decodes a bag; nothing is re-serialised)
    /arm/scene                   foxglove.SceneUpdate (protobuf): arm, hand trail, target and its goal set
    /ceps_tuner/adapt/feedback   JSON: the tuner's cost per CEPS iteration (Adapt action feedback)
A client may advertise a geometry_msgs PointStamped channel (Foxglove's Publish panel, or the 3D panel's
"publish point" on /clicked_point): each message becomes one /goal of the live system.
"""

from __future__ import annotations

import bisect
import json
import math
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Optional

import numpy as np

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: ROS topics mirrored as CDR channels, with their message types
CDR_TOPICS = {
    "/arm/state": "adaptive_reach/msg/ArmState",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/arm/episode_result": "adaptive_reach/msg/EpisodeResult",
    "/arm/markers": "visualization_msgs/msg/MarkerArray",
    "/policy/version": "std_msgs/msg/UInt32",
    "/policy/parameters": "adaptive_reach/msg/PolicyParameters",
    "/arm/episode_info": "std_msgs/msg/String",
    "/arm/command": "adaptive_reach/msg/MuscleCommand",
    "/arm/label": "adaptive_reach/msg/MuscleCommand",
}
SCENE_TOPIC = "/arm/scene"
TUNER_TOPIC = "/ceps_tuner/adapt/feedback"
TUNER_SCHEMA = {
    "type": "object",
    "title": "CEPS iteration (Adapt action feedback)",
    "properties": {
        "goal_id": {"type": "string", "description": "the Adapt goal (uuid hex)"},
        "iteration": {"type": "integer"},
        "best_cost": {"type": "number", "description": "best J of the iteration"},
        "mean_cost": {"type": "number", "description": "mean J of the iteration's candidates"},
        "elapsed": {"type": "number", "description": "s of tuning so far"},
    },
}
#: schema names a client's goal channel may carry (ROS 2 and ROS 1 spellings, as Foxglove sends them)
POINT_STAMPED = ("geometry_msgs/msg/PointStamped", "geometry_msgs/PointStamped")
#: the scene is redrawn at most this often (Hz) by default
SCENE_RATE = 50.0
#: /arm/state goes out at most this often (Hz) by default (the realtime loop's 100 Hz passes whole)
STATE_RATE = 200.0
#: hand positions kept in the trail of the running episode
TRAIL_POINTS = 2000
#: gap (s) between two bag files laid end to end on the playback timeline
BAG_GAP = 0.5


class ViewerError(ValueError):
    """The server cannot start (port taken, address not available), with what to do about it."""


def available() -> Optional[str]:
    """None if foxglove-sdk imports, else why not (for the command's error and the tests' skips)."""
    try:
        import foxglove  # noqa: F401
        import foxglove.websocket  # noqa: F401
    except ImportError as exc:
        return f"foxglove-sdk is not installed ({exc}); `make setup` or `pip install foxglove-sdk` installs it"
    return None


@lru_cache(maxsize=None)
def ros2msg_definition(msgtype: str) -> bytes:
    """The concatenated ros2msg definition of a message type (as in a rosbag2 MCAP's schema records)."""
    from arm_sim.interfaces import typestore
    return typestore().generate_msgdef(msgtype, ros_version=2)[0].encode()


def parse_point_stamped(encoding: str, data: bytes) -> tuple[float, float, str]:
    """(x, y, frame_id) of a client's PointStamped in JSON or CDR; ValueError with the reason."""
    if encoding == "json":
        try:
            msg = json.loads(bytes(data).decode("utf-8"))
            point = msg["point"]
            x, y = float(point["x"]), float(point["y"])
            frame = str((msg.get("header") or {}).get("frame_id", ""))
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"not a JSON PointStamped ({type(exc).__name__}: {exc})") from None
    elif encoding == "cdr":
        from arm_sim.interfaces import typestore
        try:
            msg = typestore().deserialize_cdr(bytes(data), "geometry_msgs/msg/PointStamped")
        except Exception as exc:  # noqa: BLE001 - any decoding failure is a bad message
            raise ValueError(f"not a CDR PointStamped ({type(exc).__name__})") from None
        x, y, frame = float(msg.point.x), float(msg.point.y), msg.header.frame_id
    else:
        raise ValueError(f"message encoding {encoding!r} (json or cdr)")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"point ({x}, {y}) is not finite")
    return x, y, frame


# ---------------------------------------------------------------------------------------------------
# The 3D scene
# ---------------------------------------------------------------------------------------------------
class Scene:
    """foxglove.SceneUpdate messages from ArmState dicts (arm_sim.cdr.decode_arm_state), frame "world"."""

    def __init__(self, l1: float, goal_radius: float, frame: str = "world"):
        self.l1, self.goal_radius, self.frame = float(l1), float(goal_radius), frame
        self.trail: list = []
        self.episode = None

    def update(self, st: dict):
        from foxglove.messages import (Color, CylinderPrimitive, LinePrimitive, Point3, Pose, Quaternion,
                                       SceneEntity, SceneEntityDeletion, SceneUpdate, SpherePrimitive,
                                       TextPrimitive, Timestamp, Vector3)
        ns = int(st.get("stamp_ns", 0))
        stamp = Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
        q = st["q"]
        hand = st["hand"]
        elbow = (self.l1 * math.cos(q[0]), self.l1 * math.sin(q[0]))
        eid = int(st["episode_id"])
        if eid != self.episode:
            self.episode, self.trail = eid, []
        if eid and len(self.trail) < TRAIL_POINTS:
            self.trail.append(Point3(x=float(hand[0]), y=float(hand[1]), z=0.0))
        blue = Color(r=0.2, g=0.5, b=0.9, a=1.0)
        joint = Color(r=0.9, g=0.9, b=0.9, a=1.0)
        unit = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def pose(x, y, z=0.0):
            return Pose(position=Vector3(x=float(x), y=float(y), z=z), orientation=unit)

        xy = [(0.0, 0.0), (float(elbow[0]), float(elbow[1])), (float(hand[0]), float(hand[1]))]
        pts = [Point3(x=x, y=y, z=0.0) for x, y in xy]
        d = Vector3(x=0.035, y=0.035, z=0.035)
        arm = SceneEntity(timestamp=stamp, frame_id=self.frame, id="arm", lines=[
            LinePrimitive(pose=pose(0, 0), thickness=0.02, points=pts, color=blue)],
            spheres=[SpherePrimitive(pose=pose(x, y), size=d, color=joint) for x, y in xy],
            texts=[TextPrimitive(pose=pose(0.0, -0.06), billboard=True, font_size=14.0, scale_invariant=True,
                                 color=joint, text=(f"episode {eid} step {int(st['step'])}" if eid else "idle"))])
        entities, deletions = [arm], []
        target = st["target"]
        if eid and math.isfinite(target[0]) and math.isfinite(target[1]):
            reached = bool(st.get("in_goal"))
            entities.append(SceneEntity(timestamp=stamp, frame_id=self.frame, id="target", cylinders=[
                # the goal set (radius goal_radius), drawn flat; green once the hand is in it
                CylinderPrimitive(pose=pose(target[0], target[1]), size=Vector3(
                    x=2 * self.goal_radius, y=2 * self.goal_radius, z=0.002),
                    color=Color(r=0.1, g=0.9, b=0.2, a=0.8) if reached else Color(r=1.0, g=0.3, b=0.9, a=0.8))],
                spheres=[SpherePrimitive(pose=pose(target[0], target[1]), size=Vector3(x=0.008, y=0.008, z=0.008),
                                         color=Color(r=1.0, g=0.3, b=0.9, a=1.0))]))
        else:
            deletions.append(SceneEntityDeletion(timestamp=stamp, id="target"))
        if len(self.trail) >= 2:
            entities.append(SceneEntity(timestamp=stamp, frame_id=self.frame, id="trail", lines=[
                LinePrimitive(pose=pose(0, 0), thickness=0.004, points=list(self.trail),
                              color=Color(r=1.0, g=0.8, b=0.2, a=0.9))]))
        elif not eid:
            deletions.append(SceneEntityDeletion(timestamp=stamp, id="trail"))
        return SceneUpdate(deletions=deletions, entities=entities)


# ---------------------------------------------------------------------------------------------------
# The server
# ---------------------------------------------------------------------------------------------------
class _Listener:
    """foxglove.websocket.ServerListener: client channels (goals), subscriptions, playback requests."""

    def __init__(self, viewer: "ViewerServer"):
        self.viewer = viewer

    def on_subscribe(self, client, channel) -> None:
        self.viewer._subscribed(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None

    def on_client_advertise(self, client, channel) -> None:
        self.viewer._client_channels[(client.id, channel.id)] = (channel.topic, channel.encoding,
                                                                   channel.schema_name)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.viewer._client_channels.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        self.viewer._client_message(client.id, client_channel_id, data)

    def on_playback_control_request(self, request):
        playback = self.viewer.playback
        if playback is None:
            return None
        from foxglove.websocket import PlaybackCommand
        return playback.request(play=request.playback_command == PlaybackCommand.Play,
                                speed=request.playback_speed, seek_ns=request.seek_time,
                                request_id=request.request_id)


class ViewerServer:
    """A foxglove-sdk WebSocket server with the project's channels.

    on_goal(x, y, frame) is called (in the server's thread) for each client-published PointStamped;
    None: the server takes no client channels.  playback_range (start, end) ns: a bag is served
    (the protocol's playback controls are offered).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "adaptive_reach",
                 on_goal: Optional[Callable[[float, float, str], str]] = None,
                 playback_range: Optional[tuple[int, int]] = None, scene_rate: float = SCENE_RATE,
                 state_rate: float = STATE_RATE, l1: Optional[float] = None, goal_radius: Optional[float] = None):
        why = available()
        if why:
            raise ViewerError(why)
        import foxglove
        from foxglove.websocket import Capability

        from arm_sim import ArmParams
        p = ArmParams()
        self.scene = Scene(p.l1 if l1 is None else l1, p.goal_radius if goal_radius is None else goal_radius)
        self.scene_period_ns = int(1e9 / scene_rate) if scene_rate > 0 else 0
        self.state_period_ns = int(1e9 / state_rate) if state_rate > 0 else 0
        self._last_scene_ns = self._last_state_ns = None
        self._scene_key = None
        self.on_goal = on_goal
        #: called with the topic at each client subscription (the live bridge re-sends latched values)
        self.on_subscribe_topic: Optional[Callable[[str], None]] = None
        self.playback: Optional[Playback] = None
        self.goals: list = []          # (x, y, frame, what became of it)
        self._client_channels: dict = {}
        self._first_subscription = threading.Event()
        self._lock = threading.Lock()
        self.context = foxglove.Context()
        caps = [Capability.Time] + ([Capability.ClientPublish] if on_goal is not None else [])
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=int(port), capabilities=caps, server_listener=_Listener(self),
                supported_encodings=["json", "cdr"] if on_goal is not None else None, context=self.context,
                playback_time_range=playback_range)
        except RuntimeError as exc:
            text = str(exc)
            if "in use" in text:
                raise ViewerError(f"port {port} on {host} is taken (another `adaptive-reach view` or a "
                                  f"foxglove_bridge?): choose another with --port N (0: any free port)") from None
            if "assign requested address" in text:
                raise ViewerError(f"cannot listen on {host}: not an address of this machine (--host)") from None
            raise ViewerError(f"cannot start the Foxglove server on {host}:{port}: {text}") from None
        self.host = host
        self._channels: dict = {}
        self._scene_channel = foxglove.channels.SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self._tuner_channel = None
        for topic in ("/arm/state", "/arm/episode_result", "/policy/version"):
            self.channel(topic, CDR_TOPICS[topic])

    # ---- facts ----
    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def wait_for_subscriber(self, timeout: Optional[float] = None) -> bool:
        return self._first_subscription.wait(timeout)

    # ---- channels ----
    def channel(self, topic: str, msgtype: str):
        """The CDR channel of a topic, created on first use (its schema: msgtype's ros2msg definition)."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    schema = foxglove.Schema(name=msgtype, encoding="ros2msg", data=ros2msg_definition(msgtype))
                    ch = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self.context)
                    self._channels[topic] = ch
        return ch

    def forward(self, topic: str, msgtype: str, data: bytes, log_time: Optional[int] = None) -> None:
        """One message as its CDR bytes (an ArmState also redraws the scene: see state())."""
        if topic == "/arm/state":
            self.state(data, log_time)
            return
        self.channel(topic, msgtype).log(bytes(data), log_time=log_time)

    def state(self, data: bytes, log_time: Optional[int] = None, decoded: Optional[dict] = None) -> None:
        """An ArmState: forwarded as it is at most state_rate Hz, and the scene redrawn at most scene_rate
        Hz while a client watches it; both at every change of episode or of in_goal, so the first and
        the last state of an episode always go out.  (A lockstep loop runs at thousands of steps per
        second: no viewer draws that, and sending it costs the machine the loop runs on.)"""
        t = log_time if log_time is not None else time.time_ns()
        watch_state = self._channels["/arm/state"].has_sinks()
        watch_scene = self._scene_channel.has_sinks()
        if not (watch_state or watch_scene):
            return
        from arm_sim import cdr
        st = decoded if decoded is not None else cdr.decode_arm_state(data)
        key = (int(st["episode_id"]), bool(st["in_goal"]))
        changed = key != self._scene_key
        self._scene_key = key
        if watch_state and (changed or self._last_state_ns is None or
                            not 0 <= t - self._last_state_ns < self.state_period_ns):
            self._last_state_ns = t
            self._channels["/arm/state"].log(bytes(data), log_time=log_time)
        if not watch_scene:
            return
        scene = self.scene.update(st)       # the trail keeps every hand position, drawn or not
        if changed or self._last_scene_ns is None or not 0 <= t - self._last_scene_ns < self.scene_period_ns:
            self._last_scene_ns = t
            self._scene_channel.log(scene, log_time=log_time)

    def tuner_feedback(self, goal_id: str, iteration: int, best_cost: float, mean_cost: float, elapsed: float,
                       log_time: Optional[int] = None) -> None:
        if self._tuner_channel is None:
            import foxglove
            self._tuner_channel = foxglove.Channel(TUNER_TOPIC, schema=TUNER_SCHEMA, message_encoding="json",
                                                   context=self.context)
        finite = lambda v: float(v) if math.isfinite(v) else None   # noqa: E731 - JSON has no NaN
        self._tuner_channel.log({"goal_id": goal_id, "iteration": int(iteration), "best_cost": finite(best_cost),
                                 "mean_cost": finite(mean_cost), "elapsed": finite(elapsed)}, log_time=log_time)

    def status(self, message: str, level: str = "info") -> None:
        from foxglove import StatusLevel
        lv = {"info": StatusLevel.Info, "warning": StatusLevel.Warning, "error": StatusLevel.Error}[level]
        self.server.publish_status(message, lv)

    def broadcast_time(self, t_ns: int) -> None:
        self.server.broadcast_time(int(t_ns))

    # ---- client events ----
    def _subscribed(self, topic: str) -> None:
        self._first_subscription.set()
        if self.on_subscribe_topic is not None:
            self.on_subscribe_topic(topic)
        if self.playback is not None:
            self.playback.client_arrived()

    def _client_message(self, client_id: int, channel_id: int, data: bytes) -> None:
        topic, encoding, schema = self._client_channels.get((client_id, channel_id), ("?", "", ""))
        if self.on_goal is None:
            return
        if schema not in POINT_STAMPED:
            self.status(f"{topic}: messages of {schema or 'no schema'} are not taken; publish a "
                        f"geometry_msgs/msg/PointStamped to send a goal", "warning")
            return
        try:
            x, y, frame = parse_point_stamped(encoding, data)
        except ValueError as exc:
            self.goals.append((math.nan, math.nan, "", f"refused: {exc}"))
            self.status(f"{topic}: goal refused: {exc}", "warning")
            return
        what = self.on_goal(x, y, frame)
        self.goals.append((x, y, frame, what))
        self.status(f"goal ({x:+.3f}, {y:+.3f}) from {topic}: {what}")

    def close(self) -> None:
        if self.playback is not None:
            self.playback.stop()
        self.server.stop()


# ---------------------------------------------------------------------------------------------------
# Bags
# ---------------------------------------------------------------------------------------------------
@dataclass
class Timeline:
    """The messages of the bags served, in time order: (t_ns, topic, msgtype, cdr bytes)."""

    messages: list
    files: list = field(default_factory=list)
    skipped: dict = field(default_factory=dict)     # topic -> why it is not served
    damage: list = field(default_factory=list)      # (file, reason) of what the reader dropped

    @property
    def start(self) -> int:
        return self.messages[0][0] if self.messages else 0

    @property
    def end(self) -> int:
        return self.messages[-1][0] if self.messages else 0


def load_bags(paths) -> Timeline:
    """Every readable message of the bag folders, .mcap files or folders of bags, one file after the other:
    each file's times are shifted so that it starts BAG_GAP s after the previous one ended (episodes
    recorded offline share one clock origin and stand 10 s apart; live ones wait for their goals), so
    the episodes play back to back.  Topics whose type has no definition here are skipped."""
    from arm_sim import bags
    from arm_sim.interfaces import typestore
    store = typestore()
    files = []
    for p in paths:
        found = bags.find_bag_files(p)
        if not found:
            raise FileNotFoundError(f"{p}: no .mcap bag files there")
        files.extend(found)
    messages, skipped, damage = [], {}, []
    offset_end = None
    for f in files:
        contents = bags.read_bag_file(f, keep_raw=True)
        damage.extend((str(f), d) for d in contents.damage)
        raw = []
        for topic, msgtype, t_ns, data in contents.raw:
            if msgtype not in store.types:
                skipped[topic] = f"type {msgtype or '?'} has no definition here"
                continue
            raw.append((int(t_ns), topic, msgtype, data))
        if not raw:
            continue
        raw.sort(key=lambda m: m[0])
        shift = 0 if offset_end is None else offset_end + int(BAG_GAP * 1e9) - raw[0][0]
        messages.extend((t + shift, topic, msgtype, data) for t, topic, msgtype, data in raw)
        offset_end = messages[-1][0]
    if not messages:
        raise FileNotFoundError("no readable message in " + ", ".join(str(p) for p in paths))
    return Timeline(messages=messages, files=[str(f) for f in files], skipped=skipped, damage=damage)


class Playback:
    """Plays a Timeline onto a ViewerServer at a speed, with play, pause, seek and speed changes (the
    protocol's playback controls).  Starts playing when the first client subscribes (autoplay) or when
    asked.  Thread-safe: requests come from the server's thread, run() in its own."""

    #: longest sleep of the player (s): bounds the answer time to a pause or a seek
    TICK = 0.02
    #: s from a client's first subscription to the start of autoplay
    AUTOPLAY_DELAY = 0.5

    def __init__(self, viewer: ViewerServer, timeline: Timeline, speed: float = 1.0, autoplay: bool = True,
                 clock: Callable[[], float] = time.monotonic):
        self.viewer, self.timeline, self.speed = viewer, timeline, float(speed)
        self.times = [m[0] for m in timeline.messages]
        self.autoplay = autoplay
        self.clock = clock
        self.index = 0
        self.cursor = timeline.start
        self.playing = False
        self.ended = False
        self.errors = 0
        self._autoplay_at: Optional[float] = None
        self._anchor = (timeline.start, clock())
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        viewer.playback = self

    # ---- the state, as the protocol's PlaybackState ----
    def state(self, did_seek: bool = False, request_id: Optional[str] = None):
        from foxglove.websocket import PlaybackState, PlaybackStatus
        status = (PlaybackStatus.Ended if self.ended else
                  PlaybackStatus.Playing if self.playing else PlaybackStatus.Paused)
        return PlaybackState(status=status, current_time=int(self.cursor), playback_speed=float(self.speed),
                             did_seek=did_seek, request_id=request_id)

    def _now_cursor(self) -> int:
        t0, w0 = self._anchor
        if not self.playing:
            return int(self.cursor)
        return int(t0 + (self.clock() - w0) * 1e9 * self.speed)

    def request(self, play: bool, speed: Optional[float] = None, seek_ns: Optional[int] = None,
                request_id: Optional[str] = None):
        """Apply a client's request; the resulting PlaybackState."""
        with self._cond:
            self.cursor = self._now_cursor()
            if speed is not None and math.isfinite(speed) and speed > 0:
                self.speed = float(speed)
            did_seek = seek_ns is not None
            if did_seek:
                self.cursor = min(max(int(seek_ns), self.timeline.start), self.timeline.end)
                self.index = bisect.bisect_left(self.times, self.cursor)
                self.ended = False
            if play and self.ended:          # play after the end: from the start again
                self.cursor, self.index, self.ended = self.timeline.start, 0, False
            self.playing = bool(play) and not self.ended
            self._anchor = (self.cursor, self.clock())
            self._cond.notify_all()
            return self.state(did_seek, request_id)

    def client_arrived(self) -> None:
        """The first subscription of a client: autoplay starts AUTOPLAY_DELAY s later, once the
        client's other subscriptions (sent together) are in."""
        with self._cond:
            if self.autoplay and self._autoplay_at is None:
                self._autoplay_at = self.clock() + self.AUTOPLAY_DELAY
                self._cond.notify_all()

    def _autoplay_due(self) -> None:
        with self._cond:
            due = self._autoplay_at is not None and self.autoplay and self.clock() >= self._autoplay_at
            if due:
                self.autoplay = False
        if due:
            self.request(play=True)
            self.viewer.server.broadcast_playback_state(self.state())

    # ---- the player ----
    def step(self) -> int:
        """Send every message due by now; the number sent."""
        self._autoplay_due()
        with self._cond:
            if not self.playing:
                return 0
            now = self._now_cursor()
            i0 = self.index
            end = bisect.bisect_right(self.times, now, lo=i0)
            batch = self.timeline.messages[i0:end]
            self.index = end
            self.cursor = min(now, self.timeline.end)
            finished = end >= len(self.times)
            if finished:
                self.playing, self.ended = False, True
        for t, topic, msgtype, data in batch:
            try:
                self.viewer.forward(topic, msgtype, data, log_time=t)
            except ValueError as exc:        # a damaged message (CdrError) is skipped, the rest plays
                self.errors += 1
                if self.errors == 1:
                    self.viewer.status(f"{topic} message at {t} ns not served: {exc}", "warning")
        self.viewer.broadcast_time(self.cursor)
        if finished:
            self.viewer.server.broadcast_playback_state(self.state())
        return len(batch)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.step()
            with self._cond:
                if self.playing and self.index < len(self.times):
                    wait = (self.times[self.index] - self._now_cursor()) / (1e9 * self.speed)
                    self._cond.wait(min(max(wait, 0.0), self.TICK))
                else:
                    self._cond.wait(self.TICK * 5)

    def start(self) -> "Playback":
        self._thread = threading.Thread(target=self._run, name="viewer-playback", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def serve_bags(paths, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, speed: float = 1.0,
               autoplay: bool = True, scene_rate: float = SCENE_RATE, state_rate: float = 0.0) -> tuple[ViewerServer, Playback]:
    """A server playing the bags (Playback started); close the server when done."""
    timeline = load_bags([Path(p) for p in paths])
    l1 = None
    for t, topic, msgtype, data in timeline.messages[:50]:
        if topic == "/arm/episode_info":
            l1 = _l1_from_info(data)
            break
    viewer = ViewerServer(host, port, name="adaptive_reach bags", on_goal=None,
                          playback_range=(timeline.start, max(timeline.end, timeline.start + 1)),
                          scene_rate=scene_rate, state_rate=state_rate, l1=l1)
    for topic, msgtype in {m[1]: m[2] for m in timeline.messages}.items():
        viewer.channel(topic, msgtype)          # every channel advertised before the first message
    playback = Playback(viewer, timeline, speed=speed, autoplay=autoplay).start()
    return viewer, playback


def _l1_from_info(data: bytes) -> Optional[float]:
    """The upper-arm length stored in an /arm/episode_info message (None if absent)."""
    from arm_sim.interfaces import typestore
    try:
        info = json.loads(typestore().deserialize_cdr(bytes(data), "std_msgs/msg/String").data)
        return float(info["params"]["l1"])
    except Exception:  # noqa: BLE001 - the defaults then
        return None
