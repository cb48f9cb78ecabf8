"""The layers of docs/architecture.md, read from the code's imports with ast (every import
statement, also those inside functions): the cores import no ROS, no ROS layer, no node and
nothing above them; each <core>/node.py imports only the ROS layer (reach_ros), its own core, the
cores its core is built on, and ROS or third-party packages; the ROS layer imports no node and not
the command line. The old names of moved modules still give the moved objects."""

import ast
import importlib
from pathlib import Path

import pytest

from helpers import ROOT, ROS_MODULES, needs_ros

CORES = ("arm_sim", "nops_planner", "xcsf_policy", "ceps_tuner")
PROJECT = CORES + ("reach_ros", "reach_cli")
#: The cores each core is built on (docs/architecture.md): arm_sim is shared by every core.
CORE_BASES = {"arm_sim": (), "nops_planner": ("arm_sim",), "xcsf_policy": ("arm_sim",),
              "ceps_tuner": ("arm_sim", "xcsf_policy")}
NODES = tuple(f"{c}.node" for c in CORES)
#: Modules inside core packages that are ROS layer: the nodes, arm_sim.reach_server (still to move
#: to reach_ros) and the old names of reach_ros modules.
ROS_IN_CORES = set(NODES) | {"arm_sim.reach_server", "arm_sim.convert", "arm_sim.compose"}
#: Old names inside a core package of modules moved above the cores (re-exports of the new place).
MOVED_UP = {"xcsf_policy.dagger": "reach_cli.dagger"}
#: Looked up when present (the share folder holding the default policy); its absence is handled.
OPTIONAL_IN_CORES = {"ament_index_python"}

#: Node imports outside the rule that are still to move, (node, module) -> what is left to do.
#: An entry that no longer occurs fails the test below: remove it then.
NOT_YET_MOVED = {
    ("nops_planner.node", "arm_sim.reach_server"): "the Reach action server moves to reach_ros",
    ("xcsf_policy.node", "arm_sim.reach_server"): "the Reach action server moves to reach_ros",
    ("ceps_tuner.node", "arm_sim.reach_server"): "the Reach action server moves to reach_ros",
    ("ceps_tuner.node", "reach_cli.drift"): "the drift monitor is orchestration in reach_cli",
}


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(path: Path, package: str) -> set:
    """Every module a file imports (dotted names; `from a import b` is a.b when that is a
    module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([node.module] if node.module else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.add(sub if base.split(".")[0] in PROJECT and _is_module(sub) else base)
    return found


def modules_of(package: str) -> dict:
    """module name -> path of a package's modules."""
    out = {}
    for f in sorted((ROOT / package).glob("*.py")):
        out[package if f.stem == "__init__" else f"{package}.{f.stem}"] = f
    return out


def _top(name: str) -> str:
    return name.split(".")[0]


def test_imports_are_read_from_every_statement():
    """The reader sees imports inside functions and resolves relative ones (what the tests below
    rely on): arm_sim.recorder's child and ceps_tuner.node's drift import are such cases."""
    node = imported_modules(ROOT / "ceps_tuner" / "node.py", "ceps_tuner")
    assert {"reach_cli.drift", "ceps_tuner.online", "rclpy.node", "xcsf_policy.policy"} <= node
    sim = imported_modules(ROOT / "arm_sim" / "simulator.py", "arm_sim")
    assert {"arm_sim.recorder", "arm_sim.bags", "numpy"} <= sim


def test_cores_import_no_ros_no_node_and_nothing_above_them():
    bad = []
    for core in CORES:
        for name, path in modules_of(core).items():
            if name in ROS_IN_CORES:
                continue
            for m in imported_modules(path, core):
                top = _top(m)
                if top in ROS_MODULES and top not in OPTIONAL_IN_CORES:
                    bad.append(f"{name} imports {m} (ROS)")
                elif m in ROS_IN_CORES:
                    bad.append(f"{name} imports {m} (ROS layer)")
                elif top in ("reach_ros", "reach_cli") and MOVED_UP.get(name) != m:
                    bad.append(f"{name} imports {m} (a layer above the cores)")
                elif top in CORES and top != core and top not in CORE_BASES[core]:
                    bad.append(f"{name} imports {m} (a core {core} is not built on)")
    assert bad == []


def test_no_import_cycle_between_arm_sim_simulator_and_recorder():
    assert "arm_sim.recorder" in imported_modules(ROOT / "arm_sim" / "simulator.py", "arm_sim")
    assert "arm_sim.simulator" not in imported_modules(ROOT / "arm_sim" / "recorder.py", "arm_sim")


def node_violations() -> set:
    out = set()
    for core in CORES:
        name = f"{core}.node"
        for m in imported_modules(ROOT / core / "node.py", core):
            top = _top(m)
            if top not in PROJECT or top == "reach_ros":
                continue                       # ROS, numpy, the standard library; the ROS layer
            if (top == core or top in CORE_BASES[core]) and m not in ROS_IN_CORES:
                continue                       # its own core and what that core is built on
            out.add((name, m))
    return out


def test_each_node_imports_only_the_ros_layer_its_core_and_ros():
    got = node_violations()
    assert got - set(NOT_YET_MOVED) == set(), "a node imports outside reach_ros and its own core"
    stale = set(NOT_YET_MOVED) - got
    assert stale == set(), "moved: remove these entries from NOT_YET_MOVED"


def test_the_ros_layer_imports_no_node_and_not_the_command_line():
    bad = []
    for name, path in modules_of("reach_ros").items():
        for m in imported_modules(path, "reach_ros"):
            if m in NODES or _top(m) == "reach_cli":
                bad.append(f"{name} imports {m}")
    assert bad == []
    # compose starts the nodes from its table, by name, when it runs
    from reach_ros.compose import NODE_CLASSES
    assert sorted(NODE_CLASSES) == sorted(CORES)
    assert all(v.split(":")[0] in NODES for v in NODE_CLASSES.values())


#: old name -> new module, and names that must be the very same objects through both
MOVED = {
    "reach_cli.ros_client": ("reach_ros.ros_client",
                             ("RosClient", "wait_for_result", "init_for_command", "Terminated")),
    "arm_sim.compose": ("reach_ros.compose", ("main", "node_names", "node_class", "NODE_CLASSES")),
    "xcsf_policy.dagger": ("reach_cli.dagger",
                           ("run_dagger", "run_workspace_dagger", "dagger_round", "select_states",
                            "validation_targets", "RelabelItem", "relabel_item", "DaggerOutcome")),
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_module_names_give_the_moved_objects(old):
    new, names = MOVED[old]
    a, b = importlib.import_module(old), importlib.import_module(new)
    for n in names:
        assert getattr(a, n) is getattr(b, n), n
    with pytest.raises(AttributeError):
        a.no_such_name


@needs_ros
def test_moved_functions_keep_their_old_names():
    from arm_sim import recorder, simulator
    from xcsf_policy import files, runtime
    assert simulator.BagRecorder is recorder.BagRecorder
    import xcsf_policy.node as node
    for n in ("default_policy_path", "highest_saved_version", "latest_saved_policy"):
        assert getattr(node, n) is getattr(files, n)
    for n in ("check_update_bounds", "MAX_ABS_WEIGHT", "MAX_VERSION_JUMP"):
        assert getattr(node, n) is getattr(runtime, n)


@needs_ros
def test_arm_sim_convert_gives_reach_ros_convert():
    from arm_sim import convert as old
    from reach_ros import convert as new
    for n in ("RELIABLE", "STATE_QOS", "LATCHED", "declare_dataclass_parameters",
              "dataclass_from_parameters", "point", "point_xy", "arm_state_cdr", "command_cdr",
              "result_msg", "run_node", "run_nodes", "make_executor", "now_ns_function",
              "JointState"):
        assert getattr(old, n) is getattr(new, n), n
    assert "run_node" in dir(old)
