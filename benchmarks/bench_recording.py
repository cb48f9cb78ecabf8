#!/usr/bin/env python3
"""Episode recording and the simulator's hot path: Simulator.apply per step with recording off, inline as
before (serialise + write on the loop, fsync every 20-message chunk; the close now adds one fsync),
inline without fsync, on the BagRecorder's thread, and in a recorder process (arm_sim.recorder, the
node's default; its CPU figure is this process's only).

Each episode: reset, --steps steps paced at --period-ms (sleeping between steps releases the GIL, as
rclpy's wait does, so the writer thread works in the gaps), end_episode; the next reset follows once
the bag is closed, as a controller waiting for the EpisodeResult does (--back-to-back: at once, as a
pre-empting reset would: the previous bag's close then overlaps the new episode's first steps).
Figures per mode: apply's own time; 'late' = when the step's state is ready - when it was due (the
sleep's overshoot + any wait for the GIL while the writer thread holds it + apply): the step's jitter,
which apply's time alone hides (sleep() takes the GIL back before it returns); end_episode and reset
times; how long after end_episode the bag is closed (when the node publishes the result).
The baseline is recording off, in the same run.  Goals (issue 8): 100 Hz with p99 jitter <= 1 ms
(--period-ms 10, the default), lockstep >= 1,000 steps/s (--period-ms 1).
Not pinned by default (the writer may use the second core while it releases the GIL); --pin puts the
process on one core.  The load average is printed: this machine has 2 cores and may be shared.
Run: python benchmarks/bench_recording.py [--episodes N] [--steps K] [--period-ms P] [--back-to-back]
     [--pin] [--switch-interval-ms S]
"""

import argparse
import os
import shutil
import sys
import tempfile
import time

import _common
import numpy as np

from arm_sim import ArmParams
from arm_sim import recorder
from arm_sim.simulator import Simulator

MODES = {   # name: (Simulator keyword arguments or None: no recording, messages per chunk)
    "off": (None, 0),
    "inline + fsync per chunk (before)": (dict(background=False, fsync=True), 20),
    "inline, no fsync": (dict(background=False, fsync=False), 20),
    "background": (dict(background=True, fsync=False), 20),
    "process": (dict(background=True, fsync=False, recorder_process=True), 20),
}


def run(p, mode, episodes, steps, period, bag_dir, back_to_back=False):
    """Times in s: [apply, late, end_episode, reset, bag closed after end_episode, close(), CPU]."""
    cpu0 = time.process_time()
    kwargs, flush_every = mode
    sim = Simulator(p, bag_dir=bag_dir if kwargs is not None else None, **(kwargs or {}))
    if sim.recorder is not None:
        sim.recorder.flush_every = flush_every
    us = np.random.default_rng(0).uniform(0.0, 0.05, size=(steps, 6))
    step_t, late_t, end_t, reset_t, closed_t = [], [], [], [], []
    pending = []
    for _ in range(episodes):
        t0 = time.perf_counter()
        sim.reset((-0.3, 0.5), controller="bench")
        reset_t.append(time.perf_counter() - t0)
        due = time.perf_counter()            # the node restarts its timer at a reset
        for k in range(steps):
            due += period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            t0 = time.perf_counter()
            report = sim.apply(us[k], "bench")
            t1 = time.perf_counter()
            step_t.append(t1 - t0)
            late_t.append(t1 - due)
            due = max(due, t0)               # a late step delays the next one, not all the rest
            assert report.finished is None, "the episode ended early: use fewer steps"
        t0 = time.perf_counter()
        _, fut = sim._end("cancelled")        # end_episode, keeping the bag's close Future
        t1 = time.perf_counter()
        end_t.append(t1 - t0)
        fut.add_done_callback(lambda f, t1=t1: closed_t.append(time.perf_counter() - t1))
        pending.append(fut)
        if not back_to_back:
            fut.result(timeout=60)           # a controller waits for the result
    t0 = time.perf_counter()
    sim.close()
    close_t = time.perf_counter() - t0
    assert all(f.done() for f in pending) and (sim.recorder is None or sim.recorder.errors == 0)
    return [np.array(x) for x in (step_t, late_t, end_t, reset_t, closed_t, [close_t],
                                  [time.process_time() - cpu0])]


def ms(x, q=None):
    return f"{(np.max(x) if q == 'max' else np.percentile(x, q)) * 1e3:.3f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=5,
                    help="the modes take turns in this many rounds (a change of the load hits all alike)")
    ap.add_argument("--steps", type=int, default=100, help="steps per episode (< T_max)")
    ap.add_argument("--period-ms", type=float, default=10.0,
                    help="control period the loop is paced at (1 = lockstep goal, 10 = 100 Hz)")
    ap.add_argument("--back-to-back", action="store_true",
                    help="reset at once after end_episode (do not wait for the bag's close)")
    ap.add_argument("--pin", action="store_true", help="pin the process (and its writer thread) to one CPU")
    ap.add_argument("--switch-interval-ms", type=float, default=recorder.SWITCH_INTERVAL * 1e3,
                    help="the GIL switch interval the background recorder sets (arm_sim.recorder."
                         "SWITCH_INTERVAL; 0: Python's default, 5 ms)")
    ap.add_argument("--keep", default="", help="write the bags here (default: a temporary folder, removed)")
    args = ap.parse_args()
    recorder.SWITCH_INTERVAL = args.switch_interval_ms * 1e-3
    pin = _common.pin_one_core() if args.pin else f"not pinned ({len(os.sched_getaffinity(0))} CPUs)"
    print(f"bench_recording: {pin}, {args.episodes} episodes x {args.steps} steps paced at "
          f"{args.period_ms:g} ms{', back to back' if args.back_to_back else ''}, "
          f"Python {sys.version.split()[0]}, GIL switch interval with the "
          f"background recorder {min(recorder.SWITCH_INTERVAL or 1, sys.getswitchinterval()) * 1e3:g} ms, "
          f"load average {os.getloadavg()[0]:.2f}")
    p = ArmParams()
    if args.steps >= p.max_steps:
        ap.error(f"--steps must be below max_steps ({p.max_steps})")
    root = args.keep or tempfile.mkdtemp(prefix="bench_recording_")
    parts = {name: [] for name in MODES}
    try:
        for r in range(args.rounds):
            for i, (name, mode) in enumerate(MODES.items()):
                parts[name].append(run(p, mode, max(1, args.episodes // args.rounds), args.steps,
                                       args.period_ms * 1e-3, os.path.join(root, f"r{r}m{i}"),
                                       args.back_to_back))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    results = {name: [np.concatenate(x) for x in zip(*runs)] for name, runs in parts.items()}
    base, base_late = results["off"][0], results["off"][1]
    rows, ends = [], []
    for name, (step, late, end, reset, lat, drain, cpu) in results.items():
        rows.append([name, ms(step, 50), ms(step, 99), ms(step, "max"),
                     f"{np.median(step) / np.median(base):.2f}x / "
                     f"{np.percentile(step, 99) / np.percentile(base, 99):.2f}x",
                     ms(late, 50), ms(late, 99), ms(late, "max"),
                     f"{np.percentile(late, 99) / np.percentile(base_late, 99):.2f}x", np.sum(late > 1e-3)])
        ends.append([name, ms(end, 50), ms(end, "max"), ms(reset, 50), ms(reset, "max"),
                     f"{ms(lat, 50)} / {ms(lat, 'max')}" if name != "off" else "-", ms(drain, "max"),
                     f"{cpu.sum() / step.size * 1e3:.3f}"])
    print(_common.table(rows, ["recording", "apply median ms", "p99", "max", "vs off (median / p99)",
                               "late median ms", "p99", "max", "late p99 vs off", "late > 1 ms"]))
    print(f"({base.size} steps per mode; late = state ready - step due: the step's jitter)")
    print(_common.table(ends, ["recording", "end_episode median ms", "max", "reset median ms", "max",
                               "bag closed after end_episode (median / max ms)", "close() max ms",
                               "CPU ms per step (all threads)"]))
    print(f"load average now {os.getloadavg()[0]:.2f}")

if __name__ == "__main__":
    main()
