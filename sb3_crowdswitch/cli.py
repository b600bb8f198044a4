"""The ``crowdswitch`` command line."""

from __future__ import annotations

import argparse
import sys


def _reproduce(args: argparse.Namespace) -> int:
    from sb3_crowdswitch.reproduce import run

    run(args.out, preset=args.preset, progress=not args.no_progress)
    return 0


def _collect(args: argparse.Namespace) -> int:
    from sb3_crowdswitch.datasets import collect

    dataset = collect(
        args.env,
        args.episodes,
        behavior=args.behavior,
        seed=args.seed,
        dataset_id=args.dataset_id,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    print(f"wrote dataset {dataset.spec.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crowdswitch", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    reproduce = commands.add_parser("reproduce", help="rerun the paper's simulation study")
    reproduce.add_argument("--out", required=True, help="output directory")
    reproduce.add_argument("--preset", default="paper", choices=["paper", "quick"])
    reproduce.add_argument("--no-progress", action="store_true", help="no progress bars")
    reproduce.set_defaults(handler=_reproduce)

    collect = commands.add_parser("collect", help="roll out a behaviour policy into a local Minari dataset")
    collect.add_argument("--env", default="crowdsim/SquareCrossing-v0", help="crowdsim environment id")
    collect.add_argument("--episodes", type=int, default=200)
    collect.add_argument("--behavior", default="default", help="orca, linear, noisy_orca, noisy_linear, mixture, default")
    collect.add_argument("--seed", type=int, default=2000, help="episode i uses case seed SEED + i")
    collect.add_argument("--dataset-id", default=None)
    collect.add_argument("--overwrite", action="store_true")
    collect.add_argument("--no-progress", action="store_true")
    collect.set_defaults(handler=_collect)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
