"""The adaptive-reach command line."""
import sys


def main(argv=None) -> int:
    print("adaptive-reach: not yet", file=sys.stderr)
    return 1
