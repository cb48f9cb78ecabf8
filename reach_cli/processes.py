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

from arm_sim.compose import NODE_CLASSES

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
    """The command line running several nodes in one process (arm_sim.compose), each with its own
    parameter overrides (node name -> params; ROS's NODE:NAME:=VALUE prefix)."""
    for name in params_by_node:
        _check_node(name)
    prefixed = {f"{n}:{k}": v for n, p in params_by_node.items() for k, v in (p or {}).items()}
    return _program("compose", "arm_sim.compose") + list(params_by_node) + _ros_args(prefixed)


class NodeProcess:
    """One node as a child process; its output goes to a log file.  With composed (node name ->
    params), those nodes share the one process (arm_sim.compose) and name is the log's name."""

    def __init__(self, name: str, params: Optional[dict] = None, env: Optional[dict] = None,
                 log_dir: Optional[Path] = None, composed: Optional[dict] = None):
        self.name = name
        self.cmd = compose_command(composed) if composed else node_command(name, params)
        self.log_path = None
        self._log_start = 0
        out = subprocess.DEVNULL
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            self.log_path = Path(log_dir) / f"{name}.log"
            # appended to: a later run never replaces an earlier run's log (log() reads this run's part)
            out = open(self.log_path, "a", encoding="utf-8")
            if out.tell():
                out.write("\n")
            out.write(f"==== {name} started {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(self.cmd)}\n")
            out.flush()
            self._log_start = out.tell()
        self.proc = subprocess.Popen(self.cmd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        if out is not subprocess.DEVNULL:
            out.close()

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
