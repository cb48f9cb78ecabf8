"""Helpers the tests import (`from helpers import ...`); conftest.py holds only pytest's hooks and
fixtures.  Nothing here starts ROS by itself: the ROS helpers import rclpy when they are used."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# DDS on loopback (what scripts/loopback.sh sets for make test) when pytest is started another way;
# before rclpy loads, below.
_PROFILE = str(ROOT / "config" / "fastdds_loopback.xml")
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", _PROFILE)
os.environ.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", _PROFILE)
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))


def _ros_available() -> bool:
    try:
        import rclpy  # noqa: F401
        import adaptive_reach.msg  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means: no ROS here
        return False
    return True


ROS = _ros_available()
needs_ros = pytest.mark.skipif(not ROS,
                               reason="rclpy or the built adaptive_reach interfaces are absent")

#: The top-level modules of ROS 2 a Python without ROS lacks (reach_cli.checks.ROS_MODULES).
ROS_MODULES = ("rclpy", "adaptive_reach", "rosidl_runtime_py", "rosidl_parser", "rpyutils",
               "std_msgs", "geometry_msgs", "sensor_msgs", "action_msgs", "builtin_interfaces",
               "rcl_interfaces", "visualization_msgs", "ament_index_python",
               "unique_identifier_msgs", "service_msgs", "rclpy_message_converter", "launch",
               "launch_ros")

_BLOCK_ROS = """
import sys
class _NoROS:
    '''A meta-path finder refusing every ROS 2 module, as a Python without ROS would.'''
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {blocked!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, _NoROS())
"""


def run_without_ros(code: str, cwd=None, timeout: float = 120.0, blocked=ROS_MODULES,
                    env=None) -> subprocess.CompletedProcess:
    """`python -c code` in a child process where no ROS 2 module imports (a meta-path finder
    refuses them; the repository is on sys.path)."""
    full_env = dict(os.environ if env is None else env)
    full_env["PYTHONPATH"] = os.pathsep.join([str(ROOT), full_env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-c", _BLOCK_ROS.format(blocked=tuple(blocked)) + code],
                          cwd=cwd, env=full_env, capture_output=True, text=True, timeout=timeout)


class Spinner:
    """Spins an executor in a background thread while a test talks to its nodes.

    The executor is the one the nodes run on in their processes (their class's `executor_kind`,
    else events, as arm_sim.convert.run_node picks it; "single" when they disagree).
    """

    def __init__(self, *nodes, kind=None):
        from arm_sim.convert import make_executor
        kinds = {getattr(n, "executor_kind", "events") for n in nodes}
        self.executor = make_executor(kind or (kinds.pop() if len(kinds) == 1 else "single"))
        for n in nodes:
            self.executor.add_node(n)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.02)

    def add(self, node):
        self.executor.add_node(node)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5)
        # bounded: a stuck callback cannot hang the teardown
        self.executor.shutdown(timeout_sec=5.0)


def wait_for(predicate, timeout=10.0, period=0.005):
    """Poll predicate() until true or timeout; returns its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    return predicate()


def sigkill_when_ready(code: str) -> None:
    """Run `python -c code` until it prints "ready", then SIGKILL it (a recorder killed
    mid-episode)."""
    import signal
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()


def make_sim(tmp_path, mode="lockstep", **extra):
    """An ArmSimNode recording under tmp_path/bags, idle states off unless extra says otherwise."""
    from rclpy.parameter import Parameter
    from arm_sim.node import ArmSimNode
    params = {"mode": mode, "bag_dir": str(tmp_path / "bags"), "idle_rate": 0.0, **extra}
    return ArmSimNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
