"""Batched evaluation: run a policy over a list of test cases in one crowd batch and summarise them.

All cases run side by side (one ORCA call per step for every human of every case, one ``predict`` call
per step for every robot); a case stops being stepped once its episode ends.  The metrics are CrowdNav's
(success / collision / timeout, navigation time of successes) plus the social-navigation ones the
community expects (path length, minimum separation, personal-space share, jerk; Francis et al. 2023).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from crowdsim.batch import CrowdBatch, polygon_edges
from crowdsim.env import build_config
from crowdsim.outcomes import OUTCOMES

#: test case i has seed 1000 + i (CrowdNav's case offset for the test phase)
TEST_SEED_OFFSET = 1000
#: CrowdNav's validation/training offsets
VAL_SEED_OFFSET, TRAIN_SEED_OFFSET = 0, 2000
PERSONAL_SPACE = 0.45
DANGER_DIST = 0.2
#: discount of CrowdNav's "total reward": gamma ** (t * dt * v_pref)
CROWDNAV_GAMMA = 0.9


def case_seeds(n_cases: int = 500, offset: int = TEST_SEED_OFFSET) -> list[int]:
    """Seeds of CrowdNav's first ``n_cases`` cases of a phase (test: offset 1000)."""
    return [offset + i for i in range(n_cases)]


@dataclass
class Episode:
    """One finished episode (world frame)."""

    case_seed: int
    outcome: str
    time: float
    robot: np.ndarray  # (T + 1, 2) positions
    humans: np.ndarray  # (T + 1, n, 2)
    robot_goal: np.ndarray
    human_goals: np.ndarray
    radii: np.ndarray  # (1 + n,)
    dt: float
    rewards: np.ndarray  # (T,)
    separations: np.ndarray  # (T,) closest robot-human gap during each step
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # per-step values a caller recorded
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))  # (E, 2, 2) static edges
    actions: np.ndarray | None = None  # (T, 2) the robot's actions, when recorded
    observations: dict[str, np.ndarray] | None = None  # key -> (T + 1, ...), when recorded

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def trajectory(self) -> dict:
        """The dict :func:`crowdsim.render.plot_trajectory` draws."""
        return {
            "robot": self.robot,
            "humans": self.humans,
            "robot_goal": self.robot_goal,
            "human_goals": self.human_goals,
            "radii": self.radii,
            "dt": self.dt,
            "obstacles": self.obstacles,
        }


PolicyFn = Callable[[dict], np.ndarray]


def _as_policy_fn(policy) -> PolicyFn:
    if hasattr(policy, "predict"):
        return lambda obs: policy.predict(obs, deterministic=True)[0]
    if callable(policy):
        return policy
    raise TypeError("policy must have an SB3-style predict() or be a callable obs -> actions")


def rollout(
    policy,
    seeds: Sequence[int],
    *,
    env_kwargs: dict | None = None,
    batch_size: int = 500,
    on_step: Callable[[dict, np.ndarray, np.ndarray], dict | None] | None = None,
    record: bool = False,
    progress: bool = False,
) -> list[Episode]:
    """Run ``policy`` once on each case seed; returns the episodes in seed order.

    :param policy: anything with SB3's ``predict(obs, deterministic=True)`` working on batched crowd
        observations (``ORCAPolicy``, an SB3 model, ``SwitchingPolicy``), or a callable obs -> actions.
    :param seeds: case seeds (``case_seeds(500)`` for the standard test set).
    :param env_kwargs: ``CrowdNavEnv`` options (scenario, human_num, robot_visible, ...).
    :param batch_size: cases run side by side.
    :param on_step: optional ``f(obs, actions, active) -> dict of (B,) arrays`` called each step; its values
        for active cases are stored per step in ``Episode.extras`` (e.g. whether a shield was active).
    :param record: keep every observation and action in the episodes (for datasets).
    :param progress: show a tqdm progress bar over cases.

    A policy with a ``start(case_seeds)`` method is told which cases the rows of the coming batch are
    (per-episode behaviour such as mixtures needs it).

    A policy with a ``keep_rows(rows)`` method (:class:`~sb3_crowdswitch.shield.SwitchingPolicy`) is asked
    about running cases only: once an eighth of its rows have finished, the batch it sees narrows to the running
    ones (never below :data:`MIN_POLICY_ROWS` rows), and ``keep_rows`` gets the indices, into its current
    rows, of the rows that stay, so that its per-row state follows them. ``on_step`` then sees the policy's
    rows, whose values are stored for their cases. Without ``record``; other policies see every row.
    """
    act = _as_policy_fn(policy)
    config = build_config(**(env_kwargs or {}))
    episodes: list[Episode] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(seeds), desc="episodes", leave=False)
    narrowing = policy if hasattr(policy, "keep_rows") and not record else None
    for start in range(0, len(seeds), batch_size):
        chunk = list(seeds[start : start + batch_size])
        if hasattr(policy, "start"):
            policy.start(chunk)
        episodes.extend(_run_chunk(act, chunk, config, on_step, record, bar, narrowing))
    if bar is not None:
        bar.close()
    return episodes


#: the fewest rows a narrowed policy batch keeps (padded with finished cases): the policy's kernels pick their
#: code paths by batch size (MKL's small-matrix GEMM below 16 rows rounds differently, the flows' dense
#: attention switches formula below 65,536 elements, e.g. 41 crowds of 5 pedestrians at 64 hidden units), so
#: that a case's actions do not depend on how many others still run, a batch never gets narrower than this
MIN_POLICY_ROWS = 64


def _narrowed(rows: np.ndarray, active: np.ndarray, policy) -> np.ndarray:
    """The cases the policy's batch holds from now on: ``rows`` (case indices, the batch's row order) less
    the finished ones once they are an eighth of it, padded with finished ones up to :data:`MIN_POLICY_ROWS`; the
    policy is told which of its rows stay."""
    running = active[rows]
    if len(rows) <= MIN_POLICY_ROWS or 8 * (len(rows) - int(running.sum())) < len(rows):
        return rows
    keep = padded_rows(running)
    policy.keep_rows(keep)
    return rows[keep]


def padded_rows(wanted: np.ndarray) -> np.ndarray:
    """The indices of ``wanted``'s True rows, with its first False rows added up to :data:`MIN_POLICY_ROWS`
    (ascending): the rows a batched network is asked about when only some are needed."""
    keep = np.flatnonzero(wanted)
    if len(keep) < MIN_POLICY_ROWS:
        padding = np.flatnonzero(~wanted)[: MIN_POLICY_ROWS - len(keep)]
        keep = np.sort(np.concatenate([keep, padding]))
    return keep


def _scattered(values: dict, rows: np.ndarray, n: int) -> dict:
    """``on_step``'s values for the policy's rows as arrays over all ``n`` cases (zero for the others, which are
    finished: their episodes never read them)."""
    out = {}
    for key, value in values.items():
        value = np.asarray(value)
        out[key] = np.zeros((n, *value.shape[1:]), dtype=value.dtype)
        out[key][rows] = value
    return out


def _run_chunk(
    act: PolicyFn, seeds: list[int], config, on_step, record: bool, bar, narrowing=None
) -> list[Episode]:
    """The episodes of one batch of cases; ``narrowing``: the policy whose batch narrows to the running cases
    (see :func:`rollout`), or None."""
    n = len(seeds)
    sim = CrowdBatch(config, num_envs=n)
    sim.reset_envs(np.arange(n), sim.generate_many(seeds))  # every case's layout in one draw
    active = np.ones(n, dtype=bool)
    rows = np.arange(n)  # the cases of the policy's batch, in its row order
    positions = [sim.positions.copy()]
    rewards, separations, extras, observations, actions_taken = [], [], [], [], []
    outcomes = [""] * n
    end_step = np.zeros(n, dtype=np.int64)
    step = 0
    while active.any():
        if narrowing is not None:
            rows = _narrowed(rows, active, narrowing)
        whole = len(rows) == n
        obs = sim.observe() if whole else sim.observe(rows)
        proposed = np.asarray(act(obs), dtype=np.float64).reshape(len(rows), 2)
        if whole:
            actions = proposed
        else:  # finished cases are not stepped: their actions are never read
            actions = np.zeros((n, 2))
            actions[rows] = proposed
        if record:
            observations.append(obs)
            actions_taken.append(actions)
        if on_step is not None:
            values = on_step(obs, proposed, active[rows]) or {}
            extras.append(values if whole else _scattered(values, rows, n))
        result = sim.step(actions, active=active)
        positions.append(sim.positions.copy())
        rewards.append(result.rewards)
        separations.append(np.where(active, result.min_dist, np.nan))
        step += 1
        done = (result.terminated | result.truncated) & active
        for b in np.flatnonzero(done):
            outcomes[b] = OUTCOMES[result.outcome[b]]
            end_step[b] = step
        active &= ~done
        if bar is not None and done.any():
            bar.update(int(done.sum()))
    if record:
        observations.append(sim.observe())
    positions_arr = np.stack(positions)  # (T + 1, B, 1 + n, 2)
    rewards_arr, sep_arr = np.stack(rewards), np.stack(separations)
    # each recorded value as one (T, B) array, so that an episode's series is a slice of it
    extras_arr = {
        key: np.stack([np.asarray(e[key]) for e in extras]) for key in (extras[0] if extras else {})
    }
    episodes = []
    for b, seed in enumerate(seeds):
        t = end_step[b]
        layout = sim.layout(b)
        episode_extras = {key: values[:t, b].copy() for key, values in extras_arr.items()}
        episodes.append(
            Episode(
                case_seed=seed,
                outcome=outcomes[b],
                time=float(t * config.time_step),
                robot=positions_arr[: t + 1, b, 0],
                humans=positions_arr[: t + 1, b, 1:],
                robot_goal=layout.robot_goal,
                human_goals=layout.human_goals,
                radii=sim.radii[b].copy(),
                dt=config.time_step,
                rewards=rewards_arr[:t, b],
                separations=sep_arr[:t, b],
                extras=episode_extras,
                obstacles=polygon_edges(layout.obstacles),
                actions=np.stack([a[b] for a in actions_taken[:t]]) if record else None,
                observations={k: np.stack([o[k][b] for o in observations[: t + 1]]) for k in observations[0]}
                if record
                else None,
            )
        )
    return episodes


def jerk(robot: np.ndarray, dt: float) -> float:
    """Mean norm of the third finite difference of the robot's positions (m/s^3); 0 for short paths."""
    if len(robot) < 5:
        return 0.0
    third = np.diff(robot, n=3, axis=0) / dt**3
    return float(np.mean(np.hypot(third[:, 0], third[:, 1])))


def summarize(episodes: Sequence[Episode], time_limit: float | None = None) -> dict[str, float]:
    """Aggregate metrics (CrowdNav's plus social-navigation ones); std is the population std as CrowdNav."""
    if not episodes:
        raise ValueError("no episodes to summarise")
    outcomes = np.array([e.outcome for e in episodes])
    successes = [e for e in episodes if e.success]
    times = np.array([e.time for e in successes])
    separations = np.concatenate([e.separations for e in episodes])
    finite = separations[np.isfinite(separations)]
    discounted = [
        float(np.sum(CROWDNAV_GAMMA ** (np.arange(1, len(e.rewards) + 1) * e.dt) * e.rewards))
        for e in episodes
    ]
    return {
        "episodes": len(episodes),
        "success": float(np.mean(outcomes == "success")),
        "collision": float(np.mean(outcomes == "collision")),
        "timeout": float(np.mean(outcomes == "timeout")),
        # CrowdNav reports the time limit when nothing succeeded; NaN is more honest
        "nav_time_mean": float(times.mean()) if len(times) else float("nan"),
        "nav_time_std": float(times.std()) if len(times) else float("nan"),
        "path_length": float(np.mean([np.sum(np.hypot(*np.diff(e.robot, axis=0).T)) for e in successes]))
        if successes
        else float("nan"),
        "min_dist": float(finite.min()) if len(finite) else float("inf"),
        "mean_min_dist": float(np.mean([np.nanmin(e.separations) for e in episodes if len(e.separations)])),
        "personal_space_share": float(np.mean(finite < PERSONAL_SPACE)) if len(finite) else 0.0,
        "danger_frequency": float(np.mean(finite < DANGER_DIST)) if len(finite) else 0.0,
        "jerk": float(np.mean([jerk(e.robot, e.dt) for e in episodes])),
        "discounted_return": float(np.mean(discounted)),
        "mean_return": float(np.mean([e.rewards.sum() for e in episodes])),
    }
