"""adaptive-reach bag info|repair BAG: list a bag's topics and episodes, or make a cut bag whole."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("action", choices=["info", "repair"], help="info: list topics and episodes; "
                   "repair: rewrite a cut recording as a complete bag (the original kept as .orig)")
    p.add_argument("bag", help="a bag folder, a .mcap file, or a folder of bags")
    p.add_argument("--out", help="repair: write the repaired bag here instead of in place")


def run(args) -> int:
    from arm_sim import bags

    if args.action == "info":
        print(bags.bag_info(args.bag))
        return 0
    out = bags.repair_bag(args.bag, args.out)
    print(f"repaired: {out}")
    print(bags.bag_info(out))
    return 0
