"""Shared fixtures: ROS node tests run only where rclpy and the built interfaces import.

DDS stays on loopback: the test command (make test) sources scripts/loopback.sh; when pytest is started
another way, the same settings are applied here before rclpy loads.
"""

import faulthandler
import os
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_loopback.xml"))
os.environ.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_loopback.xml"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))


def _ros_available() -> bool:
    try:
        import rclpy  # noqa: F401
        import adaptive_reach.msg  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means: no ROS here
        return False
    return True


#: A test running longer than this (s) is stuck: its name and every thread's stack (pytest's own frames
#: left out) are printed and the run ends with exit code 1, rather than hanging until CI's time limit.
#: The slowest test takes ~2 min here.
TEST_TIME_LIMIT = float(os.environ.get("ADAPTIVE_REACH_TEST_TIME_LIMIT", "600"))
_STDERR_FD = "adaptive_reach_stderr_fd"


def pytest_configure(config):
    # pytest's capture is suspended between tests: this is the terminal's stderr, not a capture file
    setattr(config, _STDERR_FD, os.dup(2))


def _report_stuck(fd: int, nodeid: str) -> None:
    import traceback
    lines = [f"\n\n{nodeid}: still running after {TEST_TIME_LIMIT:.0f} s; the threads' stacks:\n"]
    names = {t.ident: t.name for t in threading.enumerate()}
    for ident, frame in sys._current_frames().items():
        if ident == threading.get_ident():
            continue
        stack = [f for f in traceback.extract_stack(frame)
                 if not any(p in f.filename for p in ("/_pytest/", "/pluggy/", "<frozen"))]
        lines.append(f"-- thread {names.get(ident, ident)}\n" + "".join(traceback.format_list(stack)))
    os.write(fd, "".join(lines).encode())
    os._exit(1)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A watchdog around each test (setup, call, teardown).  Should the stuck test hold the GIL (inside a
    C call), faulthandler's own thread, which needs none, prints the raw stacks a minute later."""
    fd = getattr(item.config, _STDERR_FD, None)
    if fd is None or TEST_TIME_LIMIT <= 0:
        yield
        return
    timer = threading.Timer(TEST_TIME_LIMIT, _report_stuck, args=(fd, item.nodeid))
    timer.daemon = True
    timer.start()
    faulthandler.dump_traceback_later(TEST_TIME_LIMIT + 60.0, exit=True, file=fd)
    try:
        yield
    finally:
        timer.cancel()
        faulthandler.cancel_dump_traceback_later()


ROS = _ros_available()
needs_ros = pytest.mark.skipif(not ROS, reason="rclpy or the built adaptive_reach interfaces are absent")


class Spinner:
    """Spins an executor in a background thread while a test talks to its nodes.

    The executor is the one the nodes run on in their processes (their class's `executor_kind`, else
    events, as arm_sim.convert.run_node picks it; "single" when they disagree).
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
        self.executor.shutdown(timeout_sec=5.0)    # bounded: a stuck callback cannot hang the teardown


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
    """Run `python -c code` until it prints "ready", then SIGKILL it (a recorder killed mid-episode)."""
    import signal
    import subprocess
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


@pytest.fixture
def ros_context():
    """An initialised rclpy context for one test, shut down afterwards."""
    if not ROS:
        pytest.skip("rclpy or the built adaptive_reach interfaces are absent")
    import rclpy
    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()
