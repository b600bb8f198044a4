"""The switching shield as a gymnasium wrapper around one crowd env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from typing_extensions import Unpack

from crowdsim.actions import ACTION_SHAPE, limit_norm
from crowdsim.observation import as_batch
from sb3_crowdswitch.shield.decision import checked_actions, fallback_actions, score_rows
from sb3_crowdswitch.shield.protocols import Administrator
from sb3_crowdswitch.shield.switching import Switching, SwitchOptions


class SwitchingShield(gym.Wrapper, gym.utils.RecordConstructorArgs, Switching):
    """
    Post-posed shield around a crowd env: each step the agent's action is executed unless the administrator
    finds the current observation unfamiliar (or a trigger fires), in which case the fallback's (default
    ``ORCAPolicy``) is.

    The decision for a step is made on the observation the agent acts on: :meth:`reset` and :meth:`step`
    score each new observation and decide the next step's mode; :meth:`step` then executes the agent's or
    the fallback's action and reports what it did. The caller's action array is never modified.

    ``info["shield"]`` on every step holds ``active`` (the fallback drove this step), ``score`` (of the
    observation this step was decided on), ``threshold``, ``exit_threshold``, ``failsafe``, ``triggered``
    (names of the triggers that handed this step to the fallback), ``proposed_action``, ``executed_action``,
    ``fallback_failed``, ``switches`` and ``fallback_steps`` (this episode). On :meth:`reset` it announces
    the decision for the first step (same keys, no actions).

    Wrapper order: the shield goes directly on the crowd env, *before* any observation flattening or
    normalisation (the administrator and ORCA read the crowd ``Dict`` observation), e.g.
    ``FlattenObservation(SwitchingShield(gym.make("crowdsim/CircleCrossing-v0"), adm))``. When an SB3 model
    trains on a shielded env it stores the action it *proposed*, not the executed one; use
    ``info["shield"]["executed_action"]`` if an algorithm needs the latter.

    Actions: the proposed action is checked exactly as the crowd env checks it
    (:func:`crowdsim.actions.check_actions`), whoever drives: a scalar, a wrong shape, a bool, string or object
    array raises the env's TypeError / ValueError before anything runs. The executed action is limited as the
    env limits it (:func:`crowdsim.actions.limit_norm`: a vector longer than 1 is scaled back to norm 1, its
    direction kept) and cast to the action space's dtype, so it always lies in the action space. ``step``
    before ``reset`` raises :class:`gymnasium.error.ResetNeeded`.

    Fail safe: a non-finite or malformed observation, an administrator exception, a NaN score, a trigger that
    fails or a well-formed proposed action with a non-finite entry (which the bare env would refuse) switches
    to the fallback and sets ``info["shield"]["failsafe"]`` (trigger failures: ``triggered`` and
    ``trigger_error``); when the fallback cannot plan (exception or non-finite action) the robot stops (zero
    action) and ``fallback_failed`` is set.

    Crowd sizes: an observation without pedestrians (``human_num=0``) scores the administrator's
    ``empty_score`` (a :class:`~sb3_crowdswitch.FlowAdministrator`'s default, ``-inf``, leaves the learned
    policy in control) and the fallback plans around no one.

    :param env: a crowdsim env (Dict observation with ``humans`` and ``mask``).
    :param administrator: ``FlowAdministrator``, ``RandomSwitch`` or anything with ``score`` and ``threshold``.
    :param options: the switching options by keyword (:class:`~sb3_crowdswitch.shield.switching.Switching`:
        ``fallback``, ``threshold``, ``exit_threshold``, ``min_dwell``, ``triggers``; their defaults are the
        administrator's); the triggers are asked with the observation and the proposed action whenever the
        learned policy would drive.
    """

    def __init__(self, env: gym.Env, administrator: Administrator, **options: Unpack[SwitchOptions]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, administrator=administrator, **options)
        gym.Wrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or not {"humans", "mask"} <= set(space.spaces):
            raise ValueError(
                "SwitchingShield needs the crowd Dict observation (humans, mask): wrap the crowd env with the "
                "shield first and flatten / normalise observations outside it"
            )
        if not (isinstance(env.action_space, spaces.Box) and env.action_space.shape == ACTION_SHAPE):
            raise ValueError(
                f"SwitchingShield needs the crowd env's Box{ACTION_SHAPE} action, got {env.action_space}"
            )
        Switching.__init__(self, administrator, **options)
        self.last_observation: dict[str, np.ndarray] | None = None
        self._batched: dict[str, np.ndarray] | None = None  # last_observation with a batch axis, if valid
        self._score = float("nan")
        self._failsafe = False
        self._error: str | None = None

    def _decide(self, observation: dict[str, np.ndarray]) -> None:
        self.last_observation, self._batched = observation, None
        try:
            obs, single = as_batch(observation)
        except (TypeError, ValueError) as err:  # the env broke its contract: fail safe, the robot stops
            obs, single, self._error = None, False, f"{type(err).__name__}: {err}"
        if obs is not None and single:
            self._batched = obs
            scores, failsafe, self._error = score_rows(self.administrator, obs)
        else:
            scores, failsafe = np.full(1, np.nan), np.ones(1, dtype=bool)
            if obs is not None:
                self._error = f"expected one crowd observation, got robot of shape {obs['robot'].shape}"
        self._score, self._failsafe = float(scores[0]), bool(failsafe[0])
        self.switch.update(scores, failsafe)

    def _info(self) -> dict[str, Any]:
        info = {
            "active": bool(self.switch.active[0]),
            "score": self._score,
            "threshold": self.threshold,
            "exit_threshold": self.exit_threshold,
            "failsafe": self._failsafe,
            "triggered": (),
            "switches": int(self.switch.switches[0]),
            "fallback_steps": int(self.switch.fallback_steps[0]),
        }
        if self._error is not None:
            info["error"] = self._error
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        observation, info = self.env.reset(seed=seed, options=options)
        self.switch.reset()
        self._decide(observation)
        info["shield"] = self._info()
        return observation, info

    def action(self, action: Any) -> np.ndarray:
        """The action that :meth:`step` would execute for ``action`` now (a new array). It applies the step's
        decision, triggers included: call it for the step about to be taken, not to look ahead."""
        return self._execute(action)[0]

    def _execute(self, action: Any) -> tuple[np.ndarray, bool, tuple[str, ...], str | None]:
        if self.last_observation is None:
            raise ResetNeeded("SwitchingShield: call reset() before step()")
        proposed, non_finite = checked_actions(action, None)  # the env's errors, whoever drives
        if non_finite[0]:
            self._failsafe = True
            self.switch.force(non_finite)
        triggered, trigger_error = (), None
        if len(self.triggers) and not self.switch.active[0] and self._batched is not None:
            fired, trigger_error = self.triggers.fire(self._batched, proposed[None], np.ones(1, dtype=bool))
            triggered = tuple(name for name, hit in zip(self.triggers.names, fired[0], strict=True) if hit)
            if triggered:
                self.switch.force(np.ones(1, dtype=bool))
        fallback_failed = False
        if self.switch.active[0]:
            if self._batched is not None:
                actions, failed = fallback_actions(self.fallback, self._batched)
                executed, fallback_failed = actions[0], bool(failed[0])
            else:
                executed, fallback_failed = np.zeros(ACTION_SHAPE), True
        else:
            executed = proposed
        # the env's own norm limit (direction kept), so the executed action lies in the action space
        return limit_norm(executed).astype(self.action_space.dtype), fallback_failed, triggered, trigger_error

    def step(self, action: Any):
        executed, fallback_failed, triggered, trigger_error = self._execute(action)
        info_shield = self._info()
        info_shield.update(
            triggered=triggered,
            proposed_action=np.array(action, copy=True),
            executed_action=executed.copy(),
            fallback_failed=fallback_failed,
        )
        if trigger_error is not None:
            info_shield["trigger_error"] = trigger_error
        observation, reward, terminated, truncated, info = self.env.step(executed)
        info["shield"] = info_shield
        self._decide(observation)
        return observation, reward, terminated, truncated, info
