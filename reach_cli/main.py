"""The adaptive-reach command line: one entry point, one sub-command per job.

Run `adaptive-reach --help` for the list; each sub-command's module holds its options and work.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module in reach_cli, one-line help)
COMMANDS = {
    "demo": ("cmd_demo", "the live system over ROS: the planner and the policy node reach A, B and a few "
                         "learning targets (what `make live-demo` runs; `make demo` runs reproduce)"),
    "reproduce": ("cmd_reproduce", "the paper's three experiments from the shipped data, as a report "
                                   "(what `make demo` runs: --profile quick)"),
    "plan": ("cmd_plan", "closed-loop NOPS to one target in process: plan X Y [--json FILE]"),
    "demos": ("cmd_demos", "NOPS demonstrations as bags: demos --targets L --out bags/demos_L"),
    "train": ("cmd_train", "XCSF policy from demonstration bags: train --bags B --out policies/pi0.npz"),
    "evaluate": ("cmd_evaluate", "episodes of a controller on targets: evaluate --controller policy:F|nops"),
    "tune": ("cmd_tune", "cross-entropy policy search: tune --method lceps|gceps|lceps-active ..."),
    "bringup": ("cmd_bringup", "the live system: its four nodes as child processes (lockstep: simulator + policy in one)"),
    "goal": ("cmd_goal", "send a target to the live system and print the episode: goal X Y"),
    "monitor": ("cmd_monitor", "live view of episodes and policy versions"),
    "play": ("cmd_play", "replay a bag's messages onto their topics: play BAG [--rate R]"),
    "bag": ("cmd_bag", "inspect or repair episode bags: bag info|repair BAG"),
    "identify": ("cmd_identify", "a changed arm's payload, damping and muscle force scales from bags: "
                                 "identify BAGS... --json FILE"),
    "adapt": ("cmd_adapt", "the policy adapted to a changed arm, model-based against model-free: "
                           "adapt --change payload=1"),
    "view": ("cmd_view", "Foxglove WebSocket view of the live system, or of bags: view [BAG ...] [--port P]"),
}


def build_parser() -> argparse.ArgumentParser:
    from reach_cli import __version__
    from reach_cli.common import HelpFormatter

    parser = argparse.ArgumentParser(prog="adaptive-reach", description=__doc__.splitlines()[0],
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"adaptive-reach {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(f"reach_cli.{module}")
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from reach_cli.checks import RosUnavailable, is_ros_module, ros_hint

    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except RosUnavailable as exc:          # a command on ROS without ROS 2: one message, exit 2
        print(exc, file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if not is_ros_module(exc.name):
            raise
        print(ros_hint(args.command, str(exc)), file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"adaptive-reach {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
