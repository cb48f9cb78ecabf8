#!/usr/bin/env python3
"""NOPS demonstrations through the executor seam: serial, a local process pool, dask.distributed.

generate_demos (nops_planner.demos) for a handful of short movements (a few seconds each to plan) with
jobs=1 (the baseline, in this process), a process pool of 2 (spawn), and a dask LocalCluster bound to
127.0.0.1 with 1 and 2 worker processes (one thread each; the cluster is started before the clock runs,
its start-up is printed apart).  Prints wall time, cost per item, speed-up against serial, whether each
run's bags equal serial's bit for bit, the data moved per item (the pickled work item and result: what
the scheduler ships) and the scheduler's own cost per task (a no-op task, round trip).
Not pinned (the point is using both cores); the load is printed: a busy machine caps the speed-up.
Run: python benchmarks/bench_dask.py [--quick] [--targets N]
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import tempfile
import time
from pathlib import Path

import _common
import numpy as np

CHEAP = np.array([[0.22, 0.50], [0.25, 0.48], [0.28, 0.52], [0.24, 0.44], [0.27, 0.46], [0.20, 0.50],
                  [0.26, 0.53], [0.23, 0.47]])


def loadavg() -> str:
    with open("/proc/loadavg", encoding="ascii") as f:
        return " ".join(f.read().split()[:3])


def close_clients_left_open(distributed) -> None:
    """arm_sim.parallel.make_executor's Client is not closed by executor.shutdown(); close it."""
    for _ in range(10):
        try:
            client = distributed.default_client()
        except ValueError:
            return
        client.close()


def bag_bytes(out: Path) -> list[bytes]:
    return [(d / f"{d.name}.mcap").read_bytes() + (d / "metadata.yaml").read_bytes()
            for d in sorted(p for p in out.iterdir() if p.is_dir())]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 targets")
    ap.add_argument("--targets", type=int, default=None, help=f"how many targets (at most {len(CHEAP)})")
    args = ap.parse_args()
    n = args.targets or (3 if args.quick else 6)
    targets = CHEAP[:max(1, min(n, len(CHEAP)))]

    import distributed
    from arm_sim import ArmParams
    from nops_planner.demos import DemoItem, generate_demos, run_item
    from nops_planner.settings import NOPSSettings

    p = ArmParams()
    print(f"bench_dask: {os.cpu_count()} cores, not pinned, {len(targets)} targets, dask "
          f"{distributed.__version__}; load before {loadavg()}")
    item = DemoItem(1, tuple(map(float, targets[0])), p.to_dict(), NOPSSettings().to_dict())
    t0 = time.perf_counter()
    result = run_item(item)           # also warms this process up (imports) for the serial baseline
    warm = time.perf_counter() - t0
    item_size = len(pickle.dumps(item, protocol=5))
    result_size = len(pickle.dumps(result, protocol=5))
    fn_size = len(pickle.dumps(run_item, protocol=5))

    root = Path(tempfile.mkdtemp(prefix="bench_dask_"))
    rows, reference = [], None
    runs = [("serial (jobs=1)", dict(jobs=1), 0), ("process pool, 2", dict(jobs=2), 0),
            ("dask, 1 worker", None, 1), ("dask, 2 workers", None, 2)]
    overhead = {}
    try:
        for name, kwargs, workers in runs:
            out = root / f"{name.split()[0]}_{workers}"
            start = 0.0
            cluster = None
            if workers:
                t0 = time.perf_counter()
                cluster = distributed.LocalCluster(host="127.0.0.1", n_workers=workers, threads_per_worker=1,
                                                   processes=True, dashboard_address="127.0.0.1:0",
                                                   silence_logs=40)
                cluster.wait_for_workers(workers, timeout=120)   # start-up counts every worker
                start = time.perf_counter() - t0
                kwargs = dict(scheduler=cluster.scheduler_address)
            try:
                t0 = time.perf_counter()
                summary = generate_demos(p, targets, out, show=False, **kwargs)
                wall = time.perf_counter() - t0
                if workers:
                    close_clients_left_open(distributed)
                    with distributed.Client(cluster) as client:
                        client.submit(int, 0, pure=False).result()
                        t0 = time.perf_counter()
                        for k in range(100):
                            client.submit(int, k, pure=False).result()
                        overhead[workers] = (time.perf_counter() - t0) / 100
            finally:
                if cluster is not None:
                    cluster.close()
            assert len(summary["planned"]) == len(targets), summary
            got = bag_bytes(out)
            if reference is None:
                reference, base = got, wall
            solve = [r["solve_time_s"] for r in summary["results"].values()]
            rows.append([name, f"{wall:.1f}", f"{wall / len(targets):.2f}", f"{np.median(solve):.2f}",
                         f"{base / wall:.2f}x", "yes" if got == reference else "NO",
                         f"{start:.1f}" if workers else "-"])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(_common.table(rows, ["executor", "wall (s)", "per item (s)", "median planning per item (s)",
                               "speed-up vs serial", "bags = serial's", "cluster start (s)"]))
    print(f"data moved per item: work item {item_size:,} B pickled (+ the function, by reference, "
          f"{fn_size} B), result {result_size:,} B (NOPSResult: {result[1].commands.shape[0]} commands); "
          f"warm-up plan in this process {warm:.1f} s")
    print("dask scheduler round trip per no-op task: " +
          ", ".join(f"{k} worker{'s' if k > 1 else ''} {v * 1e3:.1f} ms" for k, v in overhead.items()))
    print(f"load after {loadavg()}")


if __name__ == "__main__":
    main()
