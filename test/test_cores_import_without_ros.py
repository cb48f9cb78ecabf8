"""The cores (arm_sim's plant, task, simulator and episode I/O; xcsf_policy; ceps_tuner;
nops_planner) import in a Python without ROS 2: every module but the ROS layer, in a child process
where a meta-path finder refuses rclpy and the ROS message packages.  So do the orchestration
above them (reach_cli's dagger, evaluation, adaptation, drift) and the parts of the ROS layer that
load rclpy only when used (reach_ros, its compose and ros_client, and their old names): bringup
names the nodes and says what is missing without ROS."""

import json

from helpers import ROOT, ROS_MODULES, run_without_ros

#: The modules of the core packages that are the ROS layer (nodes, what they share and not yet in
#: reach_ros, the old names of reach_ros modules); everything else is a core.
ROS_LAYER = {"arm_sim.node", "arm_sim.convert", "arm_sim.reach_server", "arm_sim.compose",
             "xcsf_policy.node", "ceps_tuner.node", "nops_planner.node"}
CORE_PACKAGES = ("arm_sim", "xcsf_policy", "ceps_tuner", "nops_planner")
#: Above the cores, and importable without ROS all the same: the orchestration across cores, and
#: the parts of the ROS layer that import rclpy only when they run.
NO_ROS_ABOVE_CORES = ("reach_cli.dagger", "reach_cli.evaluation", "reach_cli.adaptation",
                      "reach_cli.drift", "reach_ros", "reach_ros.compose", "reach_ros.ros_client",
                      "arm_sim.compose", "reach_cli.ros_client")


def core_modules() -> list[str]:
    out = []
    for pkg in CORE_PACKAGES:
        for f in sorted((ROOT / pkg).glob("*.py")):
            name = pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"
            if name not in ROS_LAYER:
                out.append(name)
    return out


def test_every_core_module_imports_without_rclpy():
    mods = core_modules()
    # the modules the team's rules name must be among them, and those moved out of the nodes
    assert {"arm_sim.plant", "arm_sim.task", "arm_sim.params", "arm_sim.simulator", "arm_sim.bags",
            "arm_sim.recorder", "arm_sim.interfaces", "xcsf_policy.xcsf", "xcsf_policy.policy",
            "xcsf_policy.files", "xcsf_policy.runtime", "xcsf_policy.dagger", "ceps_tuner.cem",
            "ceps_tuner.search", "ceps_tuner.tuning", "ceps_tuner.online", "nops_planner.nops",
            "nops_planner.ilqr", "nops_planner.inner", "nops_planner.settings"} <= set(mods)
    mods += list(NO_ROS_ABOVE_CORES)
    code = ("import importlib, json\n"
            f"failed = {{}}\n"
            f"for m in {mods!r}:\n"
            "    try:\n"
            "        importlib.import_module(m)\n"
            "    except Exception as exc:\n"
            "        failed[m] = f'{type(exc).__name__}: {exc}'\n"
            f"ros = sorted(n for n in sys.modules if n.split('.')[0] in {tuple(ROS_MODULES)!r})\n"
            "print(json.dumps({'failed': failed, 'ros': ros}))\n")
    r = run_without_ros(code, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"failed": {}, "ros": []}, got


def test_the_ros_finder_does_refuse_rclpy():
    """The check above cannot pass vacuously: in such a child a ROS-layer module fails."""
    for module in ("arm_sim.node", "reach_ros.convert"):
        r = run_without_ros(f"import {module}", cwd=ROOT)
        assert r.returncode != 0 and "No module named 'rclpy'" in r.stderr, module
