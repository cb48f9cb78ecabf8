"""pytest's hooks and the shared fixtures (the helpers tests import are in helpers.py).

DDS stays on loopback: the test command (make test) sources scripts/loopback.sh; when pytest is started
another way, the same settings are applied here before rclpy loads.
"""

import faulthandler
import os
import sys
import threading

import pytest

from helpers import ROS   # first: it keeps DDS on loopback before rclpy loads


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


@pytest.fixture
def ros_context():
    """An initialised rclpy context for one test, shut down afterwards."""
    if not ROS:
        pytest.skip("rclpy or the built adaptive_reach interfaces are absent")
    import rclpy
    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()
