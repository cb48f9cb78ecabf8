#!/usr/bin/env python3
"""Plant throughput: arm-steps/s (one 2 ms semi-implicit Euler step of one arm) at B = 1 ... 10,000.

Baseline, measured in the same run: a per-arm Python loop calling the B = 1 control step for each arm.
Goals (issue 2): >= 4 M arm-steps/s at B = 1,000 on one core, <= 30 us per step at B = 1.
Run: python benchmarks/bench_plant.py [--law linear|hill] [--seconds S]
"""

import argparse
import time

import _common
import numpy as np

from arm_sim import ArmParams, control_step, start_state


def throughput(p, batch, seconds):
    """(arm-steps/s, us per plant step) of control_step over a batch for about `seconds`."""
    rng = np.random.default_rng(0)
    s = start_state(p, batch)
    u = rng.uniform(0.0, 0.05, size=(batch, 6))
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(10):
            s = control_step(p, s, u)
        n += 10
        dt = time.perf_counter() - t0
        if dt > seconds:
            break
    steps = n * p.substeps
    return batch * steps / dt, dt / steps * 1e6


def per_arm_loop(p, batch, seconds):
    rng = np.random.default_rng(0)
    states = [start_state(p, 1) for _ in range(batch)]
    us = [rng.uniform(0.0, 0.05, size=(1, 6)) for _ in range(batch)]
    n, t0 = 0, time.perf_counter()
    while True:
        for i in range(batch):
            states[i] = control_step(p, states[i], us[i])
        n += 1
        dt = time.perf_counter() - t0
        if dt > seconds:
            break
    return batch * n * p.substeps / dt


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--law", default="linear", choices=["linear", "hill"])
    ap.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    args = ap.parse_args()
    print(f"bench_plant: {_common.pin_one_core()}, muscle law {args.law}")
    p = ArmParams(muscle_law=args.law)
    base = per_arm_loop(p, 100, args.seconds)
    rows = []
    for batch in (1, 100, 1000, 10000):
        rate, us = throughput(p, batch, args.seconds)
        rows.append([batch, f"{rate / 1e6:.2f} M", f"{us:.2f}", f"{rate / base:.1f}x"])
    print(_common.table(rows, ["B", "arm-steps/s", "us per plant step (whole batch)", "vs per-arm loop"]))
    print(f"baseline (per-arm Python loop over 100 arms): {base / 1e6:.3f} M arm-steps/s")
    b1000 = float(rows[2][1].split()[0])
    print(f"goal B=1000 >= 4 M arm-steps/s: {'met' if b1000 >= 4 else 'NOT met'} ({b1000:.2f} M); "
          f"goal B=1 <= 30 us/step: {'met' if float(rows[0][2]) <= 30 else 'NOT met'} ({rows[0][2]} us)")


if __name__ == "__main__":
    main()
