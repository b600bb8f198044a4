"""The perception axis of the reproduction: Table II (circle crossing) under each perception level.

Every method of the reproduction -- ORCA (planning from the tracked pedestrians too), learning-only, the
proposed method in each administrator setting, random switching at each named setting's rate measured
under the same level -- runs on the circle-crossing test cases through
:class:`crowdsim.perception.PerceivedCrowd`.  Beside them, administrators of the ``random_switch_match``
settings are fitted a second time on *perceived* states: the same square-crossing episodes as the clean
fit (the dataset's recorded actions replayed through the wrapper at ``fit_level``), and the two fits are
compared under every level.  The trained AWAC model and the clean administrators are the reproduction's
own stages (:func:`sb3_crowdswitch.reproduce.trained_model` and its flow stage, same cache), so pointing
``--reuse`` at a finished ``crowdswitch reproduce --out DIR`` reads them instead of training.

Run: ``python -m sb3_crowdswitch.perception_study --out DIR [--preset quick|paper] [--reuse REPRO_DIR]``;
writes ``DIR/perception.json``, ``DIR/perception.md`` and ``DIR/figures/perception_*.png``.  ``--awac FILE``
and ``--flow SETTING=FILE`` take the model and administrators from files instead (e.g. another
reproduction's cache entries, whatever its keys), ``--flow`` also limiting the settings evaluated;
``--random-seeds N`` replaces the preset's number of random-switching seeds and ``--no-perceived-fit``
skips the second administrators (the slowest stage at the paper preset).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import crowdsim  # noqa: E402
from crowdsim import ORCAPolicy  # noqa: E402
from crowdsim.env import CrowdNavEnv  # noqa: E402
from crowdsim.perception import PerceivedCrowd, perceived_rollout, perception_config  # noqa: E402
from crowdsim.render import plot_trajectory  # noqa: E402
from crowdsim.rollout import Episode, case_seeds  # noqa: E402
from sb3_crowdswitch.dataset_files import recorded_episodes  # noqa: E402
from sb3_crowdswitch.evaluation import metrics  # noqa: E402
from sb3_crowdswitch.flows import load_administrator, make_administrator  # noqa: E402
from sb3_crowdswitch.model_view import SpaceFitted  # noqa: E402
from sb3_crowdswitch.recipes import preset as load_preset  # noqa: E402
from sb3_crowdswitch.reproduce import Cache, Stages, _fit_flows, _fmt, _jsonable, trained_model  # noqa: E402
from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy  # noqa: E402
from sb3_crowdswitch.switch_settings import fitted_setting_hparams  # noqa: E402
from sb3_crowdswitch.training import algo_recipe, recipe_dataset  # noqa: E402

LEVELS = ("none", "ideal", "paper", "harsh", "lidar")
SCENARIO = "circle_crossing"
#: the paper's real-robot fallback share (Section VI), beside its simulated 60.4 % (Table II)
REAL_ROBOT_SWITCHING_RATE = 0.878
PERCEPTION_COLUMNS = ("n_detections", "false_tracks", "missed")
TABLE_COLUMNS = ("success", "collision", "timeout", "nav_time_mean", "switching_rate", *PERCEPTION_COLUMNS)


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


def _perceived_flows(settings, dataset, fit_level, cache, progress) -> dict:
    """Administrators of the ``random_switch_match`` settings fitted on perceived square-crossing states."""
    env_id = settings["train_env"]
    options = dict(crowdsim.ENV_SPECS[env_id])
    states = None
    flows = {}
    for name in settings["random_switch_match"]:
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
        flows[name] = admin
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


def evaluate_level(level, settings, model, flows, perceived, seeds, options) -> tuple[dict, dict]:
    """Every method under one perception level; returns (metrics by method, episodes by method)."""
    methods = {"ORCA": ORCAPolicy(), "learning": SpaceFitted(model)}
    for name, (admin, _) in flows.items():
        methods[f"proposed ({name})"] = SwitchingPolicy(model, admin)
    for name, admin in perceived.items():
        methods[f"proposed ({name}, perceived fit)"] = SwitchingPolicy(model, admin)
    results, episodes = {}, {}
    for name, policy in methods.items():
        start = time.perf_counter()
        episodes[name] = _evaluate(policy, seeds, options, level)
        results[name] = _summary(episodes[name])
        _report(level, name, results[name], time.perf_counter() - start)
    n_seeds = settings["random_switch_seeds"].get(SCENARIO, settings["random_switch_seeds"]["default"])
    for setting in settings["random_switch_match"]:
        rate = results[f"proposed ({setting})"]["switching_rate"]
        start = time.perf_counter()
        per_seed = [
            _summary(
                _evaluate(
                    SwitchingPolicy(SpaceFitted(model), RandomSwitch(rate, seed=s)), seeds, options, level
                )
            )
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


# ------------------------------------------------------------------------------------------------ figures
def figure_rates(results: dict, path: Path) -> Path:
    """Success and switching rate of each method against the perception level."""
    levels = list(results)
    methods = list(results[levels[0]])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    for method in methods:
        success = [results[level][method]["success"] for level in levels]
        axes[0].plot(levels, success, marker="o", label=method)
        rate = [results[level][method]["switching_rate"] for level in levels]
        if not np.isnan(rate).all():
            axes[1].plot(levels, rate, marker="o", label=method)
    axes[1].axhline(
        REAL_ROBOT_SWITCHING_RATE, color="k", linestyle="--", lw=1, label="paper, real robot (87.8 %)"
    )
    axes[0].set_ylabel("success rate")
    axes[1].set_ylabel("switching rate (share of steps on ORCA)")
    for ax in axes:
        ax.set_xlabel("perception level")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.suptitle(f"{SCENARIO} under perception")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_tracks(episode: Episode, path: Path, title: str) -> Path:
    """One trajectory: true pedestrians (lines), the tracked pedestrians the policy saw (crosses)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_trajectory(ax, episode.trajectory(), title=title, markers=episode.extras.get("active"))
    tracks = episode.extras["tracks"].reshape(-1, 2)
    tracks = tracks[np.isfinite(tracks).all(axis=1)]
    ax.scatter(tracks[:, 0], tracks[:, 1], marker="x", s=10, c="0.35", lw=0.7, label="tracked pedestrians")
    ax.legend(loc="upper right", fontsize=8)
    ax.text(
        0.02,
        0.02,
        f"{episode.outcome} {episode.time:.2f} s; per step {np.mean(episode.extras['false_tracks']):.1f} false "
        f"tracks, {np.mean(episode.extras['missed']):.1f} missed",
        transform=ax.transAxes,
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------- tables
def render_tables(results: dict, settings: dict, meta: dict) -> str:
    n = settings["n_cases"]
    lines = [
        "# Table II under perception",
        "",
        f"{SCENARIO}, {n} test cases (seeds 1000 .. {999 + n}); preset `{meta['preset']}`. "
        "Perception columns are per-step means: detections, confirmed tracks fed by clutter, true pedestrians "
        "without a track.",
        "",
    ]
    for level, per_method in results.items():
        lines += [f"## level `{level}`", "", "| method | " + " | ".join(TABLE_COLUMNS) + " |"]
        lines.append("|" + "---|" * (len(TABLE_COLUMNS) + 1))
        for method, m in per_method.items():
            lines.append(f"| {method} | " + " | ".join(_fmt(m.get(c)) for c in TABLE_COLUMNS) + " |")
        lines.append("")
    fitted = meta.get("perceived_fit", True)
    lines += (
        []
        if not fitted
        else [
            "## Administrator fitted on clean vs perceived states",
            "",
            "| level | setting | success (clean fit) | success (perceived fit) | switching (clean fit) "
            "| switching (perceived fit) |",
            "|---|---|---|---|---|---|",
        ]
    )
    for level, per_method in results.items() if fitted else ():
        for setting in settings["random_switch_match"]:
            clean, perceived = (
                per_method[f"proposed ({setting})"],
                per_method[f"proposed ({setting}, perceived fit)"],
            )
            lines.append(
                f"| {level} | {setting} | {_fmt(clean['success'])} | {_fmt(perceived['success'])} | "
                f"{_fmt(clean['switching_rate'])} | {_fmt(perceived['switching_rate'])} |"
            )
    paper_rate = settings["paper_results"][SCENARIO]["proposed"]["switching_rate"]
    lines += [
        "",
        "## Switching rate against the paper",
        "",
        "| source | switching rate |",
        "|---|---|",
        f"| paper, simulation (Table II) | {paper_rate:.3f} |",
        f"| paper, real robot (Section VI) | {REAL_ROBOT_SWITCHING_RATE:.3f} |",
    ]
    for level in ("none", "paper"):
        if level in results:
            for setting in settings["random_switch_match"]:
                rate = results[level][f"proposed ({setting})"]["switching_rate"]
                lines.append(f"| ours, proposed ({setting}), level `{level}` | {_fmt(rate)} |")
    lines += ["", "## Stage timings (s)", ""] + [f"- {k}: {v:.1f}" for k, v in meta["timings_s"].items()]
    return "\n".join(lines) + "\n"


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
        settings["random_switch_match"] = [s for s in settings["random_switch_match"] if s in flow_files]
        if not settings["random_switch_match"]:
            raise ValueError(f"none of {sorted(flow_files)} is a random_switch_match setting of {preset!r}")
    if random_seeds is not None:
        settings["random_switch_seeds"] = {"default": int(random_seeds)}
    cache = Cache(source / "cache")
    stages = Stages()
    if awac_file is not None:
        from sb3_crowdswitch.model_files import load_model

        model = stages.run("train", lambda: load_model(awac_file, device="cpu"))
    else:
        model, _, _ = stages.run("train", lambda: trained_model(settings, cache, progress))
    if flow_files:
        flows = stages.run(
            "flow",
            lambda: {s: (load_administrator(f), f"file {Path(f).name}") for s, f in flow_files.items()},
        )
    else:
        flows = stages.run("flow", lambda: _fit_flows(settings, cache, progress))
    perceived = {}
    if perceived_fit:
        awac_recipe = algo_recipe("awac", settings["train_env"])
        dataset = stages.run(
            "dataset", lambda: recipe_dataset(settings["train_env"], awac_recipe["dataset"], progress)
        )
        perceived = stages.run(
            "perceived flow",
            lambda: _perceived_flows(settings, dataset, fit_level, Cache(out / "cache"), progress),
        )
    seeds = case_seeds(settings["n_cases"])
    options = settings["scenario_options"].get(SCENARIO, {"scenario": SCENARIO})
    results, example = {}, None
    for level in levels:
        results[level], episodes = stages.run(
            f"evaluate {level}",
            lambda level=level: evaluate_level(level, settings, model, flows, perceived, seeds, options),
        )
        if level == fit_level or example is None:
            method = f"proposed ({settings['random_switch_match'][0]})"
            example = (level, method, episodes[method][0])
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
        "perceived_fit": bool(perceived_fit),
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
    )


if __name__ == "__main__":
    main()
