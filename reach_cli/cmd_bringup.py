"""adaptive-reach bringup: the live system, its four nodes in child processes (Ctrl-C stops them all).

Simulator (realtime by default), NOPS planner, XCSF policy with the shipped policy, CEPS tuner in online
mode; their logs go to <bag-dir>/logs (bag-dir: bags/live of the repository, or of ~/.local/share/
adaptive_reach outside a checkout: reach_cli.common.data_root).  The process layout is what measured best for the mode
(benchmarks/bench_ros_loop.py): in lockstep the simulator and the policy node share one process
(reach_ros.compose, "arm_sim+xcsf_policy": 1.5-2x the steps/s of two processes), in realtime each node has
its own (fewer missed deadlines at 100 Hz, and a crash or stall of one node cannot take or hold the
other).  --compose and --separate choose the layout whatever the mode.
A node process that dies is restarted (reach_cli.processes.Supervisor: 0.5 s, doubling to 8 s, back to
0.5 s after a minute up; given up on after 10 deaths in a row, each within a minute of its start, which
ends bringup); a restarted node resumes: the simulator ends the cut episode as aborted and continues
the episode ids, the policy node and the tuner load the latest version saved since bringup started
(docs/reliability.md).  --no-respawn: the first death ends bringup, as before.
`ros2 launch adaptive_reach adaptive_reach.launch.py` (apt Jazzy) starts the four nodes in four processes.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path


#: The live tuner's settings over the node's own defaults (which are tune's default profile with
#: fewer iterations, ceps_tuner.node.ONLINE): none.
TUNER_DEFAULTS: dict = {}


def add_arguments(p) -> None:
    from xcsf_policy import DEFAULT_POLICY
    p.add_argument("--mode", default="realtime", choices=["realtime", "lockstep"], help="simulator mode")
    p.add_argument("--policy", default=DEFAULT_POLICY,
                   help=f"policy file (policy node and tuner; default: {DEFAULT_POLICY})")
    from reach_cli.common import data_root
    p.add_argument("--bag-dir", default=str(data_root() / "bags" / "live"),
                   help="episode bags of the live system; the nodes' logs go to its logs/ folder, tuned "
                        "policy versions to policies/versions two levels above it")
    p.add_argument("--no-tuner", action="store_true", help="do not start the tuner")
    p.add_argument("--loopback", action="store_true", help="keep DDS on this machine (as the tests do)")
    p.add_argument("--duration", type=float, default=0.0,
                   help="stop after this many seconds (default: 0, until Ctrl-C)")
    p.add_argument("--force", action="store_true",
                   help="start even if another system answers on this ROS domain")
    p.add_argument("--no-respawn", action="store_true",
                   help="do not restart a node that dies: stop them all (default: restart it, with a backoff)")
    p.add_argument("--max-restarts", type=int, default=None,
                   help="give up on a node after this many deaths in a row, each within a minute of its "
                        "start (default: 10)")
    layout = p.add_mutually_exclusive_group()
    layout.add_argument("--compose", dest="compose", action="store_const", const=True, default=None,
                        help="the simulator and the policy node in one process (reach_ros.compose; the "
                             "default in lockstep: 1.5-2x the steps/s, see the README)")
    layout.add_argument("--separate", dest="compose", action="store_const", const=False,
                        help="each node in its own process (the default in realtime)")


def default_compose(mode: str) -> bool:
    """The measured-best layout of the simulator and the policy node (README, "The closed loop over
    ROS"): one process in lockstep, where the two take turns and a process boundary only adds its
    wake-ups (1.5-2x the steps/s composed); two in realtime, where a stall of one process then
    delays only its own node (at 100 Hz the composed process missed more deadlines)."""
    return mode == "lockstep"


def start_system(mode: str, policy: str, bag_dir: str, tuner: bool = True, env=None, log_dir=None,
                 tuner_params: dict | None = None, compose: bool | None = None):
    """The node processes of the live system (arm_sim, nops_planner, xcsf_policy, ceps_tuner).

    tuner_params: extra ROS parameters of the tuner (over TUNER_DEFAULTS); compose: arm_sim and
    xcsf_policy share one process ("arm_sim+xcsf_policy"), else each node has its own; None: the
    mode's default (default_compose)."""
    from reach_cli.processes import NodeProcess
    from xcsf_policy.files import highest_saved_version
    policy = str(Path(policy).resolve())
    bag_dir = str(Path(bag_dir).resolve())
    log_dir = log_dir or Path(bag_dir) / "logs"
    save_dir = str(Path(bag_dir).parent.parent / "policies" / "versions")
    sim, pol = {"mode": mode, "bag_dir": bag_dir}, {"policy_file": policy, "save_dir": save_dir}
    # What a restarted node (Supervisor) is started with: the simulator ends the episode its death cut
    # and continues the episode ids; the policy node and the tuner load the latest version saved by
    # this run (numbered past every version saved before it started), not one of an earlier run.
    resume = {"resume": True, "resume_min_version": highest_saved_version(save_dir) + 1}
    restart = {"arm_sim": {"resume": True}, "xcsf_policy": resume, "ceps_tuner": resume}
    if compose is None:
        compose = default_compose(mode)
    if compose:
        nodes = [NodeProcess("arm_sim+xcsf_policy", env=env, log_dir=log_dir,
                             composed={"arm_sim": sim, "xcsf_policy": pol},
                             restart_params={n: restart[n] for n in ("arm_sim", "xcsf_policy")}),
                 NodeProcess("nops_planner", {"mode": mode}, env=env, log_dir=log_dir)]
    else:
        nodes = [NodeProcess("arm_sim", sim, env=env, log_dir=log_dir, restart_params=restart["arm_sim"]),
                 NodeProcess("nops_planner", {"mode": mode}, env=env, log_dir=log_dir),
                 NodeProcess("xcsf_policy", pol, env=env, log_dir=log_dir, restart_params=resume)]
    if tuner:
        params = {"policy_file": policy, "online": True,
                  "save_dir": save_dir,
                  **TUNER_DEFAULTS, **(tuner_params or {})}
        nodes.append(NodeProcess("ceps_tuner", params, env=env, log_dir=log_dir, restart_params=resume))
    return nodes


#: The nodes of a running system, as the ROS graph names them.
SYSTEM_NODES = ("arm_sim", "nops_planner", "xcsf_policy", "ceps_tuner")


def running_systems(env=None, wait: float = 2.0) -> list[str]:
    """The fully qualified names of this project's nodes already on the ROS domain of env (seen
    within `wait` s of discovery, in a child process so this one's environment and signals stay
    as they are)."""
    import json
    import os
    import subprocess
    code = ("import json, time, rclpy\n"
            "from rclpy.signals import SignalHandlerOptions\n"
            "rclpy.init(signal_handler_options=SignalHandlerOptions.NO)\n"
            "n = rclpy.create_node('adaptive_reach_bringup_probe')\n"
            f"names = {list(SYSTEM_NODES)!r}\n"
            f"end = time.monotonic() + {float(wait)!r}\n"
            "found = []\n"
            "while time.monotonic() < end and not found:\n"
            "    time.sleep(0.1)\n"
            "    found = [ns.rstrip('/') + '/' + nm for nm, ns in n.get_node_names_and_namespaces() if nm in names]\n"
            "if found:\n"
            "    time.sleep(0.3)\n"
            "    found = sorted({ns.rstrip('/') + '/' + nm for nm, ns in n.get_node_names_and_namespaces() if nm in names})\n"
            "print(json.dumps(found))\n"
            "n.destroy_node(); rclpy.try_shutdown()\n")
    try:
        out = subprocess.run([sys.executable, "-c", code], env=env or dict(os.environ), capture_output=True,
                             text=True, timeout=wait + 30.0)
        return json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else []
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        return []


def run(args) -> int:
    import os

    from reach_cli.processes import loopback_env

    from reach_cli.checks import number
    from reach_cli.processes import MAX_RESTARTS, Supervisor
    from reach_cli.checks import require_ros
    require_ros("bringup")             # before any node starts: one message, not a traceback per node
    number("--duration", args.duration, 0, meaning="seconds, 0: until Ctrl-C")
    max_restarts = MAX_RESTARTS if args.max_restarts is None else args.max_restarts
    number("--max-restarts", max_restarts, 0, integer=True, meaning="deaths in a row")
    env = loopback_env() if args.loopback else None
    if not args.force:
        found = running_systems(env)
        if found:
            domain = (env or os.environ).get("ROS_DOMAIN_ID", "0")
            raise FileExistsError(f"another system runs on ROS domain {domain} ({', '.join(found)}): both "
                                  f"would answer every goal. Stop it, use another ROS_DOMAIN_ID, or --force")
    from xcsf_policy import DEFAULT_POLICY, default_policy_file
    # The default from any folder: the repository's or the package share folder's copy.
    policy = default_policy_file() if args.policy == DEFAULT_POLICY else args.policy
    nodes = start_system(args.mode, policy, args.bag_dir, tuner=not args.no_tuner, env=env,
                         compose=args.compose)
    print("bringup: " + ", ".join(f"{n.name} (pid {n.pid})" for n in nodes) +
          f"; logs in {Path(args.bag_dir).resolve() / 'logs'}; Ctrl-C stops", flush=True)
    stop = {"now": False}

    def handler(signum, frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    t0 = time.monotonic()
    code = 0
    supervisor = None if args.no_respawn else Supervisor(nodes, max_restarts=int(max_restarts))
    try:
        while not stop["now"]:
            time.sleep(0.2)
            if supervisor is not None:
                if supervisor.poll():
                    code = 1
                    break
                if args.duration and time.monotonic() - t0 > args.duration:
                    break
                continue
            dead = [n for n in nodes if not n.alive()]
            if dead:
                for n in dead:
                    print(f"bringup: {n.name} exited with code {n.proc.returncode}; its log:\n{n.log()[-2000:]}",
                          file=sys.stderr)
                code = 1
                break
            if args.duration and time.monotonic() - t0 > args.duration:
                break
    finally:
        for n in reversed(nodes):
            n.stop()
        print("bringup: all nodes stopped")
    return code
