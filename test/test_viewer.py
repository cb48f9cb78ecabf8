"""adaptive-reach view: the Foxglove WebSocket server, checked with Foxglove's own client libraries.

The client (test/js/client.js) runs on node with @foxglove/ws-protocol, @foxglove/rosmsg2-serialization
and protobufjs, installed by npm into build/viewer_js on first use (skipped where node or npm is absent
or the install fails).  It decodes every channel as Foxglove does: CDR with the ros2msg schema, protobuf
with the advertised FileDescriptorSet, JSON.
"""

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import ROOT, Spinner, make_sim, needs_ros

viewer = pytest.importorskip("reach_cli.viewer")
pytestmark = pytest.mark.skipif(viewer.available() is not None, reason=str(viewer.available()))

JS_SRC = ROOT / "test" / "js"
JS_DIR = ROOT / "build" / "viewer_js"
POLICY = ROOT / "policies" / "pi0.npz"
DEMOS_L = sorted((ROOT / "bags" / "demos_L").iterdir())
#: the bag folders the repository ships
SHIPPED_BAGS = ("dagger_L", "dagger_LW", "demos_L", "demos_T", "demos_W")


@pytest.fixture(scope="session")
def js_client():
    """The path of client.js with its node_modules installed (npm install into build/viewer_js)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node or npm is absent: the Foxglove client tests need them")
    JS_DIR.mkdir(parents=True, exist_ok=True)
    want = (JS_SRC / "package.json").read_text()
    stamp = JS_DIR / ".installed_package.json"
    if not stamp.exists() or stamp.read_text() != want or not (JS_DIR / "node_modules").is_dir():
        (JS_DIR / "package.json").write_text(want)
        proc = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error"], cwd=JS_DIR,
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            pytest.skip(f"npm install of the Foxglove client failed: {proc.stderr.strip()[-300:]}")
        stamp.write_text(want)
    shutil.copy(JS_SRC / "client.js", JS_DIR / "client.js")
    return [node, str(JS_DIR / "client.js")]


def run_client(cmd, url, *args, timeout=60.0):
    """Run the client to its end; its JSON lines (a line that is not JSON fails the test)."""
    proc = subprocess.run(cmd + [url, *args], capture_output=True, text=True, timeout=timeout, cwd=JS_DIR)
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    assert lines and lines[-1]["event"] == "summary", proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.returncode, lines


def by_topic(lines, topic):
    return [ln["message"] for ln in lines if ln["event"] == "message" and ln["topic"] == topic]


# ---------------------------------------------------------------------------------------------------
# No client needed
# ---------------------------------------------------------------------------------------------------
def test_client_goals_are_parsed_from_json_and_cdr_and_bad_ones_refused():
    from arm_sim.interfaces import typestore
    store = typestore()
    T = store.types
    msg = T["geometry_msgs/msg/PointStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="world"),
        point=T["geometry_msgs/msg/Point"](x=0.1, y=0.45, z=0.0))
    cdr = bytes(store.serialize_cdr(msg, "geometry_msgs/msg/PointStamped"))
    assert viewer.parse_point_stamped("cdr", cdr) == (0.1, 0.45, "world")
    js = json.dumps({"header": {"frame_id": "map"}, "point": {"x": -0.2, "y": 0.5, "z": 0}}).encode()
    assert viewer.parse_point_stamped("json", js) == (-0.2, 0.5, "map")
    for enc, data, why in [("json", b'{"point": {"x": NaN, "y": 0.4}}', "not finite"),
                           ("json", b'{"pose": {}}', "not a JSON PointStamped"),
                           ("json", b"\xff", "not a JSON PointStamped"),
                           ("cdr", cdr[:10], "not a CDR PointStamped"),
                           ("protobuf", cdr, "encoding")]:
        with pytest.raises(ValueError, match=why):
            viewer.parse_point_stamped(enc, data)


def test_a_taken_port_is_a_clear_error():
    first = viewer.ViewerServer(port=0)
    try:
        with pytest.raises(viewer.ViewerError, match=rf"port {first.port} on 127.0.0.1 is taken.*--port"):
            viewer.ViewerServer(port=first.port)
        proc = subprocess.run([sys.executable, "-m", "reach_cli.main", "view", str(DEMOS_L[0]), "--port",
                               str(first.port)], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 1
        assert f"adaptive-reach view: error: port {first.port} on 127.0.0.1 is taken" in proc.stderr
    finally:
        first.close()


def test_another_host_is_warned_about():
    proc = subprocess.Popen([sys.executable, "-m", "reach_cli.main", "view", str(DEMOS_L[0]), "--host",
                             "127.0.0.2", "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert "serving 1 bag file(s)" in line and "ws://127.0.0.2:" in line
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0          # SIGTERM ends it cleanly
    assert "warning: listening on 127.0.0.2" in err and "no authentication" in err


class _FakeServer:
    def __init__(self):
        self.states = []

    def broadcast_playback_state(self, state):
        self.states.append(state)


class _FakeViewer:
    """What Playback uses of a ViewerServer."""

    def __init__(self):
        self.sent, self.times, self.server, self.playback = [], [], _FakeServer(), None

    def forward(self, topic, msgtype, data, log_time=None):
        self.sent.append(log_time)

    def broadcast_time(self, t):
        self.times.append(t)

    def status(self, message, level="info"):
        pass


def test_playback_plays_pauses_seeks_and_changes_speed_on_the_bag_clock():
    from foxglove.websocket import PlaybackStatus
    s = 1_000_000_000
    tl = viewer.Timeline(messages=[(k * s // 10, "/arm/state", "adaptive_reach/msg/ArmState", b"")
                                   for k in range(101)])          # 0 .. 10 s, every 0.1 s
    clock = [100.0]
    v = _FakeViewer()
    pb = viewer.Playback(v, tl, speed=1.0, autoplay=True, clock=lambda: clock[0])
    assert pb.step() == 0                                   # paused until a client subscribes
    pb.client_arrived()
    assert pb.step() == 0 and not v.server.states           # ... and its other subscriptions are in
    clock[0] += pb.AUTOPLAY_DELAY
    assert pb.step() == 1 and v.sent == [0]                 # the message at 0 s
    assert v.server.states[-1].status == PlaybackStatus.Playing
    clock[0] += 1.0
    assert pb.step() == 10 and v.sent[-1] == s              # 0.1 .. 1.0 s
    st = pb.request(play=False)
    assert st.status == PlaybackStatus.Paused and st.current_time == s
    clock[0] += 5.0
    assert pb.step() == 0
    st = pb.request(play=True, speed=2.0, seek_ns=5 * s, request_id="r1")
    assert st.did_seek and st.request_id == "r1" and st.current_time == 5 * s and st.playback_speed == 2.0
    clock[0] += 1.0                                         # 2 s of bag at 2x
    assert pb.step() == 21 and v.sent[-21] == 5 * s and v.sent[-1] == 7 * s
    clock[0] += 10.0
    assert pb.step() == 30 and v.server.states[-1].status == PlaybackStatus.Ended
    st = pb.request(play=True)                              # play after the end starts again
    assert st.status == PlaybackStatus.Playing and st.current_time == 0


def test_bags_are_laid_end_to_end():
    tl = viewer.load_bags([DEMOS_L[0], DEMOS_L[1]])
    t = [m[0] for m in tl.messages]
    assert t == sorted(t) and len(tl.files) == 2
    first = viewer.load_bags([DEMOS_L[0]])
    gap = tl.messages[len(first.messages)][0] - first.end
    assert gap == int(viewer.BAG_GAP * 1e9)
    with pytest.raises(FileNotFoundError):
        viewer.load_bags([ROOT / "no_such_bag"])


# ---------------------------------------------------------------------------------------------------
# Foxglove's client
# ---------------------------------------------------------------------------------------------------
def _check_bag_stream(lines, l1, timeline):
    """Every topic of the bags (and the scene) came through and decoded; the scene is the arm's."""
    counts = lines[-1]["counts"]
    assert lines[-1]["failures"] == {}
    expected = {m[1] for m in timeline.messages} | {"/arm/scene"}
    advertised = {ln["topic"] for ln in lines if ln["event"] == "advertise"}
    assert expected <= advertised
    assert expected <= set(counts), f"channels without a decoded message: {expected - set(counts)}"
    states = by_topic(lines, "/arm/state")
    scenes = by_topic(lines, "/arm/scene")
    assert states and scenes
    assert all(r["outcome"] in ("reached", "timeout") for r in by_topic(lines, "/arm/episode_result"))
    # the scene of the first state draws the arm from the shoulder through the elbow to the hand
    st = states[0]
    arm = next(e for e in scenes[0]["entities"] if e["id"] == "arm")
    pts = arm["lines"][0]["points"]
    q1 = st["q"][0]
    assert pts[1]["x"] == pytest.approx(l1 * math.cos(q1)) and pts[1]["y"] == pytest.approx(l1 * math.sin(q1))
    assert pts[2]["x"] == pytest.approx(st["hand"]["x"]) and pts[2]["y"] == pytest.approx(st["hand"]["y"])


def test_bags_are_served_and_every_channel_decodes_in_foxglove_s_client(js_client):
    from arm_sim import ArmParams
    server, playback = viewer.serve_bags(DEMOS_L[:4], port=0, speed=20.0)
    try:
        rc, lines = run_client(js_client, server.url, "--until-result", "4", "--seconds", "25")
    finally:
        server.close()
    assert rc == 0, lines[-1]
    info = next(ln for ln in lines if ln["event"] == "serverInfo")
    assert "playbackControl" in info["capabilities"] and "clientPublish" not in info["capabilities"]
    _check_bag_stream(lines, ArmParams().l1, playback.timeline)
    assert lines[-1]["results"] == 4


@pytest.mark.slow
@pytest.mark.parametrize("folder", SHIPPED_BAGS)
def test_every_shipped_bag_folder_is_served_decodably(js_client, folder):
    from arm_sim import ArmParams
    server, playback = viewer.serve_bags([ROOT / "bags" / folder], port=0, speed=200.0)
    try:
        rc, lines = run_client(js_client, server.url, "--seconds", "6")
    finally:
        server.close()
    _check_bag_stream(lines, ArmParams().l1, playback.timeline)


@needs_ros
@pytest.mark.ros
def test_live_episode_is_seen_and_a_published_goal_starts_it(js_client, ros_context, tmp_path):
    from rclpy.parameter import Parameter

    from arm_sim import ArmParams, make_target_sets
    from reach_cli.cmd_view import start_live
    from xcsf_policy.node import XCSFPolicyNode
    sim = make_sim(tmp_path, mode="lockstep")
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                              Parameter("save_dir", value=str(tmp_path / "saved"))])
    spin = Spinner(sim, pol)
    server, node = start_live("127.0.0.1", 0, name="test_viewer")
    vspin = Spinner(node.node, kind="events")
    try:
        end = time.monotonic() + 15
        while node.goal_pub.get_subscription_count() == 0 and time.monotonic() < end:
            time.sleep(0.05)
        target = make_target_sets(ArmParams())["L"][0]
        rc, lines = run_client(js_client, server.url, "--goal", f"{target[0]},{target[1]}", "--goal-after-topic",
                               "", "--until-result", "1", "--seconds", "30", timeout=60)
    finally:
        vspin.stop()
        node.close()
        server.close()
        spin.stop()
        sim.shutdown()
        for n in (sim, pol):
            n.destroy_node()
    summary = lines[-1]
    assert rc == 0, [ln for ln in lines if ln["event"] in ("status", "error", "summary")]
    assert summary["failures"] == {}
    statuses = [ln["message"] for ln in lines if ln["event"] == "status"]
    assert any("sent to /goal" in s for s in statuses), statuses
    assert server.goals and server.goals[0][:2] == pytest.approx(tuple(target))
    result = by_topic(lines, "/arm/episode_result")[0]
    assert result["controller"] == "policy"
    assert (result["target"]["x"], result["target"]["y"]) == pytest.approx(tuple(target))
    states = [s for s in by_topic(lines, "/arm/state") if s["episode_id"] == result["episode_id"]]
    # a lockstep episode runs faster than real time: the viewer forwards what it keeps up with
    assert len(states) >= min(3, result["steps"])
    assert by_topic(lines, "/arm/scene")
    versions = by_topic(lines, "/policy/version")          # latched on ROS: re-sent to a late client
    assert versions and versions[-1]["data"] == result["policy_version"]
    assert os.path.isdir(tmp_path / "bags")


def test_the_shipped_layout_shows_only_channels_the_viewer_serves():
    layout = json.loads((ROOT / "config" / "foxglove_layout.json").read_text())
    served = set(viewer.CDR_TOPICS) | {viewer.SCENE_TOPIC, viewer.TUNER_TOPIC}
    cfg = layout["configById"]
    kinds = {key.split("!")[0] for key in cfg}
    assert {"3D", "Plot", "RawMessages", "Publish"} <= kinds
    used = [p["value"] for c in cfg.values() for p in c.get("paths", [])]
    used += [c["xAxisPath"]["value"] for c in cfg.values() if "xAxisPath" in c]
    used += [c["topicPath"] for c in cfg.values() if "topicPath" in c]
    used += list(cfg["3D!arm"]["topics"])
    for path in used:
        assert path.split(".")[0] in served, path
    publish = cfg["Publish!goal"]
    assert publish["datatype"] in viewer.POINT_STAMPED
    assert viewer.parse_point_stamped("json", publish["value"].encode())[:2] == (0.0, 0.45)
    assert layout["layout"]
