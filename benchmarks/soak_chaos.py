"""Chaos soak: the live system under a stream of goals while its nodes are killed and frozen.

`adaptive-reach bringup` (lockstep, tuner online, each node in its own process: --separate) on a
loopback ROS domain of its own, in a scratch folder; two clients stream goals: Reach actions
(reach_cli.ros_client, alternately to the policy and the planner) and /goal points (which the policy
node drives and the tuner adapts to).  Every 10-20 s (--interval) one node process, drawn at random, is
SIGKILLed or SIGSTOPped for 1-5 s (--freeze) and resumed.  Bringup's supervisor restarts the dead.
Bounded: it stops after --minutes, lets the goals in flight end, stops bringup, then checks every bag
(read, or repaired) and every saved policy version (loads; none lost: every "accepted as version N"
of the tuner's log has its file; none numbered twice).

Printed: goals sent, ended with a result (by outcome), ended with a clear error (by reason), never
ended (no end within the client's --goal-timeout: must be 0), bags written / readable / repaired /
unreadable, versions saved / loadable / lost / duplicated, kills, freezes, restarts, and each
process's RSS at the start and the end.  Exit code 1 when a goal of the issue is missed.

    python benchmarks/soak_chaos.py --minutes 10
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import _common  # noqa: F401  (repo on sys.path, one BLAS thread)
from _common import ROOT


def rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def children(pid: int) -> list[int]:
    out = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            out += [int(x) for x in (task / "children").read_text().split()]
    except OSError:
        pass
    return out


class Bringup:
    """The bringup process, and the node pids it reports (start and restarts) from its output."""

    def __init__(self, argv, env, log_path: Path):
        self.proc = subprocess.Popen(argv, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
        self.pids: dict = {}
        self.restarts = Counter()
        self.gave_up: list = []
        self.log = open(log_path, "w", encoding="utf-8")
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        for line in self.proc.stdout:
            self.log.write(line)
            self.log.flush()
            if line.startswith("bringup: ") and "Ctrl-C stops" in line:
                for name, pid in re.findall(r"(\S+) \(pid (\d+)\)", line):
                    self.pids[name] = int(pid)
                self.ready.set()
            m = re.match(r"bringup: (\S+) restarted \(pid (\d+)\)", line)
            if m:
                self.pids[m.group(1)] = int(m.group(2))
                self.restarts[m.group(1)] += 1
            m = re.match(r"bringup: (\S+) died .* giving up", line)
            if m:
                self.gave_up.append(m.group(1))

    def stop(self, timeout=60.0):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._thread.join(timeout=5)
        self.log.close()


class Tally:
    def __init__(self):
        self.lock = threading.Lock()
        self.sent = 0
        self.results = Counter()     # outcome -> count
        self.errors = Counter()      # reason -> count
        self.never = 0               # no end within the client's timeout
        self.never_details: list = []
        self.in_flight = 0

    def start(self):
        with self.lock:
            self.sent += 1
            self.in_flight += 1

    def end(self, kind: str, what: str):
        with self.lock:
            self.in_flight -= 1
            if kind == "result":
                self.results[what] += 1
            elif kind == "error":
                self.errors[what] += 1
            else:
                self.never += 1
                self.never_details.append(what)


def _short(reason: str) -> str:
    return re.sub(r"\d+(\.\d+)?", "N", reason)[:90]


def reach_client(client, targets, rng, stop, tally, goal_timeout):
    k = 0
    while not stop.is_set():
        target = targets[rng.integers(len(targets))]
        controller = ("policy", "nops")[k % 2]
        k += 1
        tally.start()
        try:
            ok, res = client.reach(target, controller=controller, timeout=goal_timeout)
            if not ok:
                tally.end("error", f"Reach {controller}: {res}")
            else:
                tally.end("result", f"{res.result.outcome or 'none'}" + ("" if res.result.outcome else
                                                                         f" ({_short(res.message)})"))
        except TimeoutError as exc:
            msg = str(exc)
            if "not received in" in msg:
                tally.end("never", f"Reach {controller} ({target[0]:.3f}, {target[1]:.3f}): {msg}")
            else:
                tally.end("error", f"Reach {controller}: {_short(msg)}")
        except Exception as exc:  # noqa: BLE001 - every way a goal can fail is counted with its reason
            tally.end("error", f"Reach {controller}: {type(exc).__name__}: {_short(str(exc))}")
        stop.wait(float(rng.uniform(0.5, 3.0)))     # gaps: the online tuner adapts while the arm is idle


def goal_client(client, targets, rng, stop, tally, goal_timeout, bringup, taken):
    """/goal points, as RViz sends them.  A /goal has no answer of its own: it ends with the
    EpisodeResult of the episode the policy node drives to it, or, for an episode that never
    started (no /arm/reset reply, the simulator not running), the policy node's EpisodeResult of
    episode 0 (outcome aborted or preempted): an end with a clear error.  The policy node
    re-publishes each /goal it takes on /xcsf_policy/goal_accepted (`taken`): one it did not take
    (it was down) is an error at once; one taken by a process that died before the episode started
    (bringup's log reports the restart) can have no result: an error with that reason; any other
    without a result never ended."""
    while not stop.is_set():
        target = targets[rng.integers(len(targets))]
        n, n_taken = len(client.results), len(taken)
        restarts = bringup.restarts["xcsf_policy"]
        try:
            client.publish_goal_to_all(target, settle=0.3, timeout=10.0)
        except RuntimeError as exc:
            tally.start()
            tally.end("error", f"/goal: {_short(str(exc))}")
            stop.wait(1.0)
            continue
        tally.start()
        t_sent = time.monotonic()
        end = t_sent + goal_timeout
        found = None
        was_taken = False
        while time.monotonic() < end and found is None:
            was_taken = was_taken or any(math.isclose(x, target[0], abs_tol=1e-9) and
                                         math.isclose(y, target[1], abs_tol=1e-9) for x, y in taken[n_taken:])
            if not was_taken and time.monotonic() - t_sent > 15.0:
                break
            for r in client.results[n:]:
                if r.controller == "policy" and math.isclose(r.target.x, target[0], abs_tol=1e-9) \
                        and math.isclose(r.target.y, target[1], abs_tol=1e-9):
                    found = r
                    break
            time.sleep(0.02)
        if found is not None and found.episode_id == 0:
            # published by the policy node: the episode never started (the reason is in its log)
            tally.end("error", f"/goal: its episode never started (the policy node's result: "
                               f"{found.outcome})")
        elif found is not None:
            tally.end("result", found.outcome)
        elif not was_taken:
            tally.end("error", "/goal: not taken by the policy node (down or frozen)")
        elif bringup.restarts["xcsf_policy"] != restarts:
            tally.end("error", "/goal: the policy node died before its episode's result (bringup: restarted)")
        else:
            tally.end("never", f"/goal ({target[0]:.3f}, {target[1]:.3f}) sent at {t_sent:.1f}: no result")
        stop.wait(float(rng.uniform(0.5, 3.0)))     # gaps: the online tuner adapts while the arm is idle


def check_bags(bag_dir: Path) -> dict:
    from arm_sim import bags
    out = Counter()
    problems = []
    pattern = re.compile(r"sim_\d{8}_\d{6}_\d+_x[-+]\d+_y[-+]\d+")
    for folder in sorted(p for p in bag_dir.iterdir() if p.is_dir() and pattern.fullmatch(p.name)):
        out["written"] += 1
        if (folder.parent / (folder.name + ".orig")).exists():
            out["repaired by the restarted simulator"] += 1
        try:
            eps = bags.read_episodes(folder)
            out["readable"] += 1
            out["complete episodes"] += sum(e.complete for e in eps)
            out["cut episodes"] += sum(not e.complete for e in eps)
            continue
        except Exception as exc:  # noqa: BLE001
            first = f"{type(exc).__name__}: {exc}"
        try:
            bags.read_episodes(bags.repair_bag(folder))
            out["repaired here"] += 1
        except Exception as exc:  # noqa: BLE001
            out["unreadable"] += 1
            problems.append(f"{folder.name}: {first}; repair: {type(exc).__name__}: {exc}")
    return {**out, "problems": problems[:10]}


def check_versions(versions: Path, tuner_log: Path) -> dict:
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy
    out = Counter()
    problems = []
    numbers = Counter()
    for f in sorted(versions.glob("policy_v*.npz")) if versions.is_dir() else []:
        out["saved"] += 1
        m = re.fullmatch(r"policy_v(\d+)(-\d+)?\.npz", f.name)
        try:
            p = XCSFPolicy.load(f)
            out["loadable"] += 1
            numbers[p.version] += 1
            if m and int(m.group(1)) != p.version:
                problems.append(f"{f.name} holds version {p.version}")
        except PolicyFileError as exc:
            out["corrupt"] += 1
            problems.append(f"{f.name}: {exc}")
    accepted = set()
    if tuner_log.exists():
        accepted = {int(v) for v in re.findall(r"accepted as version (\d+)", tuner_log.read_text(errors="replace"))}
    out["accepted (tuner log)"] = len(accepted)
    out["lost"] = len([v for v in accepted if v not in numbers])
    out["duplicated"] = sum(c - 1 for c in numbers.values() if c > 1)
    return {**out, "problems": problems[:10]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="how long the faults go on (default 10)")
    ap.add_argument("--interval", type=float, nargs=2, default=(10.0, 20.0),
                    help="s between two faults (default 10-20: >= 30 faults in 10 min)")
    ap.add_argument("--freeze", type=float, nargs=2, default=(1.0, 5.0), help="s a frozen node stays stopped")
    ap.add_argument("--kill-share", type=float, default=0.5, help="share of faults that are SIGKILLs")
    ap.add_argument("--goal-timeout", type=float, default=90.0, help="s a client waits for a goal's end")
    ap.add_argument("--mode", default="lockstep", choices=["lockstep", "realtime"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", default="", help="scratch folder (default: a new temporary one, kept)")
    ap.add_argument("--json", default="", help="write the figures here too")
    args = ap.parse_args()
    if not (args.minutes > 0 and 0 < args.interval[0] <= args.interval[1] and 0 < args.freeze[0] <= args.freeze[1]):
        ap.error("--minutes > 0, 0 < --interval LOW <= HIGH, 0 < --freeze LOW <= HIGH")

    import numpy as np
    import rclpy
    from arm_sim import ArmParams, make_target_sets
    from reach_cli.processes import loopback_env
    from reach_cli.ros_client import RosClient

    work = Path(args.dir or tempfile.mkdtemp(prefix="soak_chaos_"))
    bag_dir = work / "bags" / "live"
    versions = work / "policies" / "versions"
    bag_dir.mkdir(parents=True, exist_ok=True)
    domain = 170 + os.getpid() % 60
    env = loopback_env(domain=domain)
    os.environ.update({k: env[k] for k in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
                                           "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    rng = random.Random(args.seed)
    targets = make_target_sets(ArmParams())["T"]
    print(f"soak_chaos: {args.minutes:g} min, faults every {args.interval[0]:g}-{args.interval[1]:g} s, "
          f"mode {args.mode}, ROS domain {domain}, folder {work}", flush=True)

    bringup = Bringup([sys.executable, "-m", "reach_cli.main", "bringup", "--mode", args.mode, "--separate",
                       "--loopback", "--bag-dir", str(bag_dir)], env, work / "bringup.log")
    if not bringup.ready.wait(60):
        bringup.stop()
        print("bringup did not start", file=sys.stderr)
        return 1
    time.sleep(8.0)         # the nodes load (the tuner compiles its kernels)
    names = sorted(bringup.pids)

    def rss_all():
        out = {}
        for name in names:
            pid = bringup.pids.get(name, 0)
            out[name] = (pid, rss_kb(pid))
            for c in children(pid):
                out[f"{name} child {c}"] = (c, rss_kb(c))
        return out

    rss_start = rss_all()
    rclpy.init()
    clients = [RosClient("soak_reach"), RosClient("soak_goal")]
    for c in clients:
        # the clients need no stream of states (1 kHz in lockstep): only results
        for sub in list(c.node.subscriptions):
            if sub.topic_name == "/arm/state":
                c._call(c.node.destroy_subscription, sub)
    from geometry_msgs.msg import PointStamped
    from arm_sim import convert
    taken = []
    clients[1]._call(clients[1].node.create_subscription, PointStamped, "xcsf_policy/goal_accepted",
                                        lambda m: taken.append((m.point.x, m.point.y)), convert.RELIABLE)
    stop = threading.Event()
    tally = Tally()
    threads = [threading.Thread(target=reach_client, args=(clients[0], targets, np.random.default_rng(args.seed + 1),
                                                           stop, tally, args.goal_timeout), daemon=True),
               threading.Thread(target=goal_client, args=(clients[1], targets, np.random.default_rng(args.seed + 2),
                                                          stop, tally, args.goal_timeout, bringup, taken),
                                daemon=True)]
    for t in threads:
        t.start()
    faults = []
    t0 = time.monotonic()
    end = t0 + 60.0 * args.minutes
    try:
        while time.monotonic() < end and bringup.proc.poll() is None:
            wait = rng.uniform(*args.interval)
            if time.monotonic() + wait > end:
                time.sleep(max(0.0, end - time.monotonic()))
                break
            time.sleep(wait)
            name = rng.choice(names)
            pid = bringup.pids.get(name)
            if not pid:
                continue
            if rng.random() < args.kill_share:
                try:
                    os.kill(pid, signal.SIGKILL)
                    faults.append(("kill", name, round(time.monotonic() - t0, 1)))
                except ProcessLookupError:
                    continue
            else:
                stopped = rng.uniform(*args.freeze)
                try:
                    os.kill(pid, signal.SIGSTOP)
                    time.sleep(stopped)
                    os.kill(pid, signal.SIGCONT)
                    faults.append(("freeze", name, round(time.monotonic() - t0, 1), round(stopped, 1)))
                except ProcessLookupError:
                    continue
            print(f"  t={time.monotonic() - t0:6.1f} s {faults[-1][0]} {name} (pid {pid}); goals {tally.sent} "
                  f"sent, {tally.in_flight} in flight", flush=True)
    finally:
        stop.set()
        for t in threads:           # the goals in flight end (or reach their timeout)
            t.join(timeout=args.goal_timeout + 30)
        rss_end = rss_all()
        alive_after = bringup.proc.poll() is None
        for c in clients:
            c.close()
        rclpy.try_shutdown()
        bringup.stop()

    bag_report = check_bags(bag_dir)
    version_report = check_versions(versions, bag_dir / "logs" / "ceps_tuner.log")
    policy_log = bag_dir / "logs" / "xcsf_policy.log"
    unstarted = Counter()
    if policy_log.exists():
        text = policy_log.read_text(errors="replace")
        unstarted.update(_short(m) for m in re.findall(r"without an episode: (.*?); published", text))
    kills = sum(f[0] == "kill" for f in faults)
    freezes = sum(f[0] == "freeze" for f in faults)
    figures = {
        "minutes": round((time.monotonic() - t0) / 60, 1), "kills": kills, "freezes": freezes,
        "faults by node": dict(Counter(f[1] for f in faults)),
        "restarts": dict(bringup.restarts), "gave up": bringup.gave_up, "bringup alive at the end": alive_after,
        "goals sent": tally.sent, "ended with a result": dict(tally.results),
        "ended with a clear error": dict(tally.errors), "never ended": tally.never,
        "never ended, which": tally.never_details[:20],
        "/goals without an episode, why (policy node's log)": dict(unstarted),
        "still in flight": tally.in_flight,
        "bags": bag_report, "versions": version_report,
        "rss kB start": {k: v[1] for k, v in rss_start.items()},
        "rss kB end": {k: v[1] for k, v in rss_end.items()},
        "folder": str(work),
    }
    print(json.dumps(figures, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    ok = (kills + freezes >= 30 or args.minutes < 10) and tally.never == 0 and tally.in_flight == 0 \
        and bag_report.get("unreadable", 0) == 0 and version_report.get("corrupt", 0) == 0 \
        and version_report["lost"] == 0 and version_report["duplicated"] == 0 and not bringup.gave_up
    print(f"soak_chaos: {kills} kills + {freezes} freezes in {figures['minutes']} min; goals: {tally.sent} sent, "
          f"{sum(tally.results.values())} with a result, {sum(tally.errors.values())} with a clear error, "
          f"{tally.never} never ended; bags {bag_report.get('written', 0)} written, "
          f"{bag_report.get('unreadable', 0)} unreadable; versions {version_report.get('saved', 0)} saved, "
          f"{version_report.get('loadable', 0)} loadable, {version_report['lost']} lost, "
          f"{version_report['duplicated']} duplicated; restarts {sum(bringup.restarts.values())}: "
          f"{'goals met' if ok else 'GOALS MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
