"""The ``crowdswitch`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from crowdsim import LinearPolicy, ORCAPolicy

RULE_BASED = {"orca": ORCAPolicy, "linear": LinearPolicy}


def load_policy(name: str, trust_zip: bool = False):
    """``orca`` / ``linear``, a model file (``.safetensors``, loaded without unpickling) or, only with
    ``trust_zip`` and then with a warning, an SB3 zip (trusted input only). Models are loaded on the CPU."""
    if name.lower() in RULE_BASED:
        return RULE_BASED[name.lower()]()
    path = Path(name)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise FileNotFoundError(f"policy {name!r} is neither {sorted(RULE_BASED)} nor an existing model file")
    from sb3_crowdswitch.model_files import load_model, load_sb3_zip

    if path.suffix == ".zip":
        return load_sb3_zip(path, trust=trust_zip, device="cpu")
    return load_model(path, device="cpu")


def _reproduce(args: argparse.Namespace) -> int:
    if args.check:
        from sb3_crowdswitch.plan import print_plan

        return print_plan(args.out, args.preset, args.seed, args.storage, args.with_online_agents)
    from sb3_crowdswitch.reproduce import run

    run(
        args.out,
        preset=args.preset,
        progress=not args.no_progress,
        executor=args.executor,
        address=args.address,
        seed=args.seed,
        storage=args.storage,
        num_cpus=args.num_cpus,
    )
    out = Path(args.out)
    if args.with_perception:
        from sb3_crowdswitch.perception_study import run as run_perception

        run_perception(out / "perception", preset=args.preset, reuse=out, progress=not args.no_progress)
    if args.with_online_agents:
        from sb3_crowdswitch.online_agents import run_online_agents

        run_online_agents(out, args.preset, cache_dir=out / "cache", progress=not args.no_progress)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from sb3_crowdswitch.sweep import run_sweep

    run_sweep(
        args.out,
        preset=args.preset,
        seeds=args.seeds,
        executor=args.executor,
        address=args.address,
        storage=args.storage,
        num_cpus=args.num_cpus,
        progress=not args.no_progress,
    )
    return 0


def _preset_names() -> list[str] | None:
    """The presets of ``zoo/experiments/reproduce.yml`` (None without a recipe folder: the other commands
    still work, and ``reproduce`` says what is missing)."""
    from sb3_crowdswitch.recipes import load_recipe

    try:
        return sorted(load_recipe("experiments/reproduce.yml").get("presets", {}))
    except FileNotFoundError:
        return None


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _execution_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--executor",
        default="local",
        choices=["local", "ray"],
        help="local: this machine (the preset's worker processes); ray: Ray tasks (pip install "
        "'sb3-crowdswitch[ray]')",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="Ray cluster to use with --executor ray: 'auto' (the cluster this machine belongs to) or "
        "'ray://HOST:10001'; without it a private Ray instance starts on 127.0.0.1",
    )
    parser.add_argument(
        "--num-cpus",
        type=_positive,
        default=None,
        help="CPUs of the private Ray instance (default: all cores)",
    )
    parser.add_argument(
        "--storage",
        default=None,
        help="directory of the cached stage products (default: OUT); on a cluster, one every node mounts at "
        "the same path",
    )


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
    print(
        f"wrote dataset {dataset.spec.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    import json

    from sb3_crowdswitch.training import train

    _, report = train(
        args.env,
        args.algo,
        seed=args.seed,
        n_timesteps=args.n_timesteps,
        save_path=args.out,
        progress_bar=not args.no_progress,
    )
    print(json.dumps(report, indent=2))
    print(f"saved {report['saved']}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    import json

    import gymnasium as gym

    from crowdsim.rollout import case_seeds, rollout, summarize

    policy = load_policy(args.policy, trust_zip=args.trust_zip)
    env_kwargs = dict(gym.spec(args.env).kwargs)
    summary = summarize(
        rollout(policy, case_seeds(args.cases), env_kwargs=env_kwargs, progress=not args.no_progress)
    )
    print(json.dumps(summary, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crowdswitch", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    reproduce = commands.add_parser("reproduce", help="rerun the paper's simulation study")
    reproduce.add_argument("--out", required=True, help="output directory")
    reproduce.add_argument("--preset", default="paper", choices=_preset_names())
    reproduce.add_argument("--seed", type=int, default=None, help="the seed (default: the preset's)")
    reproduce.add_argument("--no-progress", action="store_true", help="no progress bars")
    reproduce.add_argument(
        "--with-perception",
        action="store_true",
        help="then Table II in circle crossing under each perception level (OUT/perception/)",
    )
    reproduce.add_argument(
        "--with-online-agents",
        action="store_true",
        help="then train PPO/SAC/TQC from zoo/hyperparams and evaluate them (and AWAC) raw and shielded",
    )
    reproduce.add_argument(
        "--check",
        action="store_true",
        help="read every recipe the run (and the stages asked for) uses, print its tasks, run nothing",
    )
    _execution_options(reproduce)
    reproduce.set_defaults(handler=_reproduce)

    sweep = commands.add_parser(
        "sweep", help="the reproduction over several seeds (mean +- std tables), locally or on Ray"
    )
    sweep.add_argument("--out", required=True, help="output directory")
    sweep.add_argument("--preset", default="quick", choices=_preset_names())
    sweep.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="seeds to sweep (default: the preset's list)"
    )
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
    _execution_options(sweep)
    sweep.set_defaults(handler=_sweep)

    collect = commands.add_parser("collect", help="roll out a behaviour policy into a local Minari dataset")
    collect.add_argument("--env", default="crowdsim/SquareCrossing-v0", help="crowdsim environment id")
    collect.add_argument("--episodes", type=int, default=200)
    collect.add_argument(
        "--behavior", default="default", help="orca, linear, noisy_orca, noisy_linear, mixture, default"
    )
    collect.add_argument("--seed", type=int, default=2000, help="episode i uses case seed SEED + i")
    collect.add_argument("--dataset-id", default=None)
    collect.add_argument("--overwrite", action="store_true")
    collect.add_argument("--no-progress", action="store_true")
    collect.set_defaults(handler=_collect)

    train = commands.add_parser("train", help="train a policy with its zoo/hyperparams recipe")
    train.add_argument("--algo", default="awac")
    train.add_argument("--env", default="crowdsim/SquareCrossing-v0")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--n-timesteps", type=int, default=None, help="override the recipe's gradient steps")
    train.add_argument(
        "--out",
        default="awac_square_crossing.safetensors",
        help="where to save the model: a .zip is SB3's format (loading it unpickles), any other name a model "
        "file that loads without unpickling (.safetensors appended if missing)",
    )
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(handler=_train)

    evaluate = commands.add_parser("evaluate", help="evaluate a policy over CrowdNav's test cases")
    evaluate.add_argument(
        "--policy",
        required=True,
        help="orca, linear, or a saved AWAC model: a .safetensors model file, or an SB3 .zip with --trust-zip",
    )
    evaluate.add_argument(
        "--trust-zip",
        action="store_true",
        help="allow an SB3 .zip policy: loading it unpickles parts of the file, which can run code",
    )
    evaluate.add_argument("--env", default="crowdsim/CircleCrossing-v0")
    evaluate.add_argument("--cases", type=int, default=500, help="test cases 0 .. N-1 (seeds 1000 + i)")
    evaluate.add_argument("--no-progress", action="store_true")
    evaluate.set_defaults(handler=_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
