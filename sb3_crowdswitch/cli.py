"""The ``crowdswitch`` command line."""

from __future__ import annotations

import argparse
import sys


def _reproduce(args: argparse.Namespace) -> int:
    from sb3_crowdswitch.reproduce import run

    run(args.out, preset=args.preset, progress=not args.no_progress)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crowdswitch", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    reproduce = commands.add_parser("reproduce", help="rerun the paper's simulation study")
    reproduce.add_argument("--out", required=True, help="output directory")
    reproduce.add_argument("--preset", default="paper", choices=["paper", "quick"])
    reproduce.add_argument("--no-progress", action="store_true", help="no progress bars")
    reproduce.set_defaults(handler=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
