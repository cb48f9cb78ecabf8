#!/usr/bin/env python3
"""The learning curve: success and J / NOPS over T (never trained on) against the planner labels.

Stages add the shipped label folders one after the other: plain cloning of the demonstrations
(bags/demos_L, then bags/demos_W), then DAgger on L and W (bags/dagger_LW/round_01..03), then DAgger
over the whole workspace (bags/dagger_WS/round_NN, as many rounds as are shipped). At each stage
XCSF with the default policy's recipe (`train --profile workspace --seed 0`) and the MLP peer
(scikit-learn's MLPRegressor 512-512-256 on the same standardised inputs; an optional extra,
pip install scikit-learn) learn from exactly the same samples and are rolled out in closed loop on
T and on R (200 targets uniform over the reachable workspace, seed 11). Writes the table, a JSON
file and a plot (default docs/results/learning_curve.{json,png}); `reproduce` shows them in its
report.

    python benchmarks/learning_curve.py [--no-mlp] [--out docs/results/learning_curve]
"""

import argparse
import json
import sys
import time
from datetime import date
from pathlib import Path

import _common
import numpy as np

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.task import random_workspace_targets
from xcsf_policy.policy import train_policy

STAGES = (("cloning: demos L", ["demos_L"], "cloning"),
          ("cloning: + demos W", ["demos_W"], "cloning"),
          ("DAgger on L and W, round 1", ["dagger_LW/round_01"], "dagger"),
          ("DAgger on L and W, round 3", ["dagger_LW/round_02", "dagger_LW/round_03"], "dagger"))


def workspace_rounds() -> list:
    return sorted(p.relative_to(_common.ROOT / "bags").as_posix()
                  for p in (_common.ROOT / "bags" / "dagger_WS").glob("round_*") if p.is_dir())


def read(folder):
    return [e for e in bags.read_episodes(_common.ROOT / "bags" / folder, allow_damaged=False)
            if e.complete or e.labels is not None]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--no-mlp", action="store_true", help="leave the MLP peer out")
    ap.add_argument("--out", default=str(_common.ROOT / "docs" / "results" / "learning_curve"),
                    help="path of the JSON and PNG files, without the suffix")
    a = ap.parse_args()
    from bench_workspace_policy import nops_mean, train_mlp
    mlp = not a.no_mlp
    if mlp:
        try:
            import sklearn  # noqa: F401
        except ImportError:
            print("scikit-learn is not installed: no MLP peer (pip install scikit-learn)")
            mlp = False
    p = ArmParams()
    T = make_target_sets(p)["T"]
    R = random_workspace_targets(p, 200, np.random.default_rng(11))
    nops_T = nops_mean("demos_T")
    stages = list(STAGES) + [(f"DAgger over the workspace, round {i + 1}", [f], "dagger")
                             for i, f in enumerate(workspace_rounds())]
    episodes, rows = [], []
    from xcsf_policy.policy import PolicySettings, samples_from_episodes
    settings = PolicySettings(inputs="relative", error_gain=6.0)
    t_start = time.perf_counter()
    for k, (label, folders, kind) in enumerate(stages):
        for f in folders:
            episodes += read(f)
        n = samples_from_episodes(p, settings, episodes)[0].shape[0]
        row = {"stage": label, "kind": kind, "folders": folders, "samples": int(n)}
        learners = [("xcsf", lambda: train_policy(p, episodes, "workspace", rng=np.random.default_rng(0)))]
        if mlp:
            learners.append(("mlp", lambda: train_mlp(p, episodes, 0)))
        for name, make in learners:
            t0 = time.perf_counter()
            pol = make()
            train_s = time.perf_counter() - t0
            rT, rR = rollout(p, pol, T), rollout(p, pol, R)
            row[name] = {"train_s": train_s, "success_T": float(rT.reached.mean()),
                         "J_T": float(rT.J.mean()), "J_over_nops_T": float(rT.J.mean() / nops_T),
                         "success_R": float(rR.reached.mean())}
        rows.append(row)
        done = time.perf_counter() - t_start
        print(f"[{k + 1}/{len(stages)}] {label}: {n} samples; " + "; ".join(
            f"{name} T {100 * row[name]['success_T']:.1f} % J/NOPS {row[name]['J_over_nops_T']:.3f} "
            f"R {100 * row[name]['success_R']:.1f} %" for name, _ in learners) + f"  ({done:.0f} s)", flush=True)
    headers = ["stage", "samples", "XCSF T", "XCSF J/NOPS T", "XCSF R"] + (
        ["MLP T", "MLP J/NOPS T", "MLP R"] if mlp else [])
    table = []
    for r in rows:
        cells = [r["stage"], r["samples"]]
        for name in ("xcsf",) + (("mlp",) if mlp else ()):
            cells += [f"{100 * r[name]['success_T']:.1f} %", f"{r[name]['J_over_nops_T']:.3f}",
                      f"{100 * r[name]['success_R']:.1f} %"]
        table.append(cells)
    print(_common.table(table, headers))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"date": date.today().isoformat(), "command": "python benchmarks/learning_curve.py",
           "nops_J_T": nops_T, "R": "200 uniform workspace targets, seed 11", "stages": rows}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    from reach_cli.plots import learning_curve_plot
    learning_curve_plot(doc, out.with_suffix(".png"))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
