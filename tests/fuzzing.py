"""Fuzzed observations and actions, and the properties every component must keep on them.

Shared by ``tests/test_fuzz.py`` (a few dozen examples per property, in CI) and ``benchmarks/fuzz_long.py``
(10,000 each). Each ``check_*`` function runs one case and returns its outcome's name; a broken property is
an :class:`Violation` (the long run counts them, the tests fail on them). Allowed refusals are the
documented ``ValueError`` / ``TypeError``; anything else escaping is a violation too.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import crowdsim  # noqa: F401  (registers the envs)
from crowdsim.actions import check_actions
from crowdsim.observation import observation_space
from sb3_crowdswitch.shield import SwitchingShield

ENV_ID = "crowdsim/CircleCrossing-v0"
ACTION_BOX = spaces.Box(-1.0, 1.0, (2,), np.float32)
REFUSALS = (ValueError, TypeError)

SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.3, 1e-30, 1e30, -1e30, 3.4e38, np.nan, np.inf, -np.inf]
FLOATS = st.one_of(st.sampled_from(SPECIAL), st.floats(-12.0, 12.0, width=32), st.floats(width=32))


class Violation(AssertionError):
    """A property broke (its message says which)."""


def base_observations(human_counts=(0, 1, 3, 5, 8), per_count: int = 4) -> dict[int, list[dict]]:
    """Real observations of circle-crossing cases with ``n`` pedestrians, keyed by ``n`` (a few steps in)."""
    pool = {}
    for n in human_counts:
        env, out = gym.make(ENV_ID, human_num=n), []
        for case in range(per_count):
            obs, _ = env.reset(seed=1000 + case)
            for _ in range(case * 3):
                obs = env.step(np.array([1.0, 0.0]))[0]
            out.append(obs)
        pool[n] = out
    return pool


@st.composite
def observations(draw, pool: dict[int, list[dict]]) -> dict[str, np.ndarray]:
    """A crowd observation (one, or a batch of 0-3) from real ones with some entries, masks, dtypes and
    shapes fuzzed: special floats, random masks, padded or cut pedestrian rows, now and then a wrong shape."""
    n = draw(st.sampled_from(sorted(pool)))
    batch = draw(st.sampled_from([None, None, 0, 1, 2, 3]))
    picks = [draw(st.sampled_from(pool[n])) for _ in range(1 if batch is None else batch)]
    obs = {
        k: np.stack([p[k] for p in picks]) if picks else np.zeros((0, *pool[n][0][k].shape), np.float32)
        for k in ("robot", "humans", "mask")
    }
    if draw(st.booleans()):  # overwrite a few entries with special values
        for _ in range(draw(st.integers(1, 4))):
            key = draw(st.sampled_from(["robot", "humans", "mask"]))
            if obs[key].size:
                flat = obs[key].reshape(-1)
                flat[draw(st.integers(0, flat.size - 1))] = draw(FLOATS)
    if draw(st.booleans()) and obs["mask"].size:  # random masks, not only 0 / 1
        obs["mask"] = draw(hnp.arrays(np.float64, obs["mask"].shape, elements=FLOATS)).astype(np.float32)
    extra = draw(st.sampled_from([0, 0, 0, 2, -1]))  # pad rows (mask 0) or drop the last
    if extra > 0:
        obs["humans"] = np.concatenate(
            [obs["humans"], np.zeros((*obs["humans"].shape[:-2], extra, 7), np.float32)], -2
        )
        obs["mask"] = np.concatenate(
            [obs["mask"], np.zeros((*obs["mask"].shape[:-1], extra), np.float32)], -1
        )
    elif extra < 0 and obs["humans"].shape[-2]:
        obs["humans"], obs["mask"] = obs["humans"][..., :-1, :], obs["mask"][..., :-1]
    dtype = draw(st.sampled_from([np.float32, np.float32, np.float64]))
    obs = {k: v.astype(dtype) for k, v in obs.items()}
    if draw(st.integers(0, 9)) == 0:  # a malformed shape: must be refused or fail safe, never crash
        key = draw(st.sampled_from(["robot", "humans", "mask"]))
        obs[key] = obs[key][..., :-1] if obs[key].shape[-1] else np.zeros((*obs[key].shape[:-1], 2), dtype)
    if batch is None:
        obs = {k: v[0] if len(v) else v for k, v in obs.items()}
    return obs


def _shapes():
    return st.sampled_from([(), (2,), (2,), (2,), (1,), (3,), (2, 1), (1, 2), (0,), (2, 2)])


def _arrays(dtype, elements):
    # drawn as float64 / int64 and cast, so that any element value is allowed whatever the dtype
    return (
        _shapes()
        .flatmap(
            lambda shape: hnp.arrays(np.float64 if dtype != np.int64 else np.int64, shape, elements=elements)
        )
        .map(lambda a: a.astype(dtype))
    )


ACTIONS = st.one_of(
    _arrays(np.float32, st.floats(-1e3, 1e3) | st.sampled_from(SPECIAL)),
    _arrays(np.float64, st.floats(-1e3, 1e3) | st.sampled_from(SPECIAL)),
    _arrays(np.int64, st.integers(-3, 3)),
    _arrays(np.bool_, st.sampled_from([0.0, 1.0])),
    _arrays(np.complex64, st.floats(-2, 2)),
    _arrays(np.dtype("U4"), st.floats(-2, 2)),
    _arrays(np.dtype(object), st.floats(-2, 2)),
    FLOATS,
    st.integers(-5, 5),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.lists(FLOATS, min_size=0, max_size=3),
    st.lists(st.lists(st.floats(-2, 2), min_size=2, max_size=2), min_size=1, max_size=2),
)


# ------------------------------------------------------------------------------------------- properties
def _real_humans_finite(obs: dict) -> np.ndarray:
    """(B,) states whose real pedestrian rows (mask > 0.5) are all finite."""
    humans, mask = np.asarray(obs["humans"], np.float64), np.asarray(obs["mask"], np.float64)
    humans, mask = (humans[None], mask[None]) if humans.ndim == 2 else (humans, mask)
    return (np.isfinite(humans).all(axis=2) | (mask <= 0.5)).all(axis=1)


def _check_action_rows(actions: Any, expected_shape: tuple, where: str, box: spaces.Box | None = ACTION_BOX):
    actions = np.asarray(actions)
    if actions.shape != expected_shape:
        raise Violation(f"{where}: action shape {actions.shape}, expected {expected_shape}")
    if not np.isfinite(actions).all():
        raise Violation(f"{where}: non-finite action {actions.tolist()}")
    rows = actions.reshape(-1, 2)
    if box is not None and not all(box.contains(r.astype(np.float32)) for r in rows):
        raise Violation(f"{where}: action out of the action space {actions.tolist()}")


def _expected_rows(obs: dict) -> tuple | None:
    humans = np.asarray(obs["humans"])
    if humans.ndim == 2:
        return (2,)
    if humans.ndim == 3:
        return (len(humans), 2)
    return None


def check_orca(policy, obs: dict) -> str:
    """ORCAPolicy: refuses (ValueError/TypeError) or returns finite actions of at most v_pref (norm <= 1)."""
    try:
        actions, _ = policy.predict(obs)
    except REFUSALS:
        return "refused"
    _check_action_rows(actions, _expected_rows(obs), "ORCAPolicy", box=None)
    if (np.hypot(*np.asarray(actions, np.float64).reshape(-1, 2).T) > 1.0 + 1e-5).any():
        raise Violation(f"ORCAPolicy: action faster than v_pref {np.asarray(actions).tolist()}")
    return "planned"


def check_score(admin, obs: dict) -> str:
    """FlowAdministrator.score: refuses or gives one float64 per state; NaN only for a non-finite pedestrian."""
    try:
        scores = admin.score(obs)
    except REFUSALS:
        return "refused"
    scores = np.asarray(scores)
    shape = _expected_rows(obs)
    if scores.dtype != np.float64 or scores.shape != shape[:-1]:
        raise Violation(
            f"score: dtype {scores.dtype}, shape {scores.shape} for humans {np.shape(obs['humans'])}"
        )
    nan = np.isnan(scores.reshape(-1))
    if (nan & _real_humans_finite(obs)).any():
        raise Violation(f"score: NaN for finite pedestrians {obs}")
    return "nan (fail safe)" if nan.any() else "scored"


def check_switching_policy(policy, obs: dict) -> str:
    """SwitchingPolicy.predict: refuses or returns finite actions in the action space, one per row."""
    try:
        actions, _ = policy.predict(obs)
    except REFUSALS:
        return "refused"
    _check_action_rows(actions, _expected_rows(obs), "SwitchingPolicy")
    return "fallback" if policy.last_active.any() else "learned"


class FuzzedCrowdEnv(gym.Env):
    """A crowd env whose reset and step return the observation it is given (for the shield's fuzz)."""

    metadata: dict = {}

    def __init__(self, max_humans: int = 5) -> None:
        self.observation_space = observation_space(max_humans)
        self.action_space = ACTION_BOX
        self.next_observation: dict | None = None
        self.executed: list = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.next_observation, {}

    def step(self, action):
        self.executed.append(check_actions(action))  # the env's own check: a malformed action raises here
        return self.next_observation, 0.0, False, False, {}


def check_shield_observation(shield: SwitchingShield, obs: dict) -> str:
    """SwitchingShield on a fuzzed observation: it never raises for an observation, and the executed action
    is finite and in the action space (fail safe: the fallback, or a stop)."""
    env = shield.unwrapped
    env.next_observation = obs
    shield.reset(seed=0)
    _, _, _, _, info = shield.step(np.array([0.5, 0.0], dtype=np.float32))
    _check_action_rows(info["shield"]["executed_action"], (2,), "SwitchingShield(observation)")
    return (
        "failsafe" if info["shield"]["failsafe"] else ("fallback" if info["shield"]["active"] else "learned")
    )


def check_shield_action(shield: SwitchingShield, bare: gym.Env, action: Any) -> str:
    """SwitchingShield on a fuzzed action, against the bare env: the env's error for the same input (a
    malformed action is never executed), fail safe for a well-formed non-finite one, else the executed action
    is finite, in the action space and has the direction the env would give it."""
    bare.reset(seed=1000)
    try:
        bare.step(action)
        bare_error = None
    except REFUSALS as err:
        bare_error = (type(err), str(err))
    shield.reset(seed=1000)
    try:
        _, _, _, _, info = shield.step(action)
    except REFUSALS as err:
        if bare_error != (type(err), str(err)):
            raise Violation(f"shield error {err!r} for {action!r}, the env says {bare_error}") from err
        return "refused as the env does"
    executed = info["shield"]["executed_action"]
    _check_action_rows(executed, (2,), "SwitchingShield(action)")
    if bare_error is not None:
        if "finite" not in bare_error[1] or not info["shield"]["failsafe"]:
            raise Violation(f"malformed action {action!r} executed ({bare_error[1]})")
        return "non-finite: fail safe"
    if not info["shield"]["active"]:
        proposed = np.asarray(action, np.float64)
        norm = np.hypot(*proposed)
        got = np.asarray(executed, np.float64)
        # below float32's range (the action space's dtype) a direction is not representable
        if norm > 1e-30 and not np.allclose(got / np.hypot(*got), proposed / norm, atol=1e-5):
            raise Violation(f"shield changed the direction of {action!r} to {executed.tolist()}")
        return "executed"
    return "fallback drove"


def run_counting(check, cases, *args) -> Counter:
    """Outcome counts of ``check(*args, case)`` over ``cases``; violations and unexpected exceptions are
    counted (by kind), not raised (the long fuzz run)."""
    counts: Counter = Counter()
    for case in cases:
        try:
            counts[check(*args, case)] += 1
        except Violation as err:
            counts[f"VIOLATION {str(err).split(':')[0]}"] += 1
        except Exception as err:  # noqa: BLE001 -- an uncaught exception is what this run counts
            counts[f"UNCAUGHT {type(err).__name__}"] += 1
    return counts
