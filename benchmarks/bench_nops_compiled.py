"""Benchmark of the compiled NOPS planner against the numpy reference and the shipped demonstrations.

For every target of the chosen sets (default T and L):
  * closed loop with the compiled backend (NOPSPlanner.run): wall and CPU time per trajectory, J,
    reach step, and J of the shipped demonstration of the same target (bags/demos_<set>, made by the
    numpy planner): relative difference (J - J_demo) / |J_demo| (negative is better);
  * the time of every command after the first (one receding-horizon re-plan each): median, p99, max.
Baseline, in the same run: the numpy backend on the first --baseline targets of each set (its
closed-loop time and J; the ratio of times).  The numba compile cost is measured in two fresh
processes sharing an empty cache directory: the first compiles (cache=True writes the cache), the
second loads it.  Optional peer (--casadi, needs `pip install casadi`): the fixed-duration open-loop
problem by CasADi/IPOPT, see bench_nops_peer.py.

Run from the repository root:  python benchmarks/bench_nops_compiled.py [--sets T,L] [--limit N]
    [--baseline 2] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402,F401  (one BLAS thread, repository on sys.path)

import numpy as np  # noqa: E402

from arm_sim import ArmParams, bags, make_target_sets  # noqa: E402
from nops_planner import NOPSPlanner, NOPSSettings  # noqa: E402
from nops_planner.demos import DEMO_PREFIX  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

_COMPILE_PROBE = (
    "import time; t0 = time.perf_counter(); import numpy as np\n"
    "from arm_sim import ArmParams, start_state\n"
    "from nops_planner import solve_fixed_duration, NOPSSettings\n"
    "from nops_planner.arm_model import pack_state\n"
    "p = ArmParams(); x0 = pack_state(p, start_state(p))[0]\n"
    "t1 = time.perf_counter()\n"
    "solve_fixed_duration(p, x0, np.array([0.2, 0.5]), [25], NOPSSettings(backend='compiled'))\n"
    "print(time.perf_counter() - t1)\n")


def compile_cost() -> tuple[float, float]:
    """(first call in a process with an empty numba cache, first call with the cache written), s."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        out = []
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, cwd=ROOT,
                               capture_output=True, text=True, check=True)
            out.append(float(r.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


class TimedPlanner(NOPSPlanner):
    """NOPSPlanner recording the wall and CPU time of every command (CPU time, the process's, is the
    figure that other processes on a shared machine disturb least)."""

    def run(self, target, start=None):
        self.command_times, self.command_cpu = [], []
        return super().run(target, start)

    def command(self, state):
        c0, t0 = time.process_time(), time.perf_counter()
        u = super().command(state)
        self.command_times.append(time.perf_counter() - t0)
        self.command_cpu.append(time.process_time() - c0)
        return u


def demo_costs(folder: Path) -> dict:
    """{rounded target: (J, steps)} of the episode bags in folder."""
    out = {}
    if not folder.exists():
        return out
    for d in sorted(folder.iterdir()):
        if d.is_dir() and d.name.startswith(DEMO_PREFIX):
            ep = bags.read_episodes(d)[0]
            out[tuple(np.round(ep.target, 9))] = (float(ep.result.cost), int(ep.result.steps))
    return out


def episode(planner: TimedPlanner, target: np.ndarray) -> dict:
    c0, t0 = time.process_time(), time.perf_counter()
    res = planner.run(target)
    return {"J": float(res.J), "reached": bool(res.reached), "reach_step": res.reach_step,
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "replan_s": planner.command_times[1:], "replan_cpu_s": planner.command_cpu[1:]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="T,L", help="comma-separated target sets (default T,L)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N targets of each set")
    ap.add_argument("--baseline", type=int, default=1,
                    help="numpy-backend baseline on the first N targets of each set (default 1)")
    ap.add_argument("--no-compile-cost", action="store_true", help="skip the compile-cost probe")
    ap.add_argument("--json", default=None, help="also write every figure to this JSON file")
    args = ap.parse_args(argv)

    p = ArmParams()
    fast = NOPSSettings(backend="compiled")
    ref = dataclasses.replace(fast, backend="numpy")
    sets = make_target_sets(p)
    print(f"compiled NOPS benchmark, load average {os.getloadavg()[0]:.2f}")
    figures: dict = {"sets": {}}
    if not args.no_compile_cost:
        first, cached = compile_cost()
        figures["compile_first_call_s"], figures["cached_first_call_s"] = first, cached
        print(f"numba: first call in a fresh process {first:.1f} s (compiling, cache written); "
              f"with the cache {cached:.2f} s")
    planner = TimedPlanner(p, fast)
    planner.run(sets["A"])            # load the compiled kernels before timing
    baseline = TimedPlanner(p, ref)
    all_rows, base_rows = [], []
    for name in args.sets.split(","):
        targets = sets[name][:args.limit]
        demos = demo_costs(ROOT / "bags" / f"demos_{name}")
        rows = []
        print(f"\n{name}: {len(targets)} targets ({len(demos)} shipped demonstrations)")
        print(f"{'#':>3} {'x':>7} {'y':>7} | {'J':>10} {'reach':>5} {'J_demo':>10} {'step':>4} "
              f"{'rel %':>8} | {'wall s':>6} {'cpu s':>6} {'p99 ms':>6} (re-plan CPU)")
        for i, t in enumerate(targets):
            r = episode(planner, t)
            d = demos.get(tuple(np.round(t, 9)))
            r.update(index=i, target=t.tolist(), J_demo=d[0] if d else None,
                     demo_steps=d[1] if d else None)
            r["rel"] = (r["J"] - d[0]) / abs(d[0]) if d else None
            p99 = 1e3 * np.percentile(r["replan_cpu_s"], 99) if r["replan_s"] else 0.0
            print(f"{i:3d} {t[0]:7.3f} {t[1]:7.3f} | {r['J']:10.7f} {r['reach_step'] or 0:5d} "
                  f"{d[0] if d else float('nan'):10.7f} {d[1] if d else 0:4d} "
                  f"{100 * r['rel'] if d else float('nan'):8.4f} | {r['wall_s']:6.3f} "
                  f"{r['cpu_s']:6.3f} {p99:6.2f}", flush=True)
            rows.append(r)
        for i, t in enumerate(targets[:args.baseline]):
            b = episode(baseline, t)
            b.update(set=name, index=i, fast_wall_s=rows[i]["wall_s"], fast_cpu_s=rows[i]["cpu_s"],
                     fast_J=rows[i]["J"])
            print(f"  baseline numpy #{i}: wall {b['wall_s']:.2f} s cpu {b['cpu_s']:.2f} s "
                  f"J {b['J']:.7f} | compiled cpu {rows[i]['cpu_s']:.3f} s "
                  f"(x{b['cpu_s'] / rows[i]['cpu_s']:.0f}), J rel "
                  f"{(rows[i]['J'] - b['J']) / abs(b['J']):+.2e}", flush=True)
            base_rows.append(b)
        figures["sets"][name] = rows
        all_rows += rows
    wall = np.array([r["wall_s"] for r in all_rows])
    cpu = np.array([r["cpu_s"] for r in all_rows])
    replans = np.concatenate([r["replan_s"] for r in all_rows if r["replan_s"]])
    replans_cpu = np.concatenate([r["replan_cpu_s"] for r in all_rows if r["replan_s"]])
    rel = np.array([r["rel"] for r in all_rows if r["rel"] is not None])
    reached = sum(r["reached"] for r in all_rows)
    print(f"\nclosed-loop trajectory over {args.sets} ({len(all_rows)}): wall median {np.median(wall):.3f} s, "
          f"max {wall.max():.2f} s; CPU median {np.median(cpu):.3f} s, max {cpu.max():.2f} s "
          f"(goal: median <= 0.3 s, max <= 3 s)")
    print(f"warm re-plan (every command after the first, {replans.size}): median "
          f"{1e3 * np.median(replans):.2f} ms, p99 {1e3 * np.percentile(replans, 99):.2f} ms, max "
          f"{1e3 * replans.max():.2f} ms; CPU median {1e3 * np.median(replans_cpu):.2f} ms, p99 "
          f"{1e3 * np.percentile(replans_cpu, 99):.2f} ms, max {1e3 * replans_cpu.max():.2f} ms "
          f"(goal p99 <= 2 ms)")
    if rel.size:
        print(f"J vs the shipped demonstrations ({rel.size}): worst {100 * rel.max():+.4f} %, "
              f"best {100 * rel.min():+.4f} %, within +0.1 % or better: "
              f"{int(np.sum(rel <= 1e-3))}/{rel.size}; worse than +0.1 %: "
              f"{[(r['target'], round(100 * r['rel'], 3)) for r in all_rows if r['rel'] is not None and r['rel'] > 1e-3]}")
    print(f"reached: {reached}/{len(all_rows)}")
    if base_rows:
        ratio = np.array([b["cpu_s"] / b["fast_cpu_s"] for b in base_rows])
        print(f"numpy baseline on {len(base_rows)} targets: CPU ratio numpy/compiled "
              f"{', '.join(f'{x:.0f}' for x in ratio)} (median {np.median(ratio):.0f}x)")
    print(f"load average now {os.getloadavg()[0]:.2f}")
    figures.update(baseline=base_rows, settings=fast.to_dict())
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
