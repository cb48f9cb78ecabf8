"""adaptive-reach view [BAG ...]: a Foxglove WebSocket server of the live system, or of episode bags.

Without BAG it bridges the running system (see reach_cli.viewer for the channels): open Foxglove (app or
web) or Lichtblick, "Open connection", Foxglove WebSocket, ws://127.0.0.1:8765, and load
config/foxglove_layout.json.  A PointStamped published by the viewer (Publish panel on /goal, or the 3D
panel's publish-point tool on /clicked_point) becomes a /goal.  With BAG it serves the bags' episodes one
after the other with the protocol's playback controls (play, pause, seek, speed); `play` stays the
route to put a bag back onto ROS topics.  Runs until Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import sys
import time

from reach_cli import viewer as _viewer


def add_arguments(p) -> None:
    p.add_argument("bags", nargs="*", metavar="BAG",
                   help="bag folders, .mcap files or folders of bags to serve (none: the live system)")
    p.add_argument("--host", default=_viewer.DEFAULT_HOST,
                   help=f"address to listen on (default: {_viewer.DEFAULT_HOST}, this machine only; another "
                        "address lets anyone who reaches it watch and send goals)")
    p.add_argument("--port", type=int, default=_viewer.DEFAULT_PORT,
                   help=f"TCP port (default: {_viewer.DEFAULT_PORT}, Foxglove's; 0: any free port)")
    p.add_argument("--rate", type=float, default=1.0, help="bags: playback speed factor (default: 1)")
    p.add_argument("--scene-rate", type=float, default=_viewer.SCENE_RATE,
                   help=f"most redraws of /arm/scene per second (default: {_viewer.SCENE_RATE:g}; 0: every "
                        "state)")
    p.add_argument("--state-rate", type=float, default=_viewer.STATE_RATE,
                   help=f"live: most /arm/state messages per second sent to the viewer (default: "
                        f"{_viewer.STATE_RATE:g}, more than the realtime loop's 100; 0: every state; the first "
                        "and last state of each episode always go)")
    p.add_argument("--joint-states", action="store_true",
                   help="live: bridge /joint_states too (the simulator then encodes it at every step; "
                        "/arm/state already carries the angles)")
    p.add_argument("--no-goals", action="store_true", help="live: take no goals from the viewer")
    p.add_argument("--count", type=int, default=0,
                   help="live: stop after this many episode results (default: 0, until Ctrl-C)")


class ViewerNode:
    """The live bridge: a ROS node whose subscriptions feed a ViewerServer, and whose /goal publisher
    takes the viewer's goals.  Subscriptions take the CDR bytes (raw): nothing is deserialised but the
    ArmState of a drawn scene (arm_sim.cdr) and the tuner's feedback."""

    def __init__(self, server: "_viewer.ViewerServer", joint_states: bool = False, goals: bool = True,
                 name: str = "adaptive_reach_viewer"):
        import rclpy
        from geometry_msgs.msg import PointStamped
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import UInt32
        from visualization_msgs.msg import MarkerArray

        from adaptive_reach.action import Adapt
        from adaptive_reach.msg import ArmState, EpisodeResult, PolicyParameters
        from reach_ros import convert

        self.server = server
        self.node = rclpy.create_node(name)
        # States and markers best effort: a viewer may miss a frame, the simulator never waits for it
        lossy = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
        self.results = 0
        self.last_version = None
        sub = self.node.create_subscription
        sub(ArmState, "arm/state", self._on_state, lossy, raw=True)
        sub(EpisodeResult, "arm/episode_result", self._forwarder("/arm/episode_result", count=True),
            convert.RELIABLE, raw=True)
        sub(UInt32, "policy/version", self._on_version, convert.LATCHED, raw=True)
        sub(PolicyParameters, "policy/parameters", self._forwarder("/policy/parameters"), convert.RELIABLE,
            raw=True)
        sub(Adapt.Impl.FeedbackMessage, "ceps_tuner/adapt/_action/feedback", self._on_feedback, 10)
        if joint_states:
            sub(JointState, "joint_states", self._forwarder("/joint_states"), lossy, raw=True)
        self._marker_type = MarkerArray
        self._markers = None
        self.node.create_timer(1.0, self._watch_markers)
        self.goal_pub = self.node.create_publisher(PointStamped, "goal", convert.RELIABLE) if goals else None
        self._point_stamped = PointStamped
        self._convert = convert
        server.on_subscribe_topic = self._client_subscribed

    # ---- ROS -> viewer ----
    def _on_state(self, data: bytes) -> None:
        try:
            self.server.state(data, time.time_ns())
        except ValueError:          # a malformed ArmState (CdrError) is not drawn
            pass

    def _forwarder(self, topic: str, count: bool = False):
        msgtype = _viewer.CDR_TOPICS[topic]
        channel = self.server.channel(topic, msgtype)

        def forward(data: bytes) -> None:
            channel.log(bytes(data), log_time=time.time_ns())
            if count:
                self.results += 1
        return forward

    def _on_version(self, data: bytes) -> None:
        self.last_version = bytes(data)
        self.server.channel("/policy/version", _viewer.CDR_TOPICS["/policy/version"]).log(
            self.last_version, log_time=time.time_ns())

    def _client_subscribed(self, topic: str) -> None:
        # /policy/version is latched on ROS: a viewer that connects later gets the running version too
        if topic == "/policy/version" and self.last_version is not None:
            self.server.channel(topic, _viewer.CDR_TOPICS[topic]).log(self.last_version, log_time=time.time_ns())

    def _on_feedback(self, msg) -> None:
        fb = msg.feedback
        self.server.tuner_feedback(bytes(msg.goal_id.uuid).hex(), fb.iteration, fb.best_cost, fb.mean_cost,
                                   fb.elapsed, log_time=time.time_ns())

    def _watch_markers(self) -> None:
        """Bridge /arm/markers once somebody publishes it (the simulator's `markers` parameter): a
        subscription before then would make no difference, one after it costs the simulator the
        markers' encoding, so it is taken only when they exist."""
        if self._markers is None and self.node.count_publishers("arm/markers") > 0:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            self._markers = self.node.create_subscription(
                self._marker_type, "arm/markers", self._forwarder("/arm/markers"),
                QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)

    # ---- viewer -> ROS ----
    def publish_goal(self, x: float, y: float, frame: str) -> str:
        if self.goal_pub is None:
            return "not sent (view --no-goals)"
        if self.goal_pub.get_subscription_count() == 0:
            return "not sent: nobody subscribes to /goal (is bringup running?)"
        msg = self._point_stamped()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = frame or "world"
        msg.point = self._convert.point((x, y))
        self.goal_pub.publish(msg)
        return f"sent to /goal ({self.goal_pub.get_subscription_count()} subscribers)"

    def close(self) -> None:
        try:
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - the context may be shut down already (a signal)
            pass


def start_live(host: str, port: int, scene_rate: float = _viewer.SCENE_RATE, joint_states: bool = False,
               goals: bool = True, name: str = "adaptive_reach_viewer", state_rate: float = _viewer.STATE_RATE):
    """(ViewerServer, ViewerNode) of the live bridge, in a context rclpy.init() made; spin node.node."""
    holder = {}
    server = _viewer.ViewerServer(host, port, on_goal=(lambda x, y, f: holder["node"].publish_goal(x, y, f))
                                  if goals else None, scene_rate=scene_rate, state_rate=state_rate)
    try:
        holder["node"] = ViewerNode(server, joint_states=joint_states, goals=goals, name=name)
    except BaseException:
        server.close()
        raise
    return server, holder["node"]


def _warn_host(host: str) -> None:
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"view: warning: listening on {host}: whoever reaches this address can watch the system and "
              f"send it goals (the protocol has no authentication); the default 127.0.0.1 keeps it to this "
              f"machine", file=sys.stderr)


def run(args) -> int:
    from reach_cli.checks import number
    number("--port", args.port, 0, 65535, integer=True, meaning="0: any free port")
    number("--rate", args.rate, 0, low_open=True)
    number("--scene-rate", args.scene_rate, 0, meaning="0: every state")
    number("--state-rate", args.state_rate, 0, meaning="0: every state")
    number("--count", args.count, 0, integer=True, meaning="0: until Ctrl-C")
    why = _viewer.available()
    if why:
        raise ValueError(why)
    _warn_host(args.host)
    if args.bags:
        return _run_bags(args)
    return _run_live(args)


def _run_bags(args) -> int:
    import signal

    from reach_ros.ros_client import Terminated

    def on_term(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, on_term)
    server = None
    try:
        server, playback = _viewer.serve_bags(args.bags, args.host, args.port, speed=args.rate,
                                              scene_rate=args.scene_rate)
        tl = playback.timeline
        print(f"view: serving {len(tl.files)} bag file(s), {len(tl.messages)} messages, "
              f"{(tl.end - tl.start) * 1e-9:.1f} s at {args.rate:g}x on {server.url} (plays when a client "
              f"subscribes; Ctrl-C ends)", flush=True)
        for topic, why in sorted(tl.skipped.items()):
            print(f"view: {topic} not served: {why}", file=sys.stderr)
        for f, d in tl.damage[:5]:
            print(f"view: {f}: damaged part dropped: {d}", file=sys.stderr)
        while True:
            time.sleep(0.2)
    except KeyboardInterrupt:          # Ctrl-C, and SIGTERM (Terminated)
        return 0
    finally:
        if server is not None:
            server.close()


def _run_live(args) -> int:
    import rclpy

    from reach_ros.convert import make_executor
    from reach_ros.ros_client import init_for_command

    init_for_command()
    server = node = executor = None
    try:
        server, node = start_live(args.host, args.port, args.scene_rate, args.joint_states, not args.no_goals,
                                  state_rate=args.state_rate)
        executor = make_executor("events")
        executor.add_node(node.node)
        print(f"view: Foxglove WebSocket server on {server.url} bridging the live system (ROS_DOMAIN_ID "
              f"{_domain()}); Ctrl-C ends", flush=True)
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if args.count and node.results >= args.count:
                return 0
        return 0
    except KeyboardInterrupt:          # Ctrl-C, and SIGTERM (reach_ros.ros_client.Terminated)
        return 0
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.close()
        if server is not None:
            server.close()
        rclpy.try_shutdown()


def _domain() -> str:
    import os
    return os.environ.get("ROS_DOMAIN_ID", "0")

