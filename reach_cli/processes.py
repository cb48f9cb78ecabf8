"""Start the project's nodes as child processes (bringup, demo, tests) and stop them cleanly."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

from reach_ros.compose import NODE_CLASSES

ROOT = Path(__file__).resolve().parent.parent
NODES = tuple(NODE_CLASSES)      # arm_sim, nops_planner, xcsf_policy, ceps_tuner


def loopback_env(env: Optional[dict] = None, domain: Optional[int] = None) -> dict:
    """An environment keeping DDS on this machine (the project's Fast DDS loopback profile)."""
    env = dict(os.environ if env is None else env)
    profile = str(ROOT / "config" / "fastdds_loopback.xml")
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = profile
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    return env


def _format_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_format_value(x) for x in v) + "]"
    if isinstance(v, str):
        return v
    return repr(v)


def _check_node(name: str) -> None:
    if name not in NODES:
        raise ValueError(f"unknown node {name!r} (one of {', '.join(NODES)})")


def _program(executable: str, module: str) -> list[str]:
    """The installed `ros2 run adaptive_reach` executable if it is on the PATH, else python -m module."""
    exe = shutil.which(executable)
    return [exe] if exe and Path(exe).parent.name == "adaptive_reach" else [sys.executable, "-m", module]


def _ros_args(params: dict) -> list[str]:
    """--ros-args -p NAME:=VALUE ... (nothing for no parameters)."""
    out = []
    for k, v in params.items():
        out += ["-p", f"{k}:={_format_value(v)}"]
    return ["--ros-args", *out] if out else []


def node_command(name: str, params: Optional[dict] = None) -> list[str]:
    """The command line running node `name` with parameter overrides (ros2 run layout if found)."""
    _check_node(name)
    return _program(name, f"{name}.node") + _ros_args(params or {})


def compose_command(params_by_node: dict) -> list[str]:
    """The command line running several nodes in one process (reach_ros.compose), each with its own
    parameter overrides (node name -> params; ROS's NODE:NAME:=VALUE prefix)."""
    for name in params_by_node:
        _check_node(name)
    prefixed = {f"{n}:{k}": v for n, p in params_by_node.items() for k, v in (p or {}).items()}
    return _program("compose", "reach_ros.compose") + list(params_by_node) + _ros_args(prefixed)


class NodeProcess:
    """One node as a child process; its output goes to a log file.  With composed (node name ->
    params), those nodes share the one process (reach_ros.compose) and name is the log's name."""

    def __init__(self, name: str, params: Optional[dict] = None, env: Optional[dict] = None,
                 log_dir: Optional[Path] = None, composed: Optional[dict] = None,
                 restart_params: Optional[dict] = None):
        self.name = name
        self.params = dict(params or {})
        self.composed = {n: dict(p or {}) for n, p in composed.items()} if composed else None
        #: extra parameters of a restart (restart()): node name -> params (composed) or params
        self.restart_params = restart_params or {}
        self.env = env
        self.cmd = compose_command(self.composed) if composed else node_command(name, self.params)
        self.log_path = None
        self._log_start = 0
        self.starts = 0                 # how many times the process was started (1 + restarts)
        self.started_at = 0.0           # time.monotonic() of the last start
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            self.log_path = Path(log_dir) / f"{name}.log"
        self._spawn("started")
        # log() reads this run's part of the log, restarts included
        self._log_start = self._run_log_start

    def _spawn(self, what: str) -> None:
        out = subprocess.DEVNULL
        self._run_log_start = 0
        if self.log_path is not None:
            # appended to: a later run never replaces an earlier run's log
            out = open(self.log_path, "a", encoding="utf-8")
            if out.tell():
                out.write("\n")
            out.write(f"==== {self.name} {what} {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(self.cmd)}\n")
            out.flush()
            self._run_log_start = out.tell()
        self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.starts += 1
        self.started_at = time.monotonic()
        if out is not subprocess.DEVNULL:
            out.close()

    def restart(self) -> None:
        """Start the process again (after it died) with its parameters plus restart_params."""
        if self.proc.poll() is None:
            raise RuntimeError(f"{self.name} is still running (pid {self.proc.pid})")
        if self.composed:
            params = {n: {**p, **self.restart_params.get(n, {})} for n, p in self.composed.items()}
            self.cmd = compose_command(params)
        else:
            self.cmd = node_command(self.name, {**self.params, **self.restart_params})
        self._spawn(f"restarted ({self.starts})")

    def run_log(self) -> str:
        """What the current process (the last start or restart) wrote to the log."""
        if not self.log_path:
            return ""
        with open(self.log_path, "rb") as fh:
            fh.seek(self._run_log_start)
            return fh.read().decode("utf-8", errors="replace")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        """SIGINT (clean shutdown, bags closed), then SIGTERM, then SIGKILL."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        return self.proc.wait()

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def log(self) -> str:
        """What this process wrote to its log (not the earlier runs' part of the file)."""
        if not self.log_path:
            return ""
        with open(self.log_path, "rb") as fh:
            fh.seek(self._log_start)
            return fh.read().decode("utf-8", errors="replace")


def wait_until(predicate, timeout: float, period: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


#: Respawn backoff (s): the first restart waits RESPAWN_DELAY, each further one twice the last, at most
#: RESPAWN_DELAY_MAX; a process that stayed up HEALTHY_AFTER s counts as healthy and its next death
#: starts from RESPAWN_DELAY again.  After MAX_RESTARTS deaths in a row, each within HEALTHY_AFTER of
#: its start, the supervisor gives up: the node is broken (a bad parameter, a file it cannot read), not
#: unlucky, and restarting it for ever would only fill its log.
RESPAWN_DELAY, RESPAWN_DELAY_MAX, HEALTHY_AFTER, MAX_RESTARTS = 0.5, 8.0, 60.0, 10


class Supervisor:
    """Restarts node processes that die (bringup; ROS 2 launch's respawn with a backoff).

    poll() is called periodically: a dead process is restarted once its backoff delay has passed
    (NodeProcess.restart, which adds the node's restart_params: the resume parameters); each restart
    and a give-up is a line through log().  gave_up lists the nodes given up on (poll() returns them
    too).  Processes being stopped (stop_all) are not restarted.
    """

    def __init__(self, nodes, log=None, delay: float = RESPAWN_DELAY, delay_max: float = RESPAWN_DELAY_MAX,
                 healthy_after: float = HEALTHY_AFTER, max_restarts: int = MAX_RESTARTS,
                 clock=time.monotonic):
        if not (delay > 0 and delay_max >= delay and healthy_after > 0 and max_restarts >= 0):
            raise ValueError("respawn: delay > 0, delay_max >= delay, healthy_after > 0, max_restarts >= 0")
        self.nodes = list(nodes)
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.delay, self.delay_max = float(delay), float(delay_max)
        self.healthy_after, self.max_restarts = float(healthy_after), int(max_restarts)
        self.clock = clock
        self.restarts = {n.name: 0 for n in self.nodes}       # every restart, per node
        self._in_a_row = {n.name: 0 for n in self.nodes}      # deaths without a healthy run between
        self._due: dict = {}                                  # name -> time of the pending restart
        self.gave_up: list = []

    def backoff(self, in_a_row: int) -> float:
        """The delay before the restart following `in_a_row` quick deaths (1 for the first)."""
        return min(self.delay_max, self.delay * 2.0 ** max(0, in_a_row - 1))

    def poll(self) -> list:
        """Restart what died and is due; returns the nodes given up on (new ones and earlier ones)."""
        now = self.clock()
        for n in self.nodes:
            if n.name in self.gave_up or n.alive():
                continue
            if n.name not in self._due:
                code = n.proc.returncode
                healthy = now - n.started_at >= self.healthy_after
                self._in_a_row[n.name] = 1 if healthy else self._in_a_row[n.name] + 1
                k = self._in_a_row[n.name]
                how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                if k > self.max_restarts:
                    self.gave_up.append(n.name)
                    self.log(f"bringup: {n.name} died ({how}) {k} times in a row, each within "
                             f"{self.healthy_after:g} s of its start: giving up on it; its log:\n"
                             f"{n.run_log()[-2000:]}")
                    continue
                wait = self.backoff(k)
                self._due[n.name] = now + wait
                self.log(f"bringup: {n.name} (pid {n.pid}) died after {now - n.started_at:.1f} s ({how}); "
                         f"restarting it in {wait:g} s (restart {self.restarts[n.name] + 1}, "
                         f"{k} in a row of at most {self.max_restarts})")
            elif now >= self._due[n.name]:
                del self._due[n.name]
                n.restart()
                self.restarts[n.name] += 1
                self.log(f"bringup: {n.name} restarted (pid {n.pid})")
        return list(self.gave_up)
