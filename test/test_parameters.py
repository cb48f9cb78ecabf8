"""Node parameters that work: the planner's nops.* and deadline set at runtime over ROS (validated,
refused with the reason, applied from the next episode), its start-only parameters read-only, and
the config/<node>.yaml files loaded with --ros-args --params-file."""

from pathlib import Path

import pytest

from helpers import ROOT, Spinner, needs_ros, wait_for

pytestmark = [needs_ros, pytest.mark.ros]


@pytest.fixture
def planner(ros_context):
    """The planner node, spun in the background, and a parameter client over DDS (loopback)."""
    from rclpy.parameter_client import AsyncParameterClient
    from nops_planner.node import NOPSPlannerNode
    node = NOPSPlannerNode()
    client_node = ros_context.create_node("test_parameter_client")
    spin = Spinner(node, client_node)
    client = AsyncParameterClient(client_node, "nops_planner")
    assert client.wait_for_services(timeout_sec=20.0)
    yield node, client
    spin.stop()
    for n in (node, client_node):
        n.destroy_node()


def _set(client, **values):
    """set_parameters over ROS: {name: (successful, reason)}."""
    from rclpy.parameter import Parameter
    names = [k.replace("__", ".") for k in values]
    future = client.set_parameters([Parameter(n, value=v) for n, v in zip(names, values.values())])
    assert wait_for(future.done, 20.0), "no answer from the node's set_parameters service"
    return {n: (r.successful, r.reason) for n, r in zip(names, future.result().results)}


def test_planner_settings_set_at_runtime_take_effect_from_the_next_episode(planner):
    node, client = planner
    assert _set(client, nops__replan_every=3, nops__line_search=[1.0, 0.5], deadline=0.01) == {
        "nops.replan_every": (True, ""), "nops.line_search": (True, ""), "deadline": (True, "")}
    assert node.get_parameter("nops.replan_every").value == 3
    assert node.planner.settings.replan_every == 1      # the running episode keeps its settings
    node.start((0.2, 0.5))
    assert node.planner.settings.replan_every == 3
    assert node.planner.settings.line_search == (1.0, 0.5)
    # a second change on top of the first (both stay)
    assert _set(client, nops__t_max=1.5)["nops.t_max"] == (True, "")
    node.start((0.2, 0.5))
    assert (node.planner.settings.t_max, node.planner.settings.replan_every) == (1.5, 3)


@pytest.mark.parametrize("name, value, why", [
    ("nops.t_min", 3.0, "t_min must be below t_max"),          # NOPSSettings' cross-field check
    ("nops.backend", "gpu", "one of"),                          # not a choice
    ("nops.line_search", [0.0], "positive step size"),
    ("nops.replan_every", 0, "out of range"),                  # below its declared range
    ("deadline", -0.5, "finite number of seconds > 0"),
    ("mode", "realtime", "read-only"),                          # start-only
    ("goal_topic", True, "read-only"),
    ("plant.m2", 2.0, "read-only"),
])
def test_invalid_or_read_only_parameters_are_refused_with_the_reason(planner, name, value, why):
    node, client = planner
    before = node.get_parameter(name).value
    settings = node.planner.settings
    ((ok, reason),) = _set(client, **{name.replace(".", "__"): value}).values()
    assert not ok and why in reason, reason
    assert node.get_parameter(name).value == before
    node.start((0.2, 0.5))
    assert node.planner.settings == settings


def test_every_writable_planner_parameter_is_handled_by_the_on_set_callback(planner):
    """Each writable nops.* parameter set to a valid value over ROS is accepted and reaches the
    planner at the next episode; every other parameter is read-only (or ROS's use_sim_time)."""
    import dataclasses
    from nops_planner.settings import NOPSSettings
    node, client = planner
    writable = [n for n in node._parameters if not node.describe_parameter(n).read_only]
    assert set(writable) == {f"nops.{f.name}" for f in dataclasses.fields(NOPSSettings)} | \
        {"deadline", "use_sim_time"}
    defaults = NOPSSettings()
    for f in dataclasses.fields(NOPSSettings):
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            new = not value
        elif isinstance(value, str):
            new = {"backend": "numpy", "derivatives": "fd",
                   "duration_objective": "effort"}.get(f.name)
        elif isinstance(value, tuple):
            new = [1.0, 0.3]
        elif isinstance(value, int):
            new = value + 1
        else:
            new = value * 1.5 if f.name not in ("t_min",) else value * 0.5
        if new is None:
            continue
        choices = f.metadata.get("choices")
        if choices is not None and new not in choices:
            new = [c for c in choices if c != value][0]
        high = f.metadata.get("high")
        number = isinstance(new, (int, float)) and not isinstance(new, bool)
        if high is not None and number and new > high:
            new = type(value)(high)
        ((ok, reason),) = _set(client, **{f"nops__{f.name}": new}).values()
        assert ok, (f.name, new, reason)
        node.start((0.2, 0.5))
        got = getattr(node.planner.settings, f.name)
        assert got == (tuple(new) if isinstance(new, list) else new), f.name


def _node_with_params_file(cls, path: Path):
    """cls built in a context whose arguments are --ros-args --params-file path (as ros2 run passes
    them); the context is shut down with the node."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=ctx)
    return cls(context=ctx), ctx


@pytest.mark.parametrize("name, module, cls", [
    ("nops_planner", "nops_planner.node", "NOPSPlannerNode"),
    ("arm_sim", "arm_sim.node", "ArmSimNode"),
    ("xcsf_policy", "xcsf_policy.node", "XCSFPolicyNode")])
def test_config_parameter_files_load_and_hold_the_defaults(name, module, cls, ros_context,
                                                          tmp_path, monkeypatch):
    """config/<node>.yaml: loaded by --params-file for the node it names; every value it sets is
    the node's declared default (the file shows them, it does not change them); a changed value
    in it reaches the node."""
    import importlib
    import yaml
    monkeypatch.chdir(tmp_path)                             # no bags or versions in the repository
    node_cls = getattr(importlib.import_module(module), cls)
    path = ROOT / "config" / f"{name}.yaml"
    values = yaml.safe_load(path.read_text())[name]["ros__parameters"]
    assert values
    plain = node_cls()
    try:
        defaults = {k: plain.get_parameter(k).value for k in values}
    finally:
        _shutdown(plain)
    node, ctx = _node_with_params_file(node_cls, path)
    try:
        assert {k: node.get_parameter(k).value for k in values} == defaults == values
    finally:
        _shutdown(node, ctx)
    # the file is what sets them: a changed copy changes the node
    key = next(k for k, v in values.items() if isinstance(v, bool))
    changed = tmp_path / f"{name}.yaml"
    flipped = {**values, key: not values[key]}
    changed.write_text(yaml.safe_dump({name: {"ros__parameters": flipped}}))
    node, ctx = _node_with_params_file(node_cls, changed)
    try:
        assert node.get_parameter(key).value is (not values[key])
    finally:
        _shutdown(node, ctx)


def _shutdown(node, ctx=None):
    import rclpy
    if hasattr(node, "shutdown"):
        node.shutdown()
    node.destroy_node()
    if ctx is not None:
        rclpy.try_shutdown(context=ctx)
