"""adaptive-reach bag info|repair BAG: list a bag's topics and episodes (a folder of bags: a
summary first), or make a cut bag whole."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("action", choices=["info", "repair"],
                   help="info: list topics and episodes; repair: rewrite a cut recording as a "
                        "complete bag (the original kept as .orig)")
    p.add_argument("bag", help="a bag folder, a .mcap file, or a folder of bags")
    p.add_argument("--out", help="repair: write the repaired bag here instead of in place")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="info on a folder of bags: list every file, topic and episode, not the "
                        "summary")
    p.add_argument("--limit", type=int, default=10,
                   help="info on a folder of bags: files listed after the summary")


def run(args) -> int:
    from arm_sim import bags

    from reach_cli.checks import number
    number("--limit", args.limit, 0, integer=True, meaning="files listed")
    if args.action == "info":
        _check_exists(args.bag)
        print(bags.bag_info(args.bag) if args.verbose else bags.bag_summary(args.bag, args.limit))
        return 0
    out = bags.repair_bag(args.bag, args.out)
    print(f"repaired: {out}")
    print(bags.bag_info(out))
    return 0


def _check_exists(path: str) -> None:
    """A missing bag path: FileNotFoundError naming it and the bags a checkout ships."""
    from pathlib import Path

    from reach_cli.common import data_root
    if not path or Path(path).exists():
        return
    shipped = sorted(p.name for p in (data_root() / "bags").glob("*") if p.is_dir())
    where = ""
    if shipped:
        where = f"; shipped bag folders in {data_root() / 'bags'}: {', '.join(shipped)}"
    raise FileNotFoundError(f"no bag at {path[:200]}{where}")
