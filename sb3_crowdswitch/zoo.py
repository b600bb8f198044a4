"""rl_zoo3 with AWAC, the crowdsim environments and the switching shield.

``python -m sb3_crowdswitch.zoo train|enjoy|record_video [rl_zoo3 arguments]`` runs rl_zoo3's own entry points
(``rl_zoo3.train.train``, ``rl_zoo3.enjoy.enjoy``, ``rl_zoo3.record_video``) with:

- ``awac`` registered in rl_zoo3's ``ALGOS`` (and an Optuna sampler for ``-optimize``), ``crowdsim`` imported so
  its environments are registered;
- ``--algo awac`` by default; for ``train``, our recipe ``zoo/hyperparams/<algo>.yml`` as ``--conf-file`` when no
  conf file is given (``awac``, and the online ``ppo``, ``sac``, ``tqc``); for ``enjoy`` / ``record_video``, ``-f logs`` (rl_zoo3's training folder) instead of
  ``rl-trained-agents``, which would try to download from the Hugging Face hub;
- an offline-aware :class:`OfflineExperimentManager`: the recipe's ``dataset:`` block (ours, not rl_zoo3's) is
  turned into a local Minari dataset (built or reused by :func:`sb3_crowdswitch.training.recipe_dataset`) before
  the model is made, so rl_zoo3 creates ``AWAC("MultiInputPolicy", env, dataset="<dataset id>", ...)`` and calls
  ``learn(n_timesteps)`` (= gradient steps); ``normalize`` is refused and ``n_envs`` forced to 1 for offline
  training (the env is never stepped, so VecNormalize statistics would stay at their initial values and extra
  envs would only rescale rl_zoo3's per-env eval/save frequencies);
- ``--shield-flow PATH`` (enjoy / record_video): every env is wrapped in
  ``SwitchingShield(env, load_administrator(PATH))`` through rl_zoo3's own ``env_wrapper`` mechanism, as the
  innermost wrapper (the shield reads the crowd ``Dict`` observation). The same wrapper can be named in a recipe:
  ``env_wrapper: [{sb3_crowdswitch.zoo.flow_shield: {flow: path/to/flow.pt}}]`` (the wrapper and the
  ``--shield-*`` options live in :mod:`sb3_crowdswitch.zoo_shield`).
- ``--shield-setting NAME`` (enjoy / record_video): the named setting of ``zoo/hyperparams/flow.yml``
  (:func:`sb3_crowdswitch.switch_setting`); a rule such as ``clearance`` needs no ``--shield-flow``, a rule on a
  fitted setting takes that setting's file as ``--shield-flow`` (recipe: ``{setting: clearance}``).

Hooks into rl_zoo3, each set only for the duration of one command, then restored, and each the one name rl_zoo3
reads the object through at run time (it offers no option for any of them):

- ``rl_zoo3.train.ExperimentManager`` (train): ``train()`` builds its manager by this module-level name;
  :class:`~sb3_crowdswitch.offline_experiment.OfflineExperimentManager` takes its place.
- ``rl_zoo3.utils.get_wrapper_class`` (enjoy / record_video with a shield): ``create_test_env`` builds the run's
  ``env_wrapper`` through it; the shield is prepended as the innermost wrapper.
- ``rl_zoo3.utils.ALGOS[algo]`` (enjoy / record_video): both call ``ALGOS[algo].load(path)``;
  :func:`model_file_loader` reads the model file beside the zip instead of unpickling it.

Registering ``awac`` in ``ALGOS`` and the Optuna tables is rl_zoo3's extension point, not a hook. Called
in-process, :func:`main` also sets ``sys.argv`` (rl_zoo3's entry points parse it) and ``sys.orig_argv`` (so that
``command.txt`` records this command).

Runs save rl_zoo3's zip and, beside it, ``<env>.safetensors``, a model file that loads without unpickling
(:mod:`~sb3_crowdswitch.model_files` for AWAC, :mod:`~sb3_crowdswitch.online_models` for PPO / SAC / TQC); enjoy
and record_video read that file (a bare zip only with ``--trust-zip``).

Outputs keep rl_zoo3's layout: ``logs/awac/<env>_<n>/<env>.zip`` and ``logs/awac/<env>_<n>/<env>/{config.yml,
args.yml, command.txt}``; videos go to ``<run>/videos/`` (``<run>/videos-shielded/`` with a shield).

Examples::

    python -m sb3_crowdswitch.zoo train --env crowdsim/SquareCrossing-v0 -n 2500
    python -m sb3_crowdswitch.zoo train --algo sac --env crowdsim/SquareCrossing-v0
    python -m sb3_crowdswitch.zoo enjoy --algo sac --env crowdsim/SquareCrossing-v0 --shield-flow flow.pt -n 200
    python -m sb3_crowdswitch.zoo enjoy --env crowdsim/SquareCrossing-v0 --no-render -n 200
    python -m sb3_crowdswitch.zoo enjoy --env crowdsim/SquareCrossing-v0 --shield-flow flow.pt -n 200
    python -m sb3_crowdswitch.zoo enjoy --env crowdsim/CircleCrossing-v0 --shield-setting clearance -n 200
    python -m sb3_crowdswitch.zoo record_video --env crowdsim/SquareCrossing-v0 --shield-flow flow.pt -n 100
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import os
import runpy
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from huggingface_sb3 import EnvironmentName

import crowdsim  # noqa: F401  (registers the crowdsim/* environments)

try:
    import rl_zoo3.enjoy
    import rl_zoo3.train
    import rl_zoo3.utils
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
except ImportError as error:  # pragma: no cover - depends on the optional extra
    raise ImportError(
        "sb3_crowdswitch.zoo needs rl_zoo3: pip install 'sb3-crowdswitch[zoo]' (or 'rl_zoo3>=2.4')"
    ) from error

from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.model_files import SUFFIX, ZIP_WARNING, load_model, load_sb3_zip
from sb3_crowdswitch.offline_experiment import OfflineExperimentManager
from sb3_crowdswitch.online_models import ALGORITHMS as ONLINE_ALGORITHMS
from sb3_crowdswitch.online_models import load_online_model
from sb3_crowdswitch.recipes import zoo_dir
from sb3_crowdswitch.shield.log import ShieldLog
from sb3_crowdswitch.zoo_shield import FALLBACKS, SHIELD_OPTIONS, flow_shield, split_shield_options

__all__ = [
    "FALLBACKS",
    "SHIELD_OPTIONS",
    "OfflineExperimentManager",
    "ShieldLog",
    "flow_shield",
    "main",
    "model_file_loader",
    "register",
]

ALGO_NAME = "awac"
#: dotted path rl_zoo3's ``env_wrapper`` mechanism imports the shield from
SHIELD_WRAPPER = "sb3_crowdswitch.zoo.flow_shield"
COMMANDS = ("train", "enjoy", "record_video")


# ------------------------------------------------------------------------------------------ registration
def convert_awac_params(sampled: dict[str, Any]) -> dict[str, Any]:
    """Optuna trial parameters -> AWAC constructor arguments (rl_zoo3's ``HYPERPARAMS_CONVERTER`` contract)."""
    params = dict(sampled)
    if "one_minus_gamma" in params:
        params["gamma"] = 1.0 - params.pop("one_minus_gamma")
    if "batch_size_pow" in params:
        params["batch_size"] = 2 ** params.pop("batch_size_pow")
    return params


def sample_awac_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna search space for offline AWAC (rl_zoo3's ``HYPERPARAMS_SAMPLER`` contract).

    Only the knobs the references disagree on (offline_rl.md section 1): lambda, learning rate, batch size,
    discount and polyak coefficient; the network stays the recipe's (the graph extractor).
    """
    sampled = {
        "awac_lambda": trial.suggest_float("awac_lambda", 0.03, 3.0, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 6, 10),  # 64 .. 1024
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.1, log=True),
        "tau": trial.suggest_float("tau", 1e-3, 0.05, log=True),
    }
    params = convert_awac_params(sampled)
    trial.set_user_attr("gamma", params["gamma"])
    trial.set_user_attr("batch_size", params["batch_size"])
    return params


def register() -> None:
    """Make ``awac`` known to rl_zoo3: ``ALGOS`` (the one dict that train, enjoy and record_video read) and
    the Optuna sampler/converter. Idempotent; runs when this module is imported, because rl_zoo3 validates
    ``--algo`` against ``ALGOS`` at argument-parsing time (``--gym-packages`` would come too late)."""
    rl_zoo3.utils.ALGOS[ALGO_NAME] = AWAC
    HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_awac_params
    HYPERPARAMS_CONVERTER[ALGO_NAME] = convert_awac_params


register()


# ---------------------------------------------------------------------------------------------- shield
def _wrapper_list(spec: Any) -> list:
    if spec is None:
        return []
    return list(spec) if isinstance(spec, list) else [spec]


def _shielding_wrapper_class(
    get_wrapper_class: Callable[..., Any], shield: dict[str, Any]
) -> Callable[..., Any]:
    """rl_zoo3's ``get_wrapper_class`` with the shield prepended to the ``env_wrapper`` list (innermost)."""

    @functools.wraps(get_wrapper_class)
    def wrapper_class(hyperparams: dict[str, Any], key: str = "env_wrapper") -> Any:
        if key == "env_wrapper":
            others = [w for w in _wrapper_list(hyperparams.get(key)) if not _is_shield(w)]
            hyperparams = {**hyperparams, key: [{SHIELD_WRAPPER: dict(shield)}, *others]}
        return get_wrapper_class(hyperparams, key)

    return wrapper_class


def _is_shield(wrapper: Any) -> bool:
    # a run trained with the shield in its env_wrapper: --shield-flow replaces it rather than shielding twice
    name = next(iter(wrapper)) if isinstance(wrapper, dict) else wrapper
    return name == SHIELD_WRAPPER


# ------------------------------------------------------------------------------------- command plumbing
@contextlib.contextmanager
def _patched(target: Any, name: str, value: Any) -> Iterator[None]:
    old = getattr(target, name)
    setattr(target, name, value)
    try:
        yield
    finally:
        setattr(target, name, old)


@contextlib.contextmanager
def _patched_item(mapping: dict, key: str, value: Any) -> Iterator[None]:
    old = mapping[key]
    mapping[key] = value
    try:
        yield
    finally:
        mapping[key] = old


def model_file_loader(trust_zip: bool = False, algo: str = ALGO_NAME) -> type:
    """What rl_zoo3's enjoy / record_video get as ``ALGOS[algo]`` (``awac``, ``ppo``, ``sac`` or ``tqc``): its
    ``load`` reads the model file saved beside the run's zip (no unpickling); a zip without one (e.g.
    ``best_model.zip``, or a run of plain ``rl_zoo3.train``) only with ``trust_zip``."""
    if algo != ALGO_NAME and algo not in ONLINE_ALGORITHMS:
        raise ValueError(f"no model file format for {algo!r}; known: {[ALGO_NAME, *ONLINE_ALGORITHMS]}")

    class ModelFileLoader:
        @staticmethod
        def load(path: str | os.PathLike, env: Any = None, device: Any = "auto", **kwargs: Any) -> Any:
            model_file = Path(path).with_suffix(SUFFIX)
            device = "cpu" if device == "auto" else device
            if model_file.is_file():
                print(f"Loading {model_file} (model file, no unpickling)")
                if algo == ALGO_NAME:
                    return load_model(model_file, env=env, device=device)
                return load_online_model(model_file, env=env, device=device)
            if algo == ALGO_NAME:
                return load_sb3_zip(path, trust=trust_zip, env=env, device=device, **kwargs)
            if not trust_zip:
                raise ValueError(
                    ZIP_WARNING.format(path=path)
                    + " Refusing to load it without an explicit trust option (--trust-zip)."
                )
            warnings.warn(ZIP_WARNING.format(path=path), UserWarning, stacklevel=2)
            return ONLINE_ALGORITHMS[algo].load(path, env=env, device=device, **kwargs)

    return ModelFileLoader


def _loader_patch(algo: str, trust_zip: bool) -> contextlib.AbstractContextManager:
    """``ALGOS[algo]`` swapped for :func:`model_file_loader` where we have a model file format."""
    if algo != ALGO_NAME and algo not in ONLINE_ALGORITHMS:
        return contextlib.nullcontext()  # any other algorithm: rl_zoo3's own loading
    return _patched_item(rl_zoo3.utils.ALGOS, algo, model_file_loader(trust_zip, algo))


@contextlib.contextmanager
def _argv(prog: str, args: Sequence[str]) -> Iterator[None]:
    # rl_zoo3's entry points parse sys.argv themselves
    old = sys.argv
    sys.argv = [prog, *args]
    try:
        yield
    finally:
        sys.argv = old


def _peek(args: Sequence[str], *options: tuple[tuple[str, ...], dict[str, Any]]) -> argparse.Namespace:
    """Read a few rl_zoo3 options without consuming them (exact spellings only: no abbreviations)."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for flags, kwargs in options:
        parser.add_argument(*flags, **kwargs)
    return parser.parse_known_args(list(args))[0]


def _defaults(args: Sequence[str], folder_flags: tuple[str, ...]) -> tuple[list[str], argparse.Namespace]:
    """Prepend ``--algo awac`` and ``-f logs`` when absent: defaults go first, so any later spelling wins."""
    seen = _peek(args, (("--algo",), {}), (folder_flags, {"dest": "folder"}))
    prefix = []
    if seen.algo is None:
        prefix += ["--algo", ALGO_NAME]
    if seen.folder is None:
        prefix += [folder_flags[0], "logs"]
    seen.algo = seen.algo or ALGO_NAME
    seen.folder = seen.folder or "logs"
    return [*prefix, *args], seen


def train(args: Sequence[str]) -> None:
    """``rl_zoo3.train.train()`` with AWAC registered, our recipe as default conf and offline-aware set-up."""
    full, seen = _defaults(args, ("-f", "--log-folder"))
    if _peek(args, (("-conf", "--conf-file"), {"dest": "conf"})).conf is None:
        recipe = zoo_dir() / "hyperparams" / f"{seen.algo}.yml"
        if recipe.is_file():  # other algorithms keep rl_zoo3's own hyperparameter files
            full = ["--conf-file", str(recipe), *full]
    # rl_zoo3.train.train() builds `ExperimentManager(args, ...)` by its module-level name: swapping that name for
    # our subclass is the one hook that keeps rl_zoo3's own argument parsing, layout, callbacks and saving
    with (
        _argv("python -m sb3_crowdswitch.zoo train", full),
        _patched(rl_zoo3.train, "ExperimentManager", OfflineExperimentManager),
    ):
        rl_zoo3.train.train()


def _shield_envs(shield: dict[str, Any] | None) -> contextlib.AbstractContextManager:
    """Within the block, rl_zoo3's test envs are shielded.

    enjoy and record_video make their envs with ``rl_zoo3.utils.create_test_env``, which reads the run's
    ``env_wrapper`` through ``get_wrapper_class``, looked up in ``rl_zoo3.utils`` at call time: that one name
    is the hook (training binds its own copy in ``rl_zoo3.exp_manager`` and is not affected).
    """
    if shield is None:
        return contextlib.nullcontext()
    return _patched(
        rl_zoo3.utils, "get_wrapper_class", _shielding_wrapper_class(rl_zoo3.utils.get_wrapper_class, shield)
    )


def enjoy(args: Sequence[str]) -> None:
    """``rl_zoo3.enjoy.enjoy()`` with AWAC registered, ``-f logs`` by default and the optional shield."""
    shield, trust_zip, rest = split_shield_options(args)
    full, seen = _defaults(rest, ("-f", "--folder"))
    with (
        _argv("python -m sb3_crowdswitch.zoo enjoy", full),
        _shield_envs(shield),
        _loader_patch(seen.algo, trust_zip),
    ):
        rl_zoo3.enjoy.enjoy()


def _video_folder(args: Sequence[str], seen: argparse.Namespace) -> str | None:
    """``<run>/videos-shielded``, so that a shielded clip does not overwrite the plain one (same file name)."""
    peek = _peek(
        args,
        (("--env",), {"default": "CartPole-v1"}),
        (("--exp-id",), {"type": int, "default": 0}),
        (("--load-best",), {"action": "store_true"}),
        (("--load-checkpoint",), {"type": int}),
        (("--load-last-checkpoint",), {"action": "store_true"}),
    )
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # get_model_path prints "Loading latest experiment"
            _, _, log_path = rl_zoo3.utils.get_model_path(
                peek.exp_id,
                seen.folder,
                seen.algo,
                EnvironmentName(peek.env),
                peek.load_best,
                peek.load_checkpoint,
                peek.load_last_checkpoint,
            )
    except (AssertionError, ValueError):
        return None  # rl_zoo3 reports the missing model itself
    return os.path.join(log_path, "videos-shielded")


def record_video(args: Sequence[str]) -> None:
    """rl_zoo3's ``record_video`` script (it only has a ``__main__`` block) with AWAC and the optional shield."""
    shield, trust_zip, rest = split_shield_options(args)
    full, seen = _defaults(rest, ("-f", "--folder"))
    if shield is not None and _peek(rest, (("-o", "--output-folder"), {"dest": "out"})).out is None:
        folder = _video_folder(rest, seen)
        if folder is not None:
            full = ["-o", folder, *full]
    with (
        _argv("python -m sb3_crowdswitch.zoo record_video", full),
        _shield_envs(shield),
        _loader_patch(seen.algo, trust_zip),
    ):
        runpy.run_module("rl_zoo3.record_video", run_name="__main__")


USAGE = """usage: python -m sb3_crowdswitch.zoo {train,enjoy,record_video} [rl_zoo3 arguments]

rl_zoo3's train / enjoy / record_video with AWAC registered (--algo awac by default), the crowdsim envs and
zoo/hyperparams/<algo>.yml as default conf file (awac, ppo, sac, tqc). enjoy and record_video also take
--shield-flow PATH and --shield-setting NAME (see `python -m sb3_crowdswitch.zoo enjoy --help`).
"""


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch to :func:`train`, :func:`enjoy` or :func:`record_video`; argparse errors raise SystemExit."""
    in_process = argv is not None
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0].replace("-", "_") if argv else ""  # record-video works too
    if command not in COMMANDS:
        print(USAGE, end="")
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    run = {"train": train, "enjoy": enjoy, "record_video": record_video}[command]
    if not in_process:
        run(argv[1:])
        return 0
    # rl_zoo3 writes sys.orig_argv to command.txt: record the equivalent command, not the host process's
    with _patched(sys, "orig_argv", [sys.executable, "-m", "sb3_crowdswitch.zoo", *argv]):
        run(argv[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
