"""Several of the project's nodes in one process, on one executor: a component container in Python.

    ros2 run adaptive_reach compose arm_sim xcsf_policy --ros-args \\
        -p arm_sim:mode:=lockstep -p xcsf_policy:policy_file:=policies/pi_workspace.npz

Parameters go to one node with the ROS node-name prefix (`-p NODE:NAME:=VALUE`); an unprefixed `-p`
reaches every node that declares it. The nodes keep their names, topics, services and actions, so
nothing else changes for the rest of the system.

Why: in lockstep the simulator and its controller take turns (a command, then the next state), so
sharing one process and its GIL costs them nothing, while DDS hands their messages over inside the
process instead of through shared memory and a wake-up of another process. benchmarks/bench_ros_loop.py
--composed measures it against the two-process loop. Do not compose the planner with the simulator in
realtime mode: a NOPS re-plan would hold the simulator's timer.
"""

from __future__ import annotations

import importlib
import sys
from typing import Optional

#: node name -> "module:class"
NODE_CLASSES = {
    "arm_sim": "arm_sim.node:ArmSimNode",
    "nops_planner": "nops_planner.node:NOPSPlannerNode",
    "xcsf_policy": "xcsf_policy.node:XCSFPolicyNode",
    "ceps_tuner": "ceps_tuner.node:CEPSTunerNode",
}

USAGE = ("usage: compose NODE [NODE ...] [--ros-args -p NODE:NAME:=VALUE ...]  "
         f"(NODE: {', '.join(NODE_CLASSES)})")


def node_names(argv: list[str]) -> list[str]:
    """The node names before --ros-args (argv without the program name); ValueError if there are
    none, one is unknown or one is given twice."""
    names = []
    for a in argv:
        if a == "--ros-args":
            break
        names.append(a)
    if not names:
        raise ValueError(f"no node given; {USAGE}")
    unknown = [n for n in names if n not in NODE_CLASSES]
    if unknown:
        raise ValueError(f"unknown node(s) {', '.join(unknown)}; {USAGE}")
    if len(set(names)) != len(names):
        raise ValueError(f"a node given twice in {' '.join(names)}: each name is one node")
    return names


def node_class(name: str):
    module, cls = NODE_CLASSES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def main(args: Optional[list] = None) -> int:
    from reach_ros import convert
    argv = list(sys.argv if args is None else args)
    try:
        names = node_names(argv[1:])
    except ValueError as exc:
        print(f"compose: {exc}", file=sys.stderr)
        return 2
    convert.run_nodes([node_class(n) for n in names], args=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
