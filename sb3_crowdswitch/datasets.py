"""Offline datasets: roll a behaviour policy out in the batched crowd simulator and store a local Minari dataset.

Nothing touches a hub: datasets are written under ``$MINARI_DATASETS_PATH`` (Minari's default
``~/.minari/datasets`` otherwise) by :mod:`sb3_crowdswitch.dataset_files`, which also reads them back.

Behaviours (``behavior=``) are rule-based policies, optionally with Gaussian action noise and mixed per
episode (each episode draws one policy).  The paper does not say which policy produced its 200
square-crossing episodes; ``"default"`` is our choice, and ``docs/datasets.md`` records what we tried.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

import crowdsim
from crowdsim import LinearPolicy, ORCAPolicy
from crowdsim.observation import ROBOT_DIM
from crowdsim.rollout import TRAIN_SEED_OFFSET, Episode, rollout
from sb3_crowdswitch.dataset_files import prepare_new_dataset, write_dataset

if TYPE_CHECKING:
    import minari

RULE_POLICIES = {"orca": ORCAPolicy, "linear": LinearPolicy}


@dataclass
class Behavior:
    """A per-episode mixture of rule-based policies with Gaussian action noise.

    :param weights: policy name (``orca``, ``linear``) -> probability of driving a whole episode.
    :param noise_std: standard deviation of the Gaussian noise added to each action component.
    :param seed: seed of the mixture draws and the noise (the dataset seed by default).
    """

    weights: Mapping[str, float]
    noise_std: float = 0.0
    seed: int | None = None
    _rng: np.random.Generator = field(init=False, repr=False)
    _rows: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        unknown = set(self.weights) - set(RULE_POLICIES)
        if unknown or not self.weights:
            raise ValueError(
                f"behaviour weights must name policies from {sorted(RULE_POLICIES)}, got {dict(self.weights)}"
            )
        total = float(sum(self.weights.values()))
        if total <= 0 or any(w < 0 for w in self.weights.values()):
            raise ValueError(
                f"behaviour weights must be non-negative and sum to > 0, got {dict(self.weights)}"
            )
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        self.names = list(self.weights)
        self.probs = np.array([self.weights[n] / total for n in self.names])
        self.policies = [RULE_POLICIES[n]() for n in self.names]
        self._rng = np.random.default_rng(self.seed)
        self._rows = np.zeros(0, dtype=np.int64)

    def start(self, case_seeds: Sequence[int]) -> None:
        """Draw which policy drives each of the coming episodes."""
        self._rows = self._rng.choice(len(self.names), size=len(case_seeds), p=self.probs)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        batch = np.asarray(observation["robot"]).reshape(-1, ROBOT_DIM).shape[0]
        if len(self._rows) != batch:
            self.start(range(batch))
        actions = np.zeros((batch, 2))
        for k, policy in enumerate(self.policies):
            rows = self._rows == k
            if rows.any():
                actions[rows] = policy.predict(observation)[0].reshape(batch, 2)[rows]
        if self.noise_std > 0:
            actions = actions + self._rng.normal(0.0, self.noise_std, size=actions.shape)
        return effective_actions(actions), None

    def describe(self) -> dict:
        return {
            "weights": {n: float(p) for n, p in zip(self.names, self.probs, strict=True)},
            "noise_std": self.noise_std,
        }


def effective_actions(actions: np.ndarray) -> np.ndarray:
    """What the env executes: vectors longer than 1 scaled back to norm 1 (so they lie in the action box)."""
    norms = np.hypot(actions[:, 0], actions[:, 1])
    return (actions / np.maximum(norms, 1.0)[:, None]).astype(np.float32)


#: named behaviours; "default" is the one the recipes use (docs/datasets.md says why)
BEHAVIORS: dict[str, dict] = {
    "orca": {"weights": {"orca": 1.0}},
    "linear": {"weights": {"linear": 1.0}},
    "noisy_orca": {"weights": {"orca": 1.0}, "noise_std": 0.2},
    "noisy_linear": {"weights": {"linear": 1.0}, "noise_std": 0.2},
    "mixture": {"weights": {"orca": 0.5, "linear": 0.5}, "noise_std": 0.1},
    "default": {"weights": {"orca": 0.5, "linear": 0.5}, "noise_std": 0.1},
}


def make_behavior(behavior: str | Mapping | Behavior, seed: int | None) -> Behavior:
    """A :class:`Behavior` from a name of :data:`BEHAVIORS`, a dict of its fields, or an instance."""
    if isinstance(behavior, Behavior):
        return behavior
    if isinstance(behavior, str):
        if behavior not in BEHAVIORS:
            raise ValueError(f"unknown behavior {behavior!r}; known: {sorted(BEHAVIORS)}")
        behavior = BEHAVIORS[behavior]
    try:
        return Behavior(**{"seed": seed, **dict(behavior)})
    except TypeError as err:
        raise ValueError(f"bad behavior specification {behavior!r}: {err}") from None


def default_dataset_id(env_id: str, behavior_name: str, n_episodes: int, seed: int) -> str:
    env_name = env_id.split("/")[-1].split("-v")[0].lower()
    return f"crowdswitch/{env_name}/{behavior_name}-n{n_episodes}-s{seed}-v0"


def _env_options(env_id: str) -> dict:
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as err:
        raise ValueError(f"unknown environment id {env_id!r}: {err}") from None
    if spec.entry_point != "crowdsim.env:CrowdNavEnv":
        raise ValueError(f"{env_id!r} is not a crowdsim environment")
    return dict(spec.kwargs)


def _episode_fields(episode: Episode) -> dict:
    """The fields of a Minari episode (:func:`~sb3_crowdswitch.dataset_files.write_dataset`) of a rollout."""
    length = len(episode.actions)
    terminations = np.zeros(length, dtype=bool)
    truncations = np.zeros(length, dtype=bool)
    if episode.outcome == "timeout":
        truncations[-1] = True
    else:
        terminations[-1] = True
    return dict(
        seed=episode.case_seed,
        observations={k: v.astype(np.float32) for k, v in episode.observations.items()},
        actions=effective_actions(episode.actions),
        rewards=episode.rewards.astype(np.float64).tolist(),
        terminations=terminations.tolist(),
        truncations=truncations.tolist(),
        infos={"outcome_success": np.array([episode.success] * length)},
    )


def collect(
    env_id: str,
    n_episodes: int,
    *,
    behavior: str | Mapping | Behavior = "default",
    seed: int = TRAIN_SEED_OFFSET,
    dataset_id: str | None = None,
    env_kwargs: dict | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> minari.MinariDataset:
    """Roll ``behavior`` out for ``n_episodes`` and write a local Minari dataset.

    :param env_id: a registered crowdsim environment (``crowdsim/SquareCrossing-v0`` in the paper).
    :param n_episodes: number of episodes (the paper: 200).
    :param behavior: a name of :data:`BEHAVIORS`, a dict of :class:`Behavior` fields, or a Behavior.
    :param seed: episode i uses case seed ``seed + i`` (CrowdNav's training cases start at 2000); the
        behaviour's own draws are seeded with it too, so the same arguments give the same dataset.
    :param dataset_id: Minari id; default ``crowdswitch/<env>/<behavior>-n<N>-s<seed>-v0``.
    :param env_kwargs: extra ``CrowdNavEnv`` options on top of the registered ones.
    :param overwrite: replace an existing local dataset with the same id (else it is an error).
    :return: the dataset, as :func:`~sb3_crowdswitch.dataset_files.open_dataset` opens it.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    options = {**_env_options(env_id), **(env_kwargs or {})}
    name = behavior if isinstance(behavior, str) else "custom"
    policy = make_behavior(behavior, seed)
    dataset_id = dataset_id or default_dataset_id(env_id, name, n_episodes, seed)
    prepare_new_dataset(dataset_id, overwrite)
    seeds = [seed + i for i in range(n_episodes)]
    episodes = rollout(policy, seeds, env_kwargs=options, record=True, progress=progress)
    env = gym.make(env_id, **(env_kwargs or {}))
    return write_dataset(
        dataset_id,
        [_episode_fields(e) for e in episodes],
        env,
        algorithm_name=f"crowdswitch-behavior:{name}",
        description=f"{n_episodes} episodes of {env_id} driven by behaviour {name!r} {policy.describe()}",
        metadata={
            "crowdswitch_behavior": name,
            "crowdswitch_behavior_spec": repr(policy.describe()),
            "crowdswitch_seed": seed,
            "crowdswitch_case_seeds": f"{seeds[0]}..{seeds[-1]}",
            "crowdswitch_env_kwargs": repr(env_kwargs or {}),
            "crowdswitch_version": crowdsim.__version__,
        },
    )
