#!/usr/bin/env python3
"""The closed loop over ROS: simulator node + policy node (and the planner node) over DDS on loopback.

The nodes run as child processes (reach_cli.processes.NodeProcess, the project's loopback Fast DDS
profile, a domain of this run); a probe node in this process sends Reach goals back to back (four L
targets the shipped policy reaches, in turn) and records every /arm/state and /arm/command with its
header stamp and its arrival time here, and every EpisodeResult.

Realtime (the simulator's wall-clock timer at control_rate):
  rate      steps per second inside episodes, from the ArmState stamps
  jitter    |period - 1/rate| between consecutive ArmState stamps of an episode (ticks only: step >= 1)
  answer    command stamp - stamp of the state it answers (the policy's receive + compute + publish),
            steps >= 1 (step 0 is answered after the /arm/reset reply: printed apart in lockstep)
  seen      arrival of that command at the probe - state stamp (an upper bound of what the simulator
            sees: it includes the probe's own scheduling)
  missed    the simulator's count (sum of EpisodeResult.missed_deadlines): ticks without a fresh command
  CPU       utime + stime of each node's process session over the window, as % of one core
Lockstep (each command advances one control period): steps/s over the whole window (resets included)
and inside episodes, the controller's answer and the simulator's (command stamp -> next state stamp:
its receive + step + publish); for NOPS one or a few episodes (it re-plans at every state).
The baseline of the executor comparison is the EventsExecutor (the nodes' default), in the same run;
ADAPTIVE_REACH_EXECUTOR=single|events chooses a node's executor (reach_ros.convert.run_node); a run
named SIM:CONTROLLER (e.g. events:single) gives the two nodes different ones.
Goals (issue 8): 100 Hz with p99 jitter <= 1 ms and no missed deadline over a minute; lockstep
>= 1,000 steps/s with the policy.  Not pinned (but --pinned): the load is printed.
500 Hz runs set plant.substeps 1 (dt_control 2 ms = the period), so simulated time keeps wall time.
--priority fifo|nice raises the nodes' scheduling (root) to show what the code does on a loaded machine.
--unobserved adds lockstep runs whose probe takes the results only (every state and command then goes
to one reader, not two); --layouts separate,composed (the default: both) runs each realtime and lockstep
loop with the two nodes as two processes and as one (reach_ros.compose: DDS hands their messages over
inside the process; `adaptive-reach bringup --mode lockstep` runs this layout); --pinned adds the separate lockstep loop
with both nodes on one core; --async-baseline one with rmw_fastrtps' asynchronous publication (its
default; reach_ros.convert.run_node makes the nodes synchronous).
Run: python benchmarks/bench_ros_loop.py [--quick] [--duration S] [--duration-500 S] [--lockstep S]
     [--executors events,single,events:single] [--priority normal|nice|fifo] [--no-record]
     [--only rt100,rt500,lockstep,nops] [--no-nops] [--unobserved] [--layouts separate,composed]
     [--pinned] [--async-baseline]
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import _common
import numpy as np

from reach_cli.processes import ROOT, NodeProcess, loopback_env, wait_until

DOMAIN = int(os.environ.get("ROS_DOMAIN_ID") or 110 + os.getpid() % 100)
os.environ.update(loopback_env(domain=DOMAIN))     # before rclpy loads: DDS stays on loopback
POLICY = ROOT / "policies" / "pi_dagger.npz"
TARGET_ROWS = (1, 2, 6, 7)      # L targets pi_dagger reaches at 10 ms and at 2 ms control periods
CLK_TCK = os.sysconf("SC_CLK_TCK")
PUBLICATION_ENV = "RMW_FASTRTPS_PUBLICATION_MODE"   # the nodes default it to SYNCHRONOUS (reach_ros.convert)
STALL_S = 5.0                   # a goal with no answer, state or result for this long is given up


# ---------------------------------------------------------------------------------------------------
# CPU accounting from /proc
# ---------------------------------------------------------------------------------------------------
def _stat_fields(pid) -> list[str]:
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        text = f.read()
    return text[text.rindex(")") + 2:].split()     # fields from 3 (state) on


def session_cpu(sid: int) -> float:
    """CPU seconds (utime + stime) of every live process in session sid (a node and any children)."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            f = _stat_fields(entry)
        except (OSError, ValueError):
            continue
        if int(f[3]) == sid:                          # field 6: session id
            total += int(f[11]) + int(f[12])          # fields 14, 15: utime, stime
    return total / CLK_TCK


def session_threads(sid: int) -> list[int]:
    """Thread ids of every live process in session sid."""
    tids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if int(_stat_fields(entry)[3]) == sid:
                    tids += [int(t) for t in os.listdir(f"/proc/{entry}/task")]
            except (OSError, ValueError):
                continue
    return tids


def raise_priority(sid: int, how: str, tids=None, fifo_priority: int = 20) -> str:
    """Give a node's threads (or tids) SCHED_FIFO ("fifo") or nice -10 ("nice"); returns what was done."""
    done = 0
    for tid in session_threads(sid) if tids is None else tids:
        try:
            if how == "fifo":
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
            else:
                os.setpriority(os.PRIO_PROCESS, tid, -10)
            done += 1
        except OSError:
            continue
    return f"{how} on {done} threads"


def set_affinity(pid: int, cpus: set) -> None:
    """Every thread of process pid on cpus (a thread that ends meanwhile is skipped)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except (ProcessLookupError, PermissionError):
            pass


def pin_loop(node_pids: list) -> None:
    """The nodes' threads on CPU 0; their child processes (the recorder) and this process on CPU 1:
    in lockstep the two nodes take turns, and a wake-up on the same core needs no cross-core
    interrupt."""
    if os.cpu_count() < 2:
        return
    for pid in node_pids:
        set_affinity(pid, {0})
        for child in _children(pid):
            set_affinity(child, {1})
    set_affinity(os.getpid(), {1})


def _children(pid: int) -> list:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            out += [int(c) for c in open(f"/proc/{pid}/task/{task}/children").read().split()]
        except OSError:
            pass
    return out


def self_cpu() -> float:
    t = os.times()
    return t.user + t.system


def machine_busy() -> tuple[float, float, float]:
    """(busy, total, steal) jiffies of all CPUs from /proc/stat (steal: taken by the hypervisor)."""
    with open("/proc/stat", encoding="ascii") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]
    return float(sum(v) - idle), float(sum(v)), float(v[7])


def loadavg() -> str:
    with open("/proc/loadavg", encoding="ascii") as f:
        return " ".join(f.read().split()[:3])


def others_busy(exclude: set) -> list[str]:
    """The other processes using CPU now (name, % of one core over 0.5 s), busiest first."""
    def snap():
        out = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit() and int(entry) not in exclude:
                try:
                    f = _stat_fields(entry)
                    with open(f"/proc/{entry}/cmdline", "rb") as c:
                        cmd = c.read().replace(b"\0", b" ").decode(errors="replace").strip()
                except (OSError, ValueError):
                    continue
                out[entry] = (int(f[11]) + int(f[12]), cmd[:70])
        return out
    a = snap()
    time.sleep(0.5)
    b = snap()
    rows = []
    for pid, (t, cmd) in b.items():
        if pid in a:
            pct = (t - a[pid][0]) / CLK_TCK / 0.5 * 100
            if pct >= 5:
                rows.append((pct, f"{cmd or pid} {pct:.0f} %"))
    return [r for _, r in sorted(rows, reverse=True)]


# ---------------------------------------------------------------------------------------------------
# The probe: sends Reach goals back to back, records states, commands and results
# ---------------------------------------------------------------------------------------------------
class Probe:
    """A node in this process; all of its work runs in one executor thread (no cross-thread races)."""

    def __init__(self, server: str, targets: np.ndarray, observe: bool = True):
        import rclpy
        from rclpy.action import ActionClient
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        from adaptive_reach.action import Reach
        from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand
        from reach_ros import convert

        self.convert, self.Reach = convert, Reach
        self.node = rclpy.create_node("bench_ros_loop_probe")
        self.targets = targets
        self.states: list = []      # (arrival ns, stamp ns, episode id, step)
        self.commands: list = []
        self.results: list = []     # (arrival ns, EpisodeResult)
        self.goals_sent = 0
        self.marks: list = []       # (what, ns): goal sent / accepted / action result, for the turnaround
        self.stalls = 0             # goals given up: no goal response, state or result for STALL_S
        self.last_activity = time.monotonic()
        self.max_goals = 0          # 0: no limit
        self.rejected = 0
        self.driving = False
        self.busy = False
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
        if observe:     # else results only: the loop's messages then go to the two nodes alone
            self.node.create_subscription(ArmState, "arm/state", self._state, deep)
            self.node.create_subscription(MuscleCommand, "arm/command", self._command, deep)
        self.node.create_subscription(EpisodeResult, "arm/episode_result", self._result, convert.RELIABLE)
        self.client = ActionClient(self.node, Reach, f"{server}/reach")
        self.node.create_timer(0.05, self._kick)
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    @staticmethod
    def _ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    def _state(self, msg):
        self.last_activity = time.monotonic()
        self.states.append((time.time_ns(), self._ns(msg.header.stamp), msg.episode_id, msg.step))

    def _command(self, msg):
        self.commands.append((time.time_ns(), self._ns(msg.header.stamp), msg.episode_id, msg.step))

    def _result(self, msg):
        self.results.append((time.time_ns(), msg))

    # ---- goals, back to back ----
    def _kick(self):
        if self.busy and time.monotonic() - self.last_activity > STALL_S:
            # rmw_fastrtps can drop a goal or result response ("failed to send response (timeout)")
            # when the reply reader is not matched yet: give the goal up and send the next one.
            self.stalls += 1
            self.busy = False
        if self.driving and not self.busy and self.client.server_is_ready():
            self._send()

    def _send(self):
        if self.max_goals and self.goals_sent >= self.max_goals:
            return
        goal = self.Reach.Goal()
        goal.target = self.convert.point(self.targets[self.goals_sent % len(self.targets)])
        self.goals_sent += 1
        self.busy = True
        self.last_activity = time.monotonic()
        self.marks.append(("sent", time.time_ns()))
        self.client.send_goal_async(goal).add_done_callback(self._accepted)

    def _accepted(self, fut):
        handle = fut.result()
        self.last_activity = time.monotonic()
        self.marks.append(("accepted", time.time_ns()))
        if not handle.accepted:
            self.rejected += 1
            self.busy = False
            return
        handle.get_result_async().add_done_callback(self._finished)

    def _finished(self, _):
        self.marks.append(("result", time.time_ns()))
        self.busy = False
        if self.driving:
            self._send()

    def close(self):
        self.driving = False
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()


# ---------------------------------------------------------------------------------------------------
# One scenario
# ---------------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What one closed-loop run measured (times in s unless the name says otherwise)."""

    name: str
    window: float
    episodes: int
    reached: int
    steps: int
    in_episode: float                   # s of episode time covered by the ArmState stamps
    periods_us: np.ndarray              # tick-to-tick periods inside episodes
    answer_us: np.ndarray               # command stamp - state stamp (step >= 1)
    seen_us: np.ndarray                 # command arrival here - state stamp (step >= 1)
    first_answer_ms: np.ndarray         # step 0 (answered after the reset service's reply)
    missed: int
    late_seen: int                      # commands seen here after the next state's stamp
    cpu: dict = field(default_factory=dict)     # name -> % of one core
    machine: float = 0.0                # % of all cores busy (everything on the machine)
    load: str = ""
    rejected: int = 0
    turnaround_ms: dict = field(default_factory=dict)   # between two episodes (turnaround())
    steal: float = 0.0                  # % of all cores' time taken by the hypervisor
    stalls: int = 0                     # goals the probe gave up (lost goal/result responses)
    seen_states: float = 1.0            # fraction of the episodes' states that reached the probe
    sim_us: np.ndarray = field(default_factory=lambda: np.zeros(0))   # next state stamp - command stamp


def analyse(name, probe, t0_ns, t1_ns, window, cpu, machine, load) -> Outcome:
    """Episodes that started in [t0, t1) and ended; their states, commands and results."""
    results = {m.episode_id: m for _, m in probe.results}
    states: dict = {}
    current = 0
    for recv, stamp, eid, step in list(probe.states):
        if eid:
            states.setdefault(eid, {})[step] = (recv, stamp)
            current = eid
        elif current and step and step == getattr(results.get(current), "steps", -1) \
                and step not in states[current]:
            # The simulator publishes an episode's last state after ending it: episode id 0, same step.
            states[current][step] = (recv, stamp)
    keep = [e for e, st in states.items() if e in results and 0 in st and t0_ns <= st[0][1] < t1_ns]
    periods, answer, seen, first, late, sim = [], [], [], [], 0, []
    steps, covered, reached, missed = 0, 0.0, 0, 0
    cmds: dict = {}
    for recv, stamp, eid, step in list(probe.commands):
        cmds.setdefault((eid, step), (recv, stamp))
    for e in keep:
        st = states[e]
        r = results[e]
        steps += int(r.steps)
        reached += bool(r.reached)
        missed += int(r.missed_deadlines)
        ks = sorted(st)
        covered += (st[ks[-1]][1] - st[ks[0]][1]) * 1e-9
        for k in ks:
            if k >= 1 and k + 1 in st:
                periods.append((st[k + 1][1] - st[k][1]) / 1e3)
            c = cmds.get((e, k))
            if c is None:
                continue
            if k == 0:
                first.append((c[1] - st[k][1]) / 1e6)
                continue
            answer.append((c[1] - st[k][1]) / 1e3)
            if k + 1 in st:
                sim.append((st[k + 1][1] - c[1]) / 1e3)
            seen.append((c[0] - st[k][1]) / 1e3)
            if k + 1 in st and c[0] > st[k + 1][1]:
                late += 1
    out = Outcome(name, window, len(keep), reached, steps, covered, np.array(periods), np.array(answer),
                  np.array(seen), np.array(first), missed, late, cpu, machine, load, probe.rejected,
                  turnaround(probe, states, keep))
    out.sim_us = np.array(sim)
    out.seen_states = sum(len(states[e]) for e in keep) / max(1, sum(int(results[e].steps) + 1 for e in keep))
    return out


def analyse_unobserved(name, probe, t0_ns, t1_ns, window, cpu, machine, load) -> Outcome:
    """A run whose probe took only the results: episodes whose goal was accepted in [t0, t1); the time
    in an episode counted from the goal's acceptance here to its EpisodeResult's arrival here (so it
    includes the /arm/reset round trip: an upper bound)."""
    accepted = [t for what, t in probe.marks if what == "accepted"]
    steps, covered, reached, missed, n = 0, 0.0, 0, 0, 0
    for arrival, r in probe.results:
        start = max((t for t in accepted if t < arrival), default=None)
        if start is None or not t0_ns <= start < t1_ns:
            continue
        n += 1
        steps += int(r.steps)
        reached += bool(r.reached)
        missed += int(r.missed_deadlines)
        covered += (arrival - start) * 1e-9
    empty = np.zeros(0)
    return Outcome(name, window, n, reached, steps, covered, empty, empty, empty, empty, missed, 0, cpu,
                   machine, load, probe.rejected)


def turnaround(probe, states, keep) -> dict:
    """ms from one episode's last state to the next episode's step-0 state: the whole gap (median, mean,
    max) and its parts (medians): the simulator's EpisodeResult, the Reach result at this client, and
    from there (new goal, accepted, /arm/reset called and answered) to the next step-0 state."""
    result_at = {m.episode_id: t for t, m in probe.results}
    done = [t for what, t in probe.marks if what == "result"]
    gap, part = [], {"last state -> EpisodeResult": [], "EpisodeResult -> Reach result here": [],
                     "Reach result -> next step-0 state": []}
    ids = sorted(keep)
    for e, nxt in zip(ids, ids[1:]):
        last, s0, r = states[e][max(states[e])][1], states[nxt].get(0, (0, 0))[1], result_at[e]
        res = next((t for t in done if t >= r), None)
        if res is None or not s0 or nxt != e + 1:
            continue
        gap.append((s0 - last) / 1e6)
        for k, v in zip(part, (r - last, res - r, s0 - res)):
            part[k].append(v / 1e6)
    if not gap:
        return {}
    out = {"gap median": float(np.median(gap)), "gap mean": float(np.mean(gap)), "gap max": float(np.max(gap))}
    out.update({k: float(np.median(v)) for k, v in part.items()})
    return out


def run_loop(name: str, mode: str, controller: str, executor: str, seconds: float, rate: float = 100.0,
             substeps: int = 5, record: bool = True, episodes: int = 0, log_root: Path = None,
             targets: np.ndarray = None, priority: str = "normal", observe: bool = True,
             extra_env: dict = None, composed: bool = False, pinned: bool = False) -> Outcome:
    """Start the simulator and a controller node, drive episodes for `seconds` (or `episodes`), stop.
    observe=False: the probe takes only the results (analyse_unobserved); extra_env: for both nodes;
    composed: both nodes in one process on one executor (reach_ros.compose; its CPU is shown as the
    simulator's, the controller's as 0); pinned: after the warm-up, every thread of the node processes
    on CPU 0, their children (the recorder) and this process on CPU 1 (restored at the end)."""
    import rclpy
    sim_ex, ctl_ex = executor.split(":") if ":" in executor else (executor, executor)
    env = {**loopback_env(domain=DOMAIN), **(extra_env or {})}
    sim_env = {**env, "ADAPTIVE_REACH_EXECUTOR": sim_ex}
    ctl_env = {**env, "ADAPTIVE_REACH_EXECUTOR": ctl_ex}
    bag_dir = Path(tempfile.mkdtemp(prefix="bench_ros_loop_bags_"))
    log_dir = log_root / name.replace(" ", "_").replace(",", "").replace(":", "-")
    sim_params = {"mode": mode, "control_rate": float(rate), "record": record, "bag_dir": str(bag_dir),
                  "plant.substeps": int(substeps)}
    if controller == "policy":
        ctl_name, ctl_params, server = "xcsf_policy", {"policy_file": str(POLICY)}, "xcsf_policy"
    else:
        ctl_name, ctl_params, server = "nops_planner", {"mode": "lockstep", "plant.substeps": int(substeps)}, \
            "nops_planner"
    if composed:
        nodes = [NodeProcess("arm_sim", env=sim_env, log_dir=log_dir,
                             composed={"arm_sim": sim_params, ctl_name: ctl_params})]
    else:
        nodes = [NodeProcess("arm_sim", sim_params, env=sim_env, log_dir=log_dir),
                 NodeProcess(ctl_name, ctl_params, env=ctl_env, log_dir=log_dir)]
    rclpy.init()
    probe = Probe(server, targets, observe=observe)
    try:
        if not wait_until(lambda: probe.client.server_is_ready() or not all(n.alive() for n in nodes), 60.0) \
                or not all(n.alive() for n in nodes):
            raise RuntimeError(f"{name}: the nodes did not come up; logs in {log_dir}")
        time.sleep(1.0)     # let discovery finish both ways (the server must match our reply readers)
        if priority != "normal":
            # SCHED_FIFO only for a node without the EventsExecutor's busy wait on a pending coroutine
            # (the controller nodes' Reach episodes): a real-time thread spinning would take a core.
            for n, ex in zip(nodes, (sim_ex, ctl_ex)):
                how = priority if (priority == "nice" or n.name == "arm_sim" or ex != "events") else "nice"
                print(f"  {name}: {n.name} {raise_priority(n.pid, how)}", flush=True)
            # The probe too, below the nodes: starved, it would lose states (and time them late).
            own = [int(t) for t in os.listdir(f"/proc/{os.getpid()}/task")]
            print(f"  {name}: probe {raise_priority(0, priority, tids=own, fifo_priority=10)}", flush=True)
        # Warm-up: one whole episode (imports, numba caches, DDS discovery) before the window opens.
        probe.max_goals = 1 + episodes if episodes else 0
        probe.driving = True
        if not wait_until(lambda: len(probe.results) >= 1, 120.0):
            raise RuntimeError(f"{name}: no episode finished during the warm-up; logs in {log_dir}")
        if pinned:
            pin_loop([n.pid for n in nodes])
        t0_ns = probe.results[0][0]        # the next episode starts after this result arrived
        cpu0 = {n.name: session_cpu(n.pid) for n in nodes}
        cpu0["bench (probe)"] = self_cpu()
        busy0, total0, steal0 = machine_busy()
        if episodes:
            wait_until(lambda: len(probe.results) >= 1 + episodes, max(seconds, 600.0))
        else:
            time.sleep(seconds)
        t1_ns = time.time_ns()
        probe.driving = False
        wait_until(lambda: not probe.busy, 30.0)      # the episode running at t1 finishes
        window = (time.time_ns() - t0_ns) / 1e9
        busy1, total1, steal1 = machine_busy()
        cpu = {n.name: (session_cpu(n.pid) - cpu0[n.name]) / window * 100 for n in nodes}
        if composed:
            cpu[ctl_name] = 0.0
        cpu["bench (probe)"] = (self_cpu() - cpu0["bench (probe)"]) / window * 100
        machine = (busy1 - busy0) / max(1.0, total1 - total0) * 100
        out = (analyse if observe else analyse_unobserved)(name, probe, t0_ns, t1_ns, window, cpu, machine,
                                                           loadavg())
        out.steal = (steal1 - steal0) / max(1.0, total1 - total0) * 100
        out.stalls = probe.stalls
        if not all(n.alive() for n in nodes):
            raise RuntimeError(f"{name}: a node died; logs in {log_dir}")
        return out
    finally:
        if pinned:
            set_affinity(os.getpid(), set(range(os.cpu_count())))
        probe.close()
        rclpy.try_shutdown()
        for n in nodes:
            n.stop()
        shutil.rmtree(bag_dir, ignore_errors=True)


# ---------------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------------
def pct(a, q) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


def stats_us(a) -> str:
    """'median / p99 / max' of a sample in microseconds."""
    return f"{pct(a, 50):.0f} / {pct(a, 99):.0f} / {a.max() if a.size else math.nan:.0f}"


def realtime_rows(outs, rates):
    rows = []
    for o, rate in zip(outs, rates):
        jit = np.abs(o.periods_us - 1e6 / rate)
        achieved = 1e6 / o.periods_us.mean() if o.periods_us.size else math.nan
        rows.append([o.name, f"{o.window:.1f} s / {o.in_episode:.1f} s / {o.episodes} ({o.reached} reached)",
                     f"{achieved:.2f}", stats_us(jit), stats_us(o.answer_us), stats_us(o.seen_us),
                     f"{o.missed} ({o.late_seen})",
                     f"{o.cpu['arm_sim']:.1f} / {o.cpu[[k for k in o.cpu if k not in ('arm_sim', 'bench (probe)')][0]]:.1f}"
                     f" / {o.cpu['bench (probe)']:.1f}",
                     f"{o.machine:.0f} % (steal {o.steal:.1f} %), load {o.load}"])
    return rows


def lockstep_rows(outs):
    rows = []
    for o in outs:
        ctl = [k for k in o.cpu if k not in ("arm_sim", "bench (probe)")][0]
        whole = o.steps / o.window
        inside = o.steps / o.in_episode if o.in_episode > 0 else math.nan
        rows.append([o.name, f"{o.window:.1f} s / {o.episodes} ({o.reached} reached)", o.steps,
                     f"{whole:,.0f}", f"{inside:,.0f}", stats_us(o.answer_us) if o.answer_us.size else "-",
                     stats_us(o.sim_us) if o.sim_us.size else "-",
                     f"{np.median(o.first_answer_ms):.0f}" if o.first_answer_ms.size else "-",
                     f"{o.cpu['arm_sim']:.1f} / {o.cpu[ctl]:.1f} / {o.cpu['bench (probe)']:.1f}",
                     f"{o.machine:.0f} % (steal {o.steal:.1f} %), load {o.load}"])
    return rows


def _is_bringup(name: str, composed: bool) -> bool:
    """A run of the configuration `adaptive-reach bringup` starts: the nodes' default executor, not
    pinned, and its layout for the mode (composed in lockstep, separate in realtime)."""
    fields = name.split(", ")
    return fields[1] == "events" and "pinned" not in fields and ("composed" in fields) == composed


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short smoke run (a few seconds per scenario)")
    ap.add_argument("--duration", type=float, default=None, help="s of the 100 Hz runs (default 60)")
    ap.add_argument("--duration-500", type=float, default=None, help="s of the 500 Hz runs (default 20)")
    ap.add_argument("--lockstep", type=float, default=None, help="s of the lockstep policy runs (default 10)")
    ap.add_argument("--nops-episodes", type=int, default=1, help="lockstep NOPS episodes measured")
    ap.add_argument("--executors", default="events,single,events:single",
                    help="node executors to compare: KIND for both nodes, or SIM:CONTROLLER "
                         "(KIND: events, single)")
    ap.add_argument("--nops-executor", default="events", help="executor(s) of the NOPS run (as above)")
    ap.add_argument("--no-record", action="store_true", help="simulator without episode bags")
    ap.add_argument("--priority", default="normal", choices=["normal", "nice", "fifo"],
                    help="node scheduling: normal; nice -10; fifo = SCHED_FIFO 20 (root; a controller "
                         "on the EventsExecutor gets nice instead: it spins during episodes)")
    ap.add_argument("--no-nops", action="store_true", help="skip the lockstep NOPS run")
    ap.add_argument("--only", default="", help="comma list of rt100, rt500, lockstep, nops (default all)")
    ap.add_argument("--unobserved", action="store_true",
                    help="also run each lockstep policy loop with the probe taking only the results")
    ap.add_argument("--layouts", default="separate,composed",
                    help="process layouts of the realtime and lockstep policy loops: separate (two "
                         "processes) and/or composed (the simulator and the policy node in one, "
                         "reach_ros.compose: what `adaptive-reach bringup` runs in lockstep)")
    ap.add_argument("--composed", action="store_true", help=argparse.SUPPRESS)   # both layouts: the default
    ap.add_argument("--pinned", action="store_true",
                    help="also run the separate lockstep loop with both nodes pinned to CPU 0 (every "
                         "thread) and the probe and the recorder process to CPU 1")
    ap.add_argument("--async-baseline", action="store_true",
                    help="also run the lockstep policy loop (events) with rmw_fastrtps' asynchronous "
                         "publication (its default; the nodes choose SYNCHRONOUS)")
    args = ap.parse_args()
    d100 = args.duration or (5.0 if args.quick else 60.0)
    d500 = args.duration_500 or (3.0 if args.quick else 20.0)
    dlock = args.lockstep or (3.0 if args.quick else 10.0)
    executors = [e.strip() for e in args.executors.split(",") if e.strip()]
    layouts = [x.strip() for x in args.layouts.split(",") if x.strip()]
    if not layouts or set(layouts) - {"separate", "composed"}:
        ap.error("--layouts: a comma list of separate, composed")
    comps = tuple(x == "composed" for x in layouts)
    only = {s.strip() for s in args.only.split(",") if s.strip()} or {"rt100", "rt500", "lockstep", "nops"}
    if args.no_nops:
        only.discard("nops")
    record = not args.no_record

    from arm_sim import ArmParams, make_target_sets
    targets = make_target_sets(ArmParams())["L"][list(TARGET_ROWS)]
    log_root = Path(tempfile.mkdtemp(prefix="bench_ros_loop_logs_"))
    print(f"bench_ros_loop: {os.cpu_count()} cores, not pinned{' (but the pinned runs)' if args.pinned else ''}, ROS_DOMAIN_ID {DOMAIN}, DDS on loopback "
          f"(config/fastdds_loopback.xml), simulator recording {'on' if record else 'off'}, "
          f"node scheduling {args.priority}, "
          f"policy {POLICY.name}, targets L{list(TARGET_ROWS)}")
    print(f"load before: {loadavg()}; other busy processes: {'; '.join(others_busy({os.getpid()})) or 'none'}")
    sys.stdout.flush()

    rt, rt_rates = [], []
    for rate, substeps, seconds, key in ((100.0, 5, d100, "rt100"), (500.0, 1, d500, "rt500")):
        if key not in only:
            continue
        for ex in executors:
            for comp in comps:
                name = f"{rate:.0f} Hz, {ex}" + (", composed" if comp else "")
                o = run_loop(name, "realtime", "policy", ex, seconds, rate=rate, substeps=substeps,
                             record=record, log_root=log_root, targets=targets, priority=args.priority,
                             composed=comp)
                rt.append(o)
                rt_rates.append(rate)
                print(f"  done: {name} ({o.window:.0f} s)", flush=True)
    lock = []
    if "lockstep" in only:
        base = [("", True)] + ([(", unobserved", False)] if args.unobserved else [])
        variants = [((", composed" if comp else "") + s, o, None, comp, False) for comp in comps for s, o in base]
        if args.pinned:
            variants += [(f", pinned{s}", o, None, False, True) for s, o in base]
        for ex in executors:
            for suffix, observe, extra, comp, pin in variants + (
                    [(", async", True, {PUBLICATION_ENV: "ASYNCHRONOUS"}, False, False)]
                    if args.async_baseline and ex == "events" else []):
                name = f"policy, {ex}{suffix}"
                lock.append(run_loop(name, "lockstep", "policy", ex, dlock, record=record, log_root=log_root,
                                     targets=targets, priority=args.priority, observe=observe, extra_env=extra,
                                     composed=comp, pinned=pin))
                print(f"  done: lockstep {name}", flush=True)
    if "nops" in only:
        A = make_target_sets(ArmParams())["A"][None, :]
        lock.append(run_loop(f"NOPS, {args.nops_executor}", "lockstep", "nops", args.nops_executor, 0.0,
                             episodes=args.nops_episodes,
                             record=record, log_root=log_root, targets=A, priority=args.priority))
        print("  done: lockstep NOPS", flush=True)

    if rt:
        print("\nRealtime closed loop, simulator + policy node (500 Hz: plant.substeps 1, so dt_control = 2 ms "
              "= the period; 100 Hz: the default 5 x 2 ms)")
        print(_common.table(realtime_rows(rt, rt_rates),
                            ["run", "run / in episodes / episodes", "rate (Hz)", "|jitter| med/p99/max (us)",
                             "answer med/p99/max (us)", "seen here med/p99/max (us)",
                             "missed (late here)", "CPU % sim / policy / probe", "machine busy"]))
        base = {(r, ", ".join(o.name.split(", ")[1:])): o for o, r in zip(rt, rt_rates)}
        for rate in sorted(set(rt_rates)):
            ev = base.get((rate, "events"))
            for ex in executors:
                o = base.get((rate, ex))
                if ev is None or o is None or ex == "events" or not o.periods_us.size:
                    continue
                je = pct(np.abs(ev.periods_us - 1e6 / rate), 99)
                jo = pct(np.abs(o.periods_us - 1e6 / rate), 99)
                print(f"{rate:.0f} Hz {ex} vs events: p99 jitter {jo / je:.2f}x, median answer "
                      f"{pct(o.answer_us, 50) / pct(ev.answer_us, 50):.2f}x, p99 answer "
                      f"{pct(o.answer_us, 99) / pct(ev.answer_us, 99):.2f}x, CPU sim+policy "
                      f"{(sum(o.cpu.values()) - o.cpu['bench (probe)']) / (sum(ev.cpu.values()) - ev.cpu['bench (probe)']):.2f}x")
    if lock:
        print("\nLockstep closed loop (each command advances one 10 ms control period)")
        print(_common.table(lockstep_rows(lock),
                            ["run", "window / episodes", "steps", "steps/s (window)", "steps/s (in episodes)",
                             "answer med/p99/max (us)", "sim: command -> next state (us)",
                             "step 0 answer (ms)", "CPU % sim / ctl / probe",
                             "machine busy"]))
        for o in lock:
            if o.turnaround_ms:
                print(f"between episodes ({o.name}), median ms: " +
                      ", ".join(f"{k} {v:.1f}" for k, v in o.turnaround_ms.items()))
        pe = [o for o in lock if o.name == "policy, events"]
        for o in lock:
            if pe and pe[0].steps and o.name.startswith("policy") and o is not pe[0]:
                print(f"lockstep {o.name} vs events: steps/s {o.steps / o.window / (pe[0].steps / pe[0].window):.2f}x")

    lossy = [f"{o.name}: {100 * o.seen_states:.1f} %" for o in rt + lock if o.seen_states < 0.999]
    if lossy:
        print("states that reached the probe (the rest were lost by it, not by the loop; the periods, rates "
              "and gaps then span the gaps): " + ", ".join(lossy))
    stalled = [f"{o.name}: {o.stalls}" for o in rt + lock if o.stalls]
    if stalled:
        print("goals given up by the probe (a lost goal/result response, 5 s lost each): " + ", ".join(stalled))
    print("\nGoals:")
    g100 = [(o, r) for o, r in zip(rt, rt_rates) if r == 100.0]
    for o, _ in g100:
        p99 = pct(np.abs(o.periods_us - 1e4), 99)
        ok = p99 <= 1000 and o.missed == 0 and o.window >= 60
        print(f"  100 Hz ({o.name}): p99 jitter {p99:.0f} us, {o.missed} missed deadlines in {o.window:.1f} s "
              f"of back-to-back episodes ({o.in_episode:.1f} s inside them) -> {'met' if ok else 'NOT met'}"
              f"{'' if o.window >= 60 else ' (run under a minute)'}"
              f"{'  [the layout bringup runs in realtime]' if _is_bringup(o.name, False) else ''}")
    for o in lock:
        if o.name.startswith("policy") and o.steps:
            r = o.steps / o.window
            print(f"  lockstep >= 1,000 steps/s ({o.name}): {r:,.0f} steps/s over the window, "
                  f"{o.steps / o.in_episode:,.0f} inside episodes -> {'met' if r >= 1000 else 'NOT met'}"
                  f"{'  [the layout bringup runs in lockstep]' if _is_bringup(o.name, True) else ''}")
    print(f"load after: {loadavg()}; node logs in {log_root}")


if __name__ == "__main__":
    main()
