"""adaptive-reach bringup: the live system, its four nodes in child processes (Ctrl-C stops them all).

Simulator (realtime by default), NOPS planner, XCSF policy with the shipped policy, CEPS tuner in online
mode; their logs go to <bag-dir>/logs.  The process layout is what measured best for the mode
(benchmarks/bench_ros_loop.py): in lockstep the simulator and the policy node share one process
(arm_sim.compose, "arm_sim+xcsf_policy": 1.5-2x the steps/s of two processes), in realtime each node has
its own (fewer missed deadlines at 100 Hz, and a crash or stall of one node cannot take or hold the
other).  --compose and --separate choose the layout whatever the mode.
`ros2 launch adaptive_reach adaptive_reach.launch.py` (apt Jazzy) starts the four nodes in four processes.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path


#: The live tuner's settings: protected LCEPS (the node's default weighting) with sigma2_0 = 0.01. The
#: paper's mask needs 0.001 (0.1 makes the policy worse within a few iterations, see the README); the
#: protected directions can be explored wider without touching the L movements.
TUNER_DEFAULTS = {"cem.sigma2_init": 0.01}


def add_arguments(p) -> None:
    p.add_argument("--mode", default="realtime", choices=["realtime", "lockstep"], help="simulator mode")
    p.add_argument("--policy", default="policies/pi_dagger.npz", help="policy file (policy node and tuner)")
    p.add_argument("--bag-dir", default="bags/live", help="episode bags of the live system")
    p.add_argument("--no-tuner", action="store_true", help="do not start the tuner")
    p.add_argument("--loopback", action="store_true", help="keep DDS on this machine (as the tests do)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: Ctrl-C)")
    layout = p.add_mutually_exclusive_group()
    layout.add_argument("--compose", dest="compose", action="store_const", const=True, default=None,
                        help="the simulator and the policy node in one process (arm_sim.compose; the "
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
    policy = str(Path(policy).resolve())
    bag_dir = str(Path(bag_dir).resolve())
    log_dir = log_dir or Path(bag_dir) / "logs"
    sim, pol = {"mode": mode, "bag_dir": bag_dir}, {"policy_file": policy}
    if compose is None:
        compose = default_compose(mode)
    if compose:
        nodes = [NodeProcess("arm_sim+xcsf_policy", env=env, log_dir=log_dir,
                             composed={"arm_sim": sim, "xcsf_policy": pol}),
                 NodeProcess("nops_planner", {"mode": mode}, env=env, log_dir=log_dir)]
    else:
        nodes = [NodeProcess("arm_sim", sim, env=env, log_dir=log_dir),
                 NodeProcess("nops_planner", {"mode": mode}, env=env, log_dir=log_dir),
                 NodeProcess("xcsf_policy", pol, env=env, log_dir=log_dir)]
    if tuner:
        params = {"policy_file": policy, "online": True,
                  "save_dir": str(Path(bag_dir).parent.parent / "policies" / "versions"),
                  **TUNER_DEFAULTS, **(tuner_params or {})}
        nodes.append(NodeProcess("ceps_tuner", params, env=env, log_dir=log_dir))
    return nodes


def run(args) -> int:
    from reach_cli.processes import loopback_env

    env = loopback_env() if args.loopback else None
    nodes = start_system(args.mode, args.policy, args.bag_dir, tuner=not args.no_tuner, env=env,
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
    try:
        while not stop["now"]:
            time.sleep(0.2)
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
