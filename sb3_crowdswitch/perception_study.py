"""The perception axis of the reproduction: Table II (circle crossing) under each perception level.

Every method of the reproduction -- ORCA (planning from the tracked pedestrians too), learning-only, the
proposed method in each administrator setting, the named rules of ``flow.yml`` (triggers on the tracked
pedestrians, e.g. ``clearance``), random switching at each matched setting's or rule's rate measured
under the same level -- runs on the circle-crossing test cases through
:class:`crowdsim.perception.PerceivedCrowd`.  Beside them, administrators of the fitted
``random_switch_match`` settings are fitted a second time on *perceived* states: the same square-crossing
episodes as the clean fit (the dataset's recorded actions replayed through the wrapper at ``fit_level``),
and the two fits are compared under every level.  The trained AWAC model and the clean administrators are the reproduction's
own stages (:func:`sb3_crowdswitch.reproduce.trained_model` and its flow stage, same cache), so pointing
``--reuse`` at a finished ``crowdswitch reproduce --out DIR`` reads them instead of training.

Run: ``python -m sb3_crowdswitch.perception_study --out DIR [--preset quick|paper] [--reuse REPRO_DIR]``;
writes ``DIR/perception.json``, ``DIR/perception.md`` and ``DIR/figures/perception_*.png``.  ``--awac FILE``
and ``--flow SETTING=FILE`` take the model and administrators from files instead (e.g. another
reproduction's cache entries, whatever its keys), ``--flow`` also limiting the settings evaluated;
``--random-seeds N`` replaces the preset's number of random-switching seeds, ``--no-perceived-fit``
skips the second administrators (the slowest stage at the paper preset) and ``--perceived-settings``
fits only some of them.  Each (level, method) evaluation is cached in ``DIR/cache`` under a key of the
level, the cases and what the policy is made of (model and administrator files by content), so a
second invocation -- adding the perceived fit, say -- evaluates only what is new.  The key does not see
code changes: delete the cache after changing the simulator or the perception.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import crowdsim
from crowdsim import ORCAPolicy
from crowdsim.env import CrowdNavEnv
from crowdsim.perception import PerceivedCrowd, perceived_rollout, perception_config
from crowdsim.rollout import Episode, case_seeds
from sb3_crowdswitch.dataset_files import recorded_episodes
from sb3_crowdswitch.evaluation import metrics
from sb3_crowdswitch.flows import load_administrator, make_administrator
from sb3_crowdswitch.model_view import SpaceFitted
from sb3_crowdswitch.perception_report import (
    PERCEPTION_COLUMNS,
    REAL_ROBOT_SWITCHING_RATE,
    SCENARIO,
    TABLE_COLUMNS,
    figure_rates,
    figure_tracks,
    render_tables,
)
from sb3_crowdswitch.recipes import preset as load_preset
from sb3_crowdswitch.reproduce import Cache, Stages, _fit_flows, _jsonable, trained_model
from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy
from sb3_crowdswitch.sweep.storage import file_sha256
from sb3_crowdswitch.switch_settings import fitted_setting_hparams, rule_settings, rule_shield
from sb3_crowdswitch.training import algo_recipe, recipe_dataset

LEVELS = ("none", "ideal", "paper", "harsh", "lidar")


class PerceivedEpisodes:
    """Perceived episodes in the shape the administrators' ``fit`` reads a Minari dataset in
    (``iterate_episodes()`` of records with ``observations``), so that whole episodes are held out as in
    the clean fit.

    :param episodes: per episode, its stacked observations (key -> (T + 1, ...)).
    """

    def __init__(self, episodes: list[dict[str, np.ndarray]]) -> None:
        self.episodes = [SimpleNamespace(observations=obs) for obs in episodes]

    def iterate_episodes(self):
        return iter(self.episodes)


def perceived_dataset_states(
    dataset, env_options: dict, level: str, seed: int = 0
) -> tuple[PerceivedEpisodes, float]:
    """The dataset's episodes replayed through :class:`PerceivedCrowd`: what the robot would have seen.

    Each episode is reset to its case seed and its recorded actions are stepped again
    (:func:`sb3_crowdswitch.dataset_files.recorded_episodes`), so the world moves as it did and only the
    crowd rows differ.

    :return: the perceived episodes and the largest deviation of the replayed robot row from the recorded
        one (the check that the replay is the same episode).
    """
    episodes, deviation = [], 0.0
    env = PerceivedCrowd(CrowdNavEnv(**env_options), level, seed=seed)
    for case_seed, actions, recorded in recorded_episodes(dataset):
        obs, _ = env.reset(seed=case_seed)
        steps = [obs]
        for action in actions:
            obs, *_ = env.step(action)
            steps.append(obs)
        replayed = np.stack([s["robot"] for s in steps])
        deviation = max(deviation, float(np.abs(replayed - recorded["robot"]).max()))
        episodes.append({key: np.stack([o[key] for o in steps]) for key in steps[0]})
    return PerceivedEpisodes(episodes), deviation


def _perceived_flows(settings, names, dataset, fit_level, cache, progress) -> dict:
    """Administrators of the settings ``names`` fitted on perceived square-crossing states:
    ``{setting: (administrator, cache key)}``."""
    env_id = settings["train_env"]
    options = dict(crowdsim.ENV_SPECS[env_id])
    states = None
    flows = {}
    for name in names:
        hparams = fitted_setting_hparams(name, settings.get("flow_overrides"), env_id)
        key = Cache.key("perceived-flow", hparams, dataset.spec.dataset_id, fit_level, crowdsim.__version__)
        path = cache.path(f"perceived-flow-{name}", key, ".pt")
        if path.is_file():
            admin = load_administrator(path)
        else:
            if states is None:
                states, deviation = perceived_dataset_states(dataset, options, fit_level)
                print(
                    f"  replayed {dataset.total_episodes} episodes at level {fit_level!r}; "
                    f"largest robot-row deviation {deviation:.2e}",
                    flush=True,
                )
            admin = make_administrator(**hparams).fit(states, progress_bar=progress)
            admin.save(path)
        flows[name] = (admin, key)
        print(f"  flow {name} fitted on perceived states: threshold {admin.threshold:.3f}", flush=True)
    return flows


def _evaluate(policy, seeds, options, level) -> list[Episode]:
    on_step = None
    if isinstance(policy, SwitchingPolicy):

        def on_step(obs, actions, alive):
            return {"active": policy.last_active.copy(), "score": policy.last_scores.copy()}

    return perceived_rollout(policy, seeds, env_kwargs=options, level=level, on_step=on_step)


def _summary(episodes: list[Episode]) -> dict:
    result = metrics(episodes)
    for column in PERCEPTION_COLUMNS:
        result[column] = float(np.mean(np.concatenate([e.extras[column] for e in episodes])))
    return result


def file_digest(path) -> str:
    """A file's content hash: what identifies a model or an administrator in the evaluation keys."""
    return file_sha256(path)[:16]


def methods(settings, model, model_id, flows, perceived) -> dict[str, tuple]:
    """``{method: (policy, identity)}`` of every fixed method; the identity enters the evaluation key.

    :param flows: ``{setting: (administrator, identity)}`` fitted on clean states.
    :param perceived: the same, fitted on perceived states.
    """
    chosen = {"ORCA": (ORCAPolicy(), "orca"), "learning": (SpaceFitted(model), model_id)}
    for name, (admin, key) in flows.items():
        chosen[f"proposed ({name})"] = (SwitchingPolicy(model, admin), (model_id, key))
    for name, rule in rule_settings(settings["train_env"]).items():
        needs = rule["administrator"]
        if needs != "none" and needs not in flows:
            continue  # a rule on top of a setting this run does not evaluate
        admin, key = flows[needs] if needs != "none" else (None, None)
        admin, triggers = rule_shield(rule, admin, name)
        chosen[f"proposed ({name})"] = (
            SwitchingPolicy(model, admin, triggers=triggers),
            (model_id, rule, key),
        )
    for name, (admin, key) in perceived.items():
        chosen[f"proposed ({name}, perceived fit)"] = (SwitchingPolicy(model, admin), (model_id, key))
    return chosen


def _cached(cache, level, name, identity, seeds, options, compute) -> tuple[dict, Episode]:
    """One (level, method) evaluation: its summary and first episode, computed unless cached."""
    config = perception_config(level)
    key = Cache.key("perception-eval", level, config, identity, [int(s) for s in seeds], options)
    start = time.perf_counter()

    def evaluate():
        episodes = compute()
        return _summary(episodes), episodes[:1]

    summary, first = cache.stored("perception-eval", key + "-" + crowdsim.__version__, evaluate)
    _report(level, name, summary, time.perf_counter() - start)
    return summary, first[0]


def evaluate_level(level, settings, model, model_id, chosen, seeds, options, cache) -> tuple[dict, dict]:
    """Every method under one perception level; returns (metrics by method, first episode by method).

    :param chosen: :func:`methods`' ``{method: (policy, identity)}``.
    """
    results, episodes = {}, {}
    for name, (policy, identity) in chosen.items():
        results[name], episodes[name] = _cached(
            cache, level, name, identity, seeds, options, lambda p=policy: _evaluate(p, seeds, options, level)
        )
    n_seeds = settings["random_switch_seeds"].get(SCENARIO, settings["random_switch_seeds"]["default"])
    for setting in (s for s in settings["random_switch_match"] if f"proposed ({s})" in results):
        rate = results[f"proposed ({setting})"]["switching_rate"]
        start = time.perf_counter()
        per_seed = [
            _cached(
                cache,
                level,
                f"random {s} ({setting} rate)",
                ("random", model_id, rate, s),
                seeds,
                options,
                lambda s=s, rate=rate: _evaluate(
                    SwitchingPolicy(SpaceFitted(model), RandomSwitch(rate, seed=s)), seeds, options, level
                ),
            )[0]
            for s in range(n_seeds)
        ]
        name = f"random switching ({setting} rate)"
        results[name] = {key: float(np.nanmean([m[key] for m in per_seed])) for key in TABLE_COLUMNS}
        results[name]["n_switch_seeds"] = n_seeds
        _report(level, f"random x{n_seeds} ({setting} rate)", results[name], time.perf_counter() - start)
    return results, episodes


def _report(level: str, method: str, m: dict, seconds: float) -> None:
    rate = "" if np.isnan(m["switching_rate"]) else f"  fallback {m['switching_rate']:.3f}"
    print(f"  {level:>6s} {method:<34s} success {m['success']:.3f}{rate}  ({seconds:.1f} s)", flush=True)


# ---------------------------------------------------------------------------------------------------- run
def run(
    out,
    preset: str = "quick",
    reuse=None,
    levels=LEVELS,
    fit_level: str = "paper",
    progress=False,
    awac_file=None,
    flow_files: dict | None = None,
    random_seeds: int | None = None,
    perceived_fit: bool = True,
    perceived_settings=None,
) -> dict:
    """Run the study; returns ``perception.json``'s dict.

    :param out: output folder.
    :param preset: a preset of ``zoo/experiments/reproduce.yml`` (cases, training length, flow overrides).
    :param reuse: a finished reproduction's output folder whose cache (model, administrators) to read.
    :param levels: perception levels to evaluate.
    :param fit_level: the level whose perceived states the second administrators are fitted on.
    :param awac_file: the AWAC model from this file instead of the reproduction's training stage.
    :param flow_files: ``{setting: file}``: these administrators from files instead of the flow stage;
        only these settings are evaluated (random switching at the rates of those of them the preset
        matches).
    :param random_seeds: random-switching seeds per rate instead of the preset's.
    :param perceived_fit: whether to fit and evaluate the administrators on perceived states.
    :param perceived_settings: the settings to fit on perceived states (default: the ``random_switch_match``
        settings that have an administrator).
    """
    for level in (*levels, fit_level):  # before any training: a typo should not cost the stages' time
        perception_config(level)
    if random_seeds is not None and (int(random_seeds) != random_seeds or random_seeds < 1):
        raise ValueError(f"random_seeds must be a positive integer, got {random_seeds!r}")
    for path in (awac_file, *(flow_files or {}).values()):
        if path is not None and not Path(path).is_file():
            raise ValueError(f"no such model file: {path}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(reuse) if reuse is not None else out
    os.environ.setdefault("MINARI_DATASETS_PATH", str((source / "datasets").resolve()))
    settings = load_preset(preset)
    if flow_files:
        settings["flow_settings"] = list(flow_files)
        rules = rule_settings(settings["train_env"])
        settings["random_switch_match"] = [
            s for s in settings["random_switch_match"] if s in flow_files or s in rules
        ]
        if not settings["random_switch_match"]:
            raise ValueError(f"none of {sorted(flow_files)} is a random_switch_match setting of {preset!r}")
    if random_seeds is not None:
        settings["random_switch_seeds"] = {"default": int(random_seeds)}
    cache = Cache(source / "cache")
    stages = Stages()
    if awac_file is not None:
        from sb3_crowdswitch.model_files import load_model

        model = stages.run("train", lambda: load_model(awac_file, device="cpu"))
        model_id = file_digest(awac_file)
    else:
        model, model_id, _ = stages.run("train", lambda: trained_model(settings, cache, progress))
    if flow_files:
        flows = stages.run(
            "flow", lambda: {s: (load_administrator(f), file_digest(f)) for s, f in flow_files.items()}
        )
    else:
        flows = stages.run("flow", lambda: _fit_flows(settings, cache, progress))
    matched = [s for s in settings["random_switch_match"] if s in flows]  # rules fit nothing
    refit = [] if not perceived_fit else list(matched if perceived_settings is None else perceived_settings)
    if set(refit) - set(flows):
        raise ValueError(f"perceived_settings {sorted(set(refit) - set(flows))} are not evaluated settings")
    perceived = {}
    if refit:
        awac_recipe = algo_recipe("awac", settings["train_env"])
        dataset = stages.run(
            "dataset", lambda: recipe_dataset(settings["train_env"], awac_recipe["dataset"], progress)
        )
        perceived = stages.run(
            "perceived flow",
            lambda: _perceived_flows(settings, refit, dataset, fit_level, Cache(out / "cache"), progress),
        )
    seeds = case_seeds(settings["n_cases"])
    options = settings["scenario_options"].get(SCENARIO, {"scenario": SCENARIO})
    chosen = methods(settings, model, model_id, flows, perceived)
    results, example = {}, None
    for level in levels:
        results[level], episodes = stages.run(
            f"evaluate {level}",
            lambda level=level: evaluate_level(
                level, settings, model, model_id, chosen, seeds, options, Cache(out / "cache")
            ),
        )
        if level == fit_level or example is None:
            method = f"proposed ({settings['random_switch_match'][0]})"
            example = (level, method, episodes[method])
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    level, method, episode = example
    written = [
        figure_rates(results, figures / "perception_rates.png"),
        figure_tracks(episode, figures / "perception_tracks.png", f"{method}, level {level!r}: case 0"),
    ]
    meta = {
        "preset": preset,
        "levels": list(levels),
        "fit_level": fit_level,
        "reused": str(reuse) if reuse is not None else None,
        "awac_file": str(awac_file) if awac_file is not None else None,
        "flow_files": {s: str(f) for s, f in (flow_files or {}).items()},
        "random_switch_seeds": settings["random_switch_seeds"],
        "perceived_fit": bool(refit),
        "perceived_settings": refit,
        "figures": [str(p.relative_to(out)) for p in written],
        "timings_s": stages.timings,
        "real_robot_switching_rate": REAL_ROBOT_SWITCHING_RATE,
    }
    document = {"results": results, "meta": meta}
    (out / "perception.json").write_text(json.dumps(_jsonable(document), indent=2))
    (out / "perception.md").write_text(render_tables(results, settings, meta))
    print(f"[perception] wrote {out / 'perception.json'}, {out / 'perception.md'}, {figures}/")
    return document


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Table II under perceived crowds (detector + tracker).")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--preset", default="quick", help="preset of zoo/experiments/reproduce.yml")
    parser.add_argument(
        "--reuse", default=None, help="a reproduction's output folder to read its model and flows"
    )
    parser.add_argument("--levels", nargs="+", default=list(LEVELS), help="perception levels")
    parser.add_argument(
        "--fit-level", default="paper", help="level of the perceived states for the second fit"
    )
    parser.add_argument("--awac", default=None, metavar="MODEL_FILE", help="the AWAC model from this file")
    parser.add_argument(
        "--flow",
        action="append",
        default=[],
        metavar="SETTING=FILE",
        help="an administrator from a file (repeatable); only these settings are evaluated",
    )
    parser.add_argument("--random-seeds", type=int, default=None, help="random-switching seeds per rate")
    parser.add_argument(
        "--no-perceived-fit", action="store_true", help="skip the administrators fitted on perceived states"
    )
    parser.add_argument(
        "--perceived-settings", nargs="+", default=None, help="settings to fit on perceived states"
    )
    args = parser.parse_args(argv)
    flow_files = {}
    for item in args.flow:
        setting, sep, path = item.partition("=")
        if not sep or not setting or not path:
            parser.error(f"--flow takes SETTING=FILE, got {item!r}")
        flow_files[setting] = path
    run(
        args.out,
        args.preset,
        args.reuse,
        tuple(args.levels),
        args.fit_level,
        awac_file=args.awac,
        flow_files=flow_files or None,
        random_seeds=args.random_seeds,
        perceived_fit=not args.no_perceived_fit,
        perceived_settings=args.perceived_settings,
    )


if __name__ == "__main__":
    main()
