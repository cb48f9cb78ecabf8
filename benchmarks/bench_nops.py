"""Benchmark of the near-optimal planner (NOPS): speed and closed-loop optimality on the learning set L.

For each target of L (the first --targets of them):
  * open loop, default settings: the duration search from the start, and one cold fixed-duration
    solve at its N* (times of an open-loop solve);
  * open loop, tight settings: the same search with tight tolerances; each plan solved is replayed on
    arm_sim's plant (arm_sim.task.rollout, open-loop commands, the episode ends on entry into G) and the
    best task cost J over them is the reference, J_ol;
  * closed loop: NOPSPlanner.run with the chosen settings (J_cl, its reach step, wall time).
The reward is paid at a control step, so J depends on the reach step: the table gives both reach steps
and also J_ol(same step), the best replayed open-loop plan reaching at the closed loop's step (blank if
none does).  Printed: a per-target table, then the median and max time per closed-loop trajectory and
its ratio to the original planner's ~10 minutes per trajectory, the mean open-loop solve time and the
max relative gap (J_cl - J_ol) / |J_ol|.

Run from the repository root:  python benchmarks/bench_nops.py [--targets N] [--replan-every K]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import NamedTuple, Optional

# One core: keep BLAS single-threaded (set before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from arm_sim import ArmParams, make_target_sets, open_loop_policy, rollout, start_state  # noqa: E402
from nops_planner.arm_model import pack_state  # noqa: E402
from nops_planner.inner import solve_fixed_duration  # noqa: E402
from nops_planner.nops import NOPSPlanner, optimal_duration  # noqa: E402
from nops_planner.settings import NOPSSettings  # noqa: E402

PAPER_SECONDS_PER_TRAJECTORY = 600.0   # "one trajectory took about 10 minutes" (PLANT_AND_TASK.md, 6)
TIGHT = {"terminal_tol": 0.01, "tol_rel": 1e-9, "max_iterations": 300, "al_max_outer": 20,
         "duration_rtol": 0.002}


class Replay(NamedTuple):
    """Task cost J and reach step (None if not reached) of open-loop commands run on the plant."""

    J: float
    reach_step: Optional[int]


def replay(params: ArmParams, commands: np.ndarray, target: np.ndarray) -> Replay:
    """Run open-loop commands (K, 6) on arm_sim's plant as an episode (it ends on entry into G)."""
    res = rollout(params, open_loop_policy(commands), target[None, :], max_steps=params.max_steps)
    return Replay(J=float(res.J[0]), reach_step=int(res.steps[0]) if res.reached[0] else None)


def _fmt(value, spec: str) -> str:
    """value formatted with spec, or blanks of the same width when it is None."""
    width = int("".join(c for c in spec.split(".")[0] if c.isdigit()) or 0)
    return format(value, spec) if value is not None else " " * width


def _pct(value):
    return None if value is None else 100.0 * value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=50, help="use the first N targets of L (default 50)")
    ap.add_argument("--replan-every", type=int, default=None, help="override settings.replan_every")
    ap.add_argument("--muscle-law", choices=("linear", "hill"), default="linear")
    ap.add_argument("--no-tight", action="store_true", help="skip the tight open-loop reference")
    ap.add_argument("--json", default=None, help="also write every figure to this JSON file")
    args = ap.parse_args(argv)

    params = ArmParams(muscle_law=args.muscle_law)
    settings = NOPSSettings()
    if args.replan_every is not None:
        settings = dataclasses.replace(settings, replan_every=args.replan_every)
    tight = dataclasses.replace(settings, **TIGHT)
    targets = make_target_sets(params)["L"][:args.targets]
    planner = NOPSPlanner(params, settings)
    x0 = pack_state(params, start_state(params))[0]
    rows = []
    print(f"NOPS benchmark: {len(targets)} L targets, muscle law {params.muscle_law}, "
          f"replan_every {settings.replan_every}, load average {os.getloadavg()[0]:.2f}")
    header = (f"{'#':>3} {'x':>7} {'y':>6} | {'N*':>3} {'t_ol':>6} | {'reach':>5} {'J_ol':>10} | "
              f"{'reach':>5} {'J_cl':>10} {'t_cl':>6} {'cpu':>6} | "
              f"{'gap %':>6} {'J_ol(same)':>10} {'gap %':>6}")
    print(header)
    print("-" * len(header))
    for i, target in enumerate(targets):
        t0 = time.perf_counter()
        fast = optimal_duration(params, target, None, settings)
        t_ol = time.perf_counter() - t0
        t0 = time.perf_counter()
        solve_fixed_duration(params, x0, target, [fast.n_steps], settings)
        t_inner = time.perf_counter() - t0
        cpu0 = time.process_time()
        cl = planner.run(target)
        cpu_cl = time.process_time() - cpu0
        row = {"index": i, "target": target.tolist(), "n_star": fast.n_steps, "t_open_loop_s": t_ol,
               "t_inner_cold_s": t_inner, "J_cl": cl.J, "reach_cl": cl.reach_step,
               "reached": cl.reached, "t_closed_loop_s": cl.solve_time_s, "cpu_closed_loop_s": cpu_cl,
               "duration_s": cl.duration}
        if not args.no_tight:
            ref = optimal_duration(params, target, None, tight)
            replays = {n: replay(params, plan.commands, target) for n, plan in ref.plans.items()}
            best_n = min(replays, key=lambda n: replays[n].J)
            same = [r.J for r in replays.values() if r.reach_step == cl.reach_step]
            row.update({"J_ol": replays[best_n].J, "reach_ol": replays[best_n].reach_step,
                        "n_star_tight": ref.n_steps,
                        "J_ol_same_step": min(same) if same else None})
            row["gap"] = (cl.J - row["J_ol"]) / abs(row["J_ol"])
            row["gap_same_step"] = ((cl.J - row["J_ol_same_step"]) / abs(row["J_ol_same_step"])
                                    if same else None)
        rows.append(row)
        print(f"{i:3d} {target[0]:7.3f} {target[1]:6.3f} | {fast.n_steps:3d} {t_ol:6.2f} | "
              f"{_fmt(row.get('reach_ol'), '5d')} {_fmt(row.get('J_ol'), '10.6f')} | "
              f"{_fmt(cl.reach_step, '5d')} {cl.J:10.6f} {cl.solve_time_s:6.2f} {cpu_cl:6.2f} | "
              f"{_fmt(_pct(row.get('gap')), '6.3f')} {_fmt(row.get('J_ol_same_step'), '10.6f')} "
              f"{_fmt(_pct(row.get('gap_same_step')), '6.3f')}", flush=True)
    t_cl = np.array([r["t_closed_loop_s"] for r in rows])
    t_ol = np.array([r["t_open_loop_s"] for r in rows])
    print()
    cpu_cl = np.array([r["cpu_closed_loop_s"] for r in rows])
    print(f"closed-loop time per trajectory (planner wall time): median {np.median(t_cl):.2f} s, "
          f"max {np.max(t_cl):.2f} s (target <= 10 s); CPU time of the whole episode: median "
          f"{np.median(cpu_cl):.2f} s, max {np.max(cpu_cl):.2f} s; the paper's "
          f"~{PAPER_SECONDS_PER_TRAJECTORY:.0f} s is "
          f"{PAPER_SECONDS_PER_TRAJECTORY / np.median(t_cl):.0f}x the median")
    print(f"load average now {os.getloadavg()[0]:.2f} (other processes on this machine slow wall times)")
    t_in = np.array([r["t_inner_cold_s"] for r in rows])
    print(f"open-loop solve: duration search mean {np.mean(t_ol):.2f} s (max {np.max(t_ol):.2f} s); "
          f"one cold fixed-duration solve at N* mean {np.mean(t_in):.2f} s (max {np.max(t_in):.2f} s)")
    print(f"reached: {sum(r['reached'] for r in rows)}/{len(rows)}")
    if not args.no_tight:
        gaps = np.array([r["gap"] for r in rows])
        worst = int(np.argmax(gaps))
        print(f"closed-loop J vs best open-loop J: max gap {100 * gaps.max():.3f} % (target {worst}), "
              f"mean {100 * gaps.mean():.3f} %, targets over 1 %: "
              f"{[r['index'] for r in rows if r['gap'] > 0.01]}")
        same = [r["gap_same_step"] for r in rows if r["gap_same_step"] is not None]
        if same:
            print(f"same reach step: max gap {100 * max(same):.3f} % over {len(same)} targets")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"settings": settings.to_dict(), "params": params.to_dict(), "rows": rows}, fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
