"""adaptive-reach play BAG [--rate R] [--topics T ...]: replay a bag's messages onto their topics.

The CDR bytes are published as they are (raw, no re-serialisation), paced by the bag's timestamps
(rate 2 = twice as fast, 0 = as fast as possible).  Works on cut recordings too (what is readable).
"""

from __future__ import annotations

import importlib
import time


def add_arguments(p) -> None:
    p.add_argument("bag", help="a bag folder, a .mcap file or a folder of bags")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default: 1; 0: no pacing)")
    p.add_argument("--topics", nargs="*", default=None, help="only these topics")
    p.add_argument("--wait", type=float, default=1.0, help="seconds to let subscribers connect first")


def raw_messages(path, topics=None) -> list:
    """(t_ns, topic, msgtype, cdr bytes) of every readable message, in time order."""
    from arm_sim import bags
    out = []
    for f in bags.find_bag_files(path):
        for topic, msgtype, t_ns, data in bags.read_bag_file(f, keep_raw=True).raw:
            if topics is None or topic in topics:
                out.append((t_ns, topic, msgtype, data))
    out.sort(key=lambda m: m[0])
    return out


def message_class(msgtype: str):
    """'pkg/msg/Name' -> the generated Python class (ValueError if not installed)."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise ValueError(f"message type {msgtype!r} is not available here") from None


def play(node, messages, rate: float = 1.0, wait: float = 1.0) -> int:
    """Publish raw messages paced by their stamps; returns how many were published."""
    pubs = {}
    for _, topic, msgtype, _ in messages:
        if topic not in pubs:
            pubs[topic] = node.create_publisher(message_class(msgtype), topic, 100)
    time.sleep(wait)
    if not messages:
        return 0
    t0_bag, t0 = messages[0][0], time.monotonic()
    for t_ns, topic, _, data in messages:
        if rate > 0:
            due = t0 + (t_ns - t0_bag) * 1e-9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pubs[topic].publish(data)
    return len(messages)


def run(args) -> int:
    import rclpy

    from reach_cli.checks import number
    number("--rate", args.rate, 0, meaning="0: no pacing")
    number("--wait", args.wait, 0, 3600, meaning="seconds")

    messages = raw_messages(args.bag, set(args.topics) if args.topics else None)
    rclpy.init()
    node = rclpy.create_node("adaptive_reach_player")
    try:
        n = play(node, messages, args.rate, args.wait)
        span = (messages[-1][0] - messages[0][0]) * 1e-9 if messages else 0.0
        print(f"played {n} messages on {len({m[1] for m in messages})} topics ({span:.2f} s of bag time)")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
