"""The command line's contracts: names and JSON fields other code and checks rely on."""

import json

import numpy as np
import pytest

from helpers import ROOT, run_without_ros
from reach_cli.main import build_parser, main


def test_plan_json_holds_the_contract_fields(tmp_path, capsys):
    out = tmp_path / "plan.json"
    assert main(["plan", "0.2", "0.5", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("target", "J", "reached", "duration", "effort", "solve_time_s", "commands", "hand", "params"):
        assert key in d, key
    assert d["reached"] and len(d["commands"][0]) == 6 and len(d["hand"]) == len(d["commands"]) + 1
    assert "J=" in capsys.readouterr().out


@pytest.mark.slow
def test_train_takes_several_bag_folders_and_the_input_settings(tmp_path, capsys):
    from arm_sim import bags
    from xcsf_policy.policy import XCSFPolicy
    out = tmp_path / "ws.npz"
    relabelled = ROOT / "bags" / "dagger_L" / "round_01"
    assert main(["train", "--bags", str(ROOT / "bags" / "demos_L"), str(ROOT / "bags" / "demos_W"), str(relabelled),
                 "--out", str(out), "--iterations", "3000", "--population", "80", "--inputs", "relative",
                 "--error-gain", "5"]) == 0
    pol = XCSFPolicy.load(out)
    assert pol.settings.inputs == "relative" and pol.settings.error_gain == 5.0
    n_relabelled = len(bags.read_episodes(relabelled))
    assert pol.model.params.max_population == 80 and pol.provenance["episodes"] == 130 + n_relabelled
    assert f"from {130 + n_relabelled} episodes" in capsys.readouterr().out
    assert main(["train", "--bags", str(tmp_path / "nothing"), "--out", str(out)]) == 1


@pytest.mark.slow
def test_evaluate_json_and_map(tmp_path, capsys):
    out, png = tmp_path / "ev.json", tmp_path / "map.png"
    policy = ROOT / "policies" / "pi_dagger.npz"
    assert main(["evaluate", "--controller", f"policy:{policy}", "--targets", "L", "--json", str(out),
                 "--map", str(png), "--grid", "9"]) == 0
    d = json.loads(out.read_text())
    assert d["n"] == 50 and len(d["episodes"]) == 50
    for key in ("target", "J", "reached", "duration", "effort", "commands"):
        assert key in d["episodes"][0], key
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "success" in capsys.readouterr().out


def test_unreachable_target_is_a_clear_error(capsys):
    assert main(["plan", "1.5", "1.5"]) == 1
    assert "reachable" in capsys.readouterr().err


@pytest.mark.slow
def test_tune_writes_a_policy_and_iteration_costs(tmp_path):
    out, js = tmp_path / "t.npz", tmp_path / "t.json"
    policy = ROOT / "policies" / "pi0.npz"
    assert main(["tune", "--method", "lceps", "--policy", str(policy), "--targets", "A", "--iterations", "2",
                 "--samples", "10", "--sigma2-init", "0.001", "--out", str(out), "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert len(d["iterations"]) == 2 and {"best_cost", "mean_cost", "elapsed"} <= set(d["iterations"][0])
    assert {"targets", "L"} <= set(d["before"]) and {"targets", "L"} <= set(d["after"])
    from xcsf_policy.policy import XCSFPolicy
    assert XCSFPolicy.load(out).version == XCSFPolicy.load(policy).version + 1


@pytest.mark.parametrize("profile, weighting, goal_weight, elite, sigma2", [
    (None, "protected", 0.2, 0.2, 0.001), ("paper", "binary", 0.0, 0.8, 0.1)])
@pytest.mark.slow
def test_tune_takes_its_settings_from_the_profile(tmp_path, profile, weighting, goal_weight, elite, sigma2):
    """tune's defaults are the measured profile's; --profile paper gives Marin & Sigaud's; an option
    given explicitly wins over either."""
    js = tmp_path / "t.json"
    argv = ["tune", "--policy", str(ROOT / "policies" / "pi_dagger.npz"), "--targets", "A",
            "--iterations", "1", "--samples", "6", "--out", str(tmp_path / "t.npz"), "--json", str(js)]
    assert main(argv + ([] if profile is None else ["--profile", profile])) == 0
    d = json.loads(js.read_text())
    assert (d["profile"], d["weighting"], d["goal_weight"]) == (profile or "default", weighting, goal_weight)
    assert d["targets"] == "A"
    assert d["cem"]["elite_fraction"] == elite and d["cem"]["n_samples"] == 6
    assert d["cem"]["sigma2_init"] == sigma2
    assert main(argv + ["--weighting", "share", "--elite-fraction", "0.5"]) == 0
    d = json.loads(js.read_text())
    assert d["weighting"] == "share" and d["cem"]["elite_fraction"] == 0.5


def test_train_workspace_dagger_writes_its_rounds_and_labels(tmp_path, capsys):
    out = tmp_path / "ws.npz"
    assert main(["train", "--profile", "workspace", "--bags", str(ROOT / "bags" / "demos_L"), "--out", str(out),
                 "--workspace-dagger", "1", "--targets-per-round", "2", "--max-states", "3", "--iterations",
                 "1000", "--condense", "200", "--members", "2", "--population", "40", "--jobs", "1"]) == 0
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(out)
    assert pol.provenance["profile"] == "workspace" and pol.provenance["members"] == 2
    assert [r["round"] for r in pol.provenance["workspace_dagger"]] == [0, 1]
    assert (tmp_path / "ws.npz.round1.npz").exists()
    from arm_sim import bags
    assert 0 < len(bags.read_episodes(tmp_path / "ws.npz.relabelled" / "round_01")) <= 2
    assert "kept round" in capsys.readouterr().out


@pytest.mark.slow
def test_train_workspace_dagger_continues_from_an_initial_policy(tmp_path, capsys):
    """--initial: round 0 is the given policy (not retrained); --initial alone is refused."""
    small = ["--profile", "workspace", "--bags", str(ROOT / "bags" / "demos_L"), "--iterations", "1000",
             "--condense", "200", "--members", "2", "--population", "40", "--jobs", "1"]
    first = tmp_path / "first.npz"
    assert main(["train", *small, "--out", str(first)]) == 0
    out = tmp_path / "next.npz"
    assert main(["train", *small, "--out", str(out), "--seed", "1", "--workspace-dagger", "1",
                 "--targets-per-round", "2", "--max-states", "3", "--initial", str(first)]) == 0
    from xcsf_policy.policy import XCSFPolicy
    rounds = XCSFPolicy.load(out).provenance["workspace_dagger"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[0]["train_time_s"] < 0.5
    np.testing.assert_array_equal(XCSFPolicy.load(tmp_path / "next.npz.round0.npz").get_param_vector(),
                                  XCSFPolicy.load(first).get_param_vector())
    assert main(["train", *small, "--out", str(tmp_path / "x.npz"), "--initial", str(first)]) != 0
    assert "--initial" in capsys.readouterr().err


@pytest.mark.slow
def test_tune_threads_do_not_change_the_result(tmp_path, capsys):
    policy = ROOT / "policies" / "pi_dagger.npz"
    runs = []
    for threads in ("1", "2"):
        out, js = tmp_path / f"g{threads}.npz", tmp_path / f"g{threads}.json"
        assert main(["tune", "--method", "gceps", "--policy", str(policy), "--targets", "T", "--iterations", "1",
                     "--samples", "24", "--sigma2-init", "0.001", "--threads", threads, "--out", str(out),
                     "--json", str(js)]) == 0
        d = json.loads(js.read_text())
        assert d["threads"] == int(threads)
        from xcsf_policy.policy import XCSFPolicy
        runs.append((d["iterations"][0]["best_cost"], d["after"]["targets"]["J"],
                     XCSFPolicy.load(out).get_param_vector()))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    assert (runs[0][2] == runs[1][2]).all()
    assert main(["tune", "--policy", str(policy), "--threads", "0", "--out", str(tmp_path / "x.npz")]) == 1
    assert "--threads must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["bag", "info", str(ROOT / "bags" / "demos_L" / "demo_00001_x-0015_y+0335")]])
def test_bag_info_lists_the_episode(argv, capsys):
    assert main(argv) == 0
    assert "episode 1" in capsys.readouterr().out


@pytest.mark.slow
def test_reproduce_writes_the_report_results_and_figures(tmp_path):
    out = tmp_path / "run"
    assert main(["reproduce", "--profile", "smoke", "--out", str(out)]) == 0
    d = json.loads((out / "results.json").read_text())
    assert {"nops", "experiment1", "dagger_rounds", "experiment2", "experiment3", "timing"} <= set(d)
    assert d["nops"]["L"]["success"] == 1.0
    chosen = [r for r in d["dagger_rounds"] if r["chosen"]]
    assert len(chosen) == 1 and chosen[0]["L"]["success"] >= d["dagger_rounds"][0]["L"]["success"]
    assert d["experiment1"]["dagger_L"]["success"] > 0.8
    # the workspace policy (issue 7): trained on L and W, round by round, T held out and reported
    ws = d["workspace_rounds"]
    assert ws and [r["round"] for r in ws] == list(range(len(ws))) and sum(r["chosen"] for r in ws) == 1
    assert {"L", "W", "T"} <= set(ws[0]) and ws[0]["W"]["n"] == 80 and ws[0]["T"]["n"] == 94
    assert {"workspace_L", "workspace_T"} <= set(d["experiment1"])
    # the shipped default policy beside the run's own trainings
    assert d["experiment1"]["default_L"]["success"] == 1.0 and d["experiment1"]["default_T"]["n"] == 94
    assert (out / "map_default.png").exists() and "shipped default" in (out / "report.md").read_text()
    assert {f"{m}_{t}" for m in ("lceps", "lceps-protected", "lceps-share", "lceps-exclusive", "gceps",
                                 "lceps-protected-from-workspace", "lceps-protected-from-default")
            for t in "AB"} | {"nops"} == set(d["experiment2"])
    assert d["experiment2"]["lceps-protected-from-default_B"]["start"] == "default"
    assert d["experiment2"]["lceps-protected-from-default_B"]["iterations"] == d["settings"]["default_ceps_iterations"]
    assert d["experiment2"]["lceps-protected-from-workspace_B"]["start"] == "workspace"
    assert d["experiment2"]["lceps-protected-from-workspace_B"]["iterations"] == d["settings"]["workspace_ceps_iterations"]
    runs = d["experiment3"]["runs"]
    assert {"gceps_from_dagger", "lceps_from_dagger", "lceps-active_from_dagger",
            "lceps-active-protected_from_dagger", "gceps_from_pi0", "lceps-active_from_pi0",
            "gceps_from_default"} == set(runs)
    assert runs["lceps-active-protected_from_dagger"]["weighting"] == "protected"
    for r in runs.values():   # equal episode budgets, a curve from the start to the end
        assert r["curve"][0]["episodes"] == 0 and r["curve"][-1]["iteration"] == r["iterations"]
        # within one iteration of the budget (an LCEPS iteration whose mean episode matched no
        # classifier costs that one episode only)
        assert r["episodes"] <= d["experiment3"]["episodes_per_run"] + d["settings"]["samples"] + 2 + \
            d["experiment3"]["targets"]
    for png in ("map_pi0.png", "map_dagger.png", "map_dagger_minus_pi0.png", "paths_speeds.png",
                "map_workspace.png", "map_workspace_minus_pi0.png",
                "cost_vs_time.png", "map_lceps_B_minus_dagger.png", "map_gceps_A_minus_dagger.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    report = (out / "report.md").read_text()
    assert "Experiment 1" in report and "Table II" in report and "Fig. 7" in report and "round by round" in report
    assert "The workspace policy" in report
    assert "Tuning cost per episode" in report and "default" in report
    # adaptation to a changed arm (issue 20): one change at a tiny budget, its figures and section
    ca = d["changed_arm"]
    assert ca["policy"] == "default" and [row["spec"] for row in ca["rows"]] == ["payload=1"]
    row = ca["rows"][0]
    assert {"before", "after_change", "after_adaptation", "model_based", "model_free"} <= set(row)
    assert row["after_change"]["J_mean"] > row["before"]["J_mean"]        # the payload costs
    assert 10 <= row["model_based"]["real_episodes"] <= 50 and row["model_free"]["real_episodes"] > 0
    assert row["model_based"]["identification"]["change"]["payload_kg"] == pytest.approx(1.0, rel=0.05)
    assert "## Adaptation to a changed arm" in report and "payload 1 kg" in report
    assert (out / "changed_arm.png").read_bytes()[:4] == b"\x89PNG" and d["timing"]["changed_arm_s"] > 0
    if (ROOT / "docs" / "results" / "learning_curve.json").exists():     # shipped: its section and plot
        assert "## Learning curve" in report and (out / "learning_curve.png").exists()
        assert d["learning_curve"]["stages"][0]["kind"] == "cloning"


def test_an_iteration_without_costs_reads_as_skipped():
    from reach_cli.cmd_reproduce import cost_text
    assert cost_text(float("nan"), float("nan")) == "no classifier matched: target skipped"
    assert cost_text(-0.001, 0.002) == "best -0.00100 mean +0.00200"
    assert cost_text(-0.001, float("nan")) == "best -0.00100"


@pytest.mark.slow
def test_reproduce_trainings_in_worker_processes_equal_in_process_training(tmp_path):
    """reproduce --jobs N: a training run in a worker process (its policy handed back as a file) is the
    policy in-process training gives, relative inputs and a set population included."""
    import numpy as np
    from arm_sim import ArmParams, make_target_sets
    from reach_cli.cmd_reproduce import _Trainings
    from xcsf_policy.policy import PolicySettings
    p = ArmParams()
    L = make_target_sets(p)["L"]
    demos = [ROOT / "bags" / "demos_L"]
    relabels = sorted((ROOT / "bags" / "dagger_L").glob("round_[0-9][0-9]"))[:1]
    policies = {}
    for jobs in (1, 2):
        trainings = _Trainings(p, jobs, tmp_path / f"jobs{jobs}")
        try:
            trainings.submit("plain", demos, [], 3000, 7)
            trainings.submit("relative", demos, relabels, 3000, 7, settings=PolicySettings(inputs="relative"),
                             population=300)
            policies[jobs] = {k: trainings.get(k)[0] for k in ("plain", "relative")}
        finally:
            trainings.close()
    for k in ("plain", "relative"):
        a, b = policies[1][k].to_arrays(), policies[2][k].to_arrays()
        assert a.keys() == b.keys() and all(np.array_equal(a[n], b[n]) for n in a)
    assert policies[2]["relative"].settings.relative and policies[2]["relative"].n_classifiers <= 300
    assert not policies[2]["plain"].settings.relative


class _Future:
    def __init__(self, value=None):
        self.value = value

    def done(self):
        return self.value is not None

    def result(self):
        return self.value


class _Handle:
    """A ClientGoalHandle whose first result request is lost; later ones are answered at once."""

    def __init__(self, status_after=0.05, answer=None):
        import time
        self.t0, self.status_after, self.requests = time.monotonic(), status_after, 0
        self.answer = answer

    @property
    def status(self):
        import time
        return 4 if time.monotonic() - self.t0 >= self.status_after else 2   # SUCCEEDED, else EXECUTING

    def get_result_async(self):
        self.requests += 1
        return _Future() if self.requests == 1 else _Future(self.answer)


def test_a_lost_result_is_asked_for_again_once_the_goal_is_over():
    """reach_cli.ros_client.wait_for_result: a result response lost to DDS discovery (rmw_fastrtps
    drops a reply to a reader it has not matched) is asked for again once the goal's status is
    terminal; an expired goal (status unknown) and no answer at all are clear errors."""
    import time
    from types import SimpleNamespace
    from reach_cli import ros_client
    call = lambda fn: fn()     # noqa: E731
    h = _Handle(answer=SimpleNamespace(status=4, result="done"))
    t0 = time.monotonic()
    assert ros_client.wait_for_result(h, call, 5.0).result == "done"
    assert h.requests == 2 and time.monotonic() - t0 < 3.0     # asked again ~0.2 s after SUCCEEDED, not 5 s
    with pytest.raises(TimeoutError, match="no longer knows"):
        ros_client.wait_for_result(_Handle(answer=SimpleNamespace(status=0, result=None)), call, 5.0)
    never = _Handle(status_after=1e9)
    never.get_result_async = lambda: _Future()
    with pytest.raises(TimeoutError, match="not received in 0.3 s"):
        ros_client.wait_for_result(never, call, 0.3)


def _subparsers():
    import argparse
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def _option_help(help_text: str, option: str) -> str:
    """The lines of --help text that describe option (its line and the indented ones after it)."""
    lines = help_text.splitlines()
    out = []
    for i, line in enumerate(lines):
        if line.strip().startswith(option + " ") or line.strip() == option or \
                line.strip().startswith(option + ","):
            out.append(line)
            for nxt in lines[i + 1:]:
                if not nxt.startswith(" " * 8):      # the next option's line, or the end
                    break
                out.append(nxt)
            break
    return " ".join(x.strip() for x in out)


def test_every_help_shows_the_defaults_and_describes_every_argument():
    """--help of every command: an option that takes a value and has a default says it, and every
    argument (goal's X and Y too) has a description."""
    missing_default, undescribed = [], []
    for name, sub in _subparsers().items():
        text = sub.format_help()
        for action in sub._actions:
            if not action.help and action.dest != "help":
                undescribed.append(f"{name} {action.dest}")
            if not action.option_strings or action.nargs == 0 or action.default in (None, "", []):
                continue
            if "default" not in _option_help(text, action.option_strings[-1]).lower():
                missing_default.append(f"{name} {action.option_strings[-1]}")
    assert not missing_default, missing_default
    assert not [u for u in undescribed if not u.startswith(("reproduce ",))], undescribed
    helps = {name: sub.format_help() for name, sub in _subparsers().items()}
    assert "(default: policies/pi_trained.npz)" in _option_help(helps["train"], "--out")
    assert "policies/pi_workspace.npz" in _option_help(helps["tune"], "--policy")
    assert "default: B" in _option_help(helps["tune"], "--targets")
    assert "default" in _option_help(helps["tune"], "--weighting")
    assert "(default: 120)" in _option_help(helps["goal"], "--timeout")
    assert "target x in m" in helps["goal"] and "target y in m" in helps["goal"]
    assert "(default: realtime)" in _option_help(helps["bringup"], "--mode")


def test_plan_help_states_the_planner_s_default_replan_interval():
    from nops_planner.settings import NOPSSettings
    text = _option_help(_subparsers()["plan"].format_help(), "--replan-every")
    assert f"(default: {NOPSSettings().replan_every}," in text


def test_version_matches_the_package_files(capsys):
    import re
    from reach_cli import __version__
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"adaptive-reach {__version__}"
    assert f"<version>{__version__}</version>" in (ROOT / "package.xml").read_text()
    assert re.search(rf'version="{re.escape(__version__)}"', (ROOT / "setup.py").read_text())


def test_demo_and_reproduce_say_what_they_run():
    """`make demo` runs reproduce --profile quick and `make live-demo` the live demo: the helps say so,
    and reproduce is not labelled partial."""
    makefile = (ROOT / "Makefile").read_text()
    assert "\ndemo: setup\n\t@$(RUN) adaptive-reach reproduce --profile quick" in makefile
    assert "\nlive-demo: setup\n\t@$(RUN) adaptive-reach demo\n" in makefile
    top = build_parser().format_help()
    subs = _subparsers()
    demo, reproduce = subs["demo"].description, subs["reproduce"].description
    assert "live-demo" in demo and "`make demo` runs reproduce" in demo and "ROS" in demo
    assert "make demo" in reproduce and "--profile quick" in reproduce
    assert "partial" not in reproduce and "partial" not in top


def _result(outcome, reached=False):
    from types import SimpleNamespace
    return SimpleNamespace(episode_id=3, controller="policy", policy_version=1, outcome=outcome,
                           target=SimpleNamespace(x=0.2, y=0.5), cost=0.001, duration=2.0, effort=0.01,
                           final_distance=0.05, missed_deadlines=0, bag_path="bags/x", reached=reached)


@pytest.mark.parametrize("outcome, code, hint", [
    ("reached", 0, ""), ("timeout", 3, "time limit"), ("time_limit", 3, "time limit"),
    ("preempted", 4, "another goal"), ("cancelled", 4, "cancelled"), ("aborted", 1, "did not end")])
def test_goal_exits_non_zero_with_a_hint_unless_the_episode_reached(outcome, code, hint, capsys,
                                                                   monkeypatch):
    """goal's exit code says how the episode ended (0 only when it reached), through the whole
    command with the ROS client stood in for."""
    import argparse
    from reach_cli import cmd_goal

    class Client:
        cancelled_goal = False

        def wait_for_simulator(self, timeout):
            return True

        def reach(self, target, controller, timeout):
            from types import SimpleNamespace
            return True, SimpleNamespace(result=_result(outcome, outcome == "reached"))

    args = argparse.Namespace(x=0.2, y=0.5, controller="policy", topic=False, timeout=5.0)
    assert cmd_goal._run(args, Client(), (0.2, 0.5)) == code
    out, err = capsys.readouterr()
    assert f": {outcome}, J=" in out
    if code:
        assert f"not reached ({outcome})" in err and hint in err
    else:
        assert err == ""


def test_bag_info_on_a_folder_prints_a_summary_first(capsys):
    """`bag info` on a folder of bags: totals, then the first files; --verbose: every episode.  The
    README's example on the shipped bags works from a fresh clone."""
    folder = ROOT / "bags" / "demos_L"
    assert "adaptive-reach bag info bags/demos_L" in (ROOT / "README.md").read_text()
    assert main(["bag", "info", str(folder)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) <= 20
    assert "50 bag files" in out[0] and "50 complete, 0 cut short, 0 damaged" in out[0]
    assert "50 with a result, 50 reached" in out[1] and "nops (50)" in out[1]
    assert out[2].startswith("  J: mean -0.008")
    assert "first 10 of 50 bag files" in out[4] and sum("demo_000" in line for line in out) == 10
    assert main(["bag", "info", str(folder), "--verbose"]) == 0
    verbose = capsys.readouterr().out
    assert all(f"episode {i}:" in verbose for i in range(1, 51))
    assert main(["bag", "info", str(folder / "demo_00001_x-0015_y+0335")]) == 0
    assert "/arm/state" in capsys.readouterr().out          # one bag: its whole listing
    assert main(["bag", "info", str(ROOT / "bags" / "missing")]) == 1
    assert "shipped bag folders" in capsys.readouterr().err


def test_bag_info_summary_names_every_damaged_file(tmp_path, capsys):
    import shutil
    src = ROOT / "bags" / "demos_L"
    for d in sorted(src.iterdir())[:3]:
        shutil.copytree(d, tmp_path / d.name)
    victim = next((tmp_path / sorted(src.iterdir())[1].name).glob("*.mcap"))
    data = victim.read_bytes()
    victim.write_bytes(data[:len(data) // 2])            # cut in the middle
    assert main(["bag", "info", str(tmp_path), "--limit", "0"]) == 0
    out = capsys.readouterr().out
    assert "2 complete, 1 cut short" in out and f"cut short: {victim}" in out
    assert "first" not in out


def test_a_command_on_ros_without_rclpy_says_what_is_missing(tmp_path):
    """After `pip install .` into a Python without ROS 2, bringup (and goal) give one message and
    exit 2, before any node starts: no traceback, nothing written where it was started."""
    live = tmp_path / "data" / "live"
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    for argv in (["bringup", "--bag-dir", str(live), "--duration", "1"], ["goal", "0.2", "0.5"]):
        r = run_without_ros(f"from reach_cli.main import main; sys.exit(main({argv!r}))", cwd=cwd)
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr and r.stderr.count("needs ROS 2 Jazzy") == 1, r.stderr
        assert "No module named 'rclpy'" in r.stderr and "make setup" in r.stderr
    assert not live.exists() and not any(cwd.iterdir())


def test_the_live_system_s_files_go_to_a_defined_folder_not_the_working_directory(tmp_path, monkeypatch):
    """bringup's and demo's bags and logs: under the repository (ADAPTIVE_REACH_ROOT, or the checkout
    holding reach_cli), else under $XDG_DATA_HOME/adaptive_reach; never relative to the cwd."""
    from reach_cli import common
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ADAPTIVE_REACH_ROOT", str(ROOT))
    subs = _subparsers()
    for name, leaf in (("bringup", "live"), ("demo", "demo")):
        (action,) = [a for a in subs[name]._actions if a.dest == "bag_dir"]
        assert action.default == str(ROOT / "bags" / leaf)
    monkeypatch.delenv("ADAPTIVE_REACH_ROOT")
    assert common.data_root() == ROOT                        # the checkout holding reach_cli
    monkeypatch.setattr(common, "__file__", str(tmp_path / "site-packages" / "reach_cli" / "common.py"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert common.data_root() == tmp_path / "xdg" / "adaptive_reach"


def test_every_option_is_documented_in_commands_md():
    doc = (ROOT / "docs" / "commands.md").read_text()
    missing = [f"{name} {o}" for name, sub in _subparsers().items() for a in sub._actions
               for o in a.option_strings if o.startswith("--") and o != "--help" and o not in doc]
    assert not missing, missing
    for option in ("--replan-every", "--duration", "--bag-dir", "--relabel-out", "--verbose"):
        assert f"`{option}" in doc, option


def test_monitor_success_window_counts_the_last_policy_episodes():
    from reach_cli.cmd_monitor import SuccessWindow
    w = SuccessWindow(4)
    assert w.text() == "-"
    for reached in (True, True, True, True):
        w.add("policy", reached)
    w.add("nops", False)                           # the planner's episodes are not the policy's
    assert w.text() == "100 % of 4"
    for reached in (False, False, True):           # the arm changed: success falls
        w.add("policy", reached)
    assert w.text() == "50 % of 4"
