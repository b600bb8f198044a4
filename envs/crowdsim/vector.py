"""``CrowdNavVectorEnv``: B crowd episodes stepped with one batched ORCA call, as a gymnasium ``VectorEnv``."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from crowdsim.batch import CrowdBatch
from crowdsim.env import build_config, check_reset_options, draw_case_seed
from crowdsim.observation import observation_space

_SUPPORTED_AUTORESET = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)


class CrowdNavVectorEnv(VectorEnv):
    """``num_envs`` crowd environments advanced together (the same options as :class:`CrowdNavEnv`).

    Each sub-environment behaves exactly like a single ``CrowdNavEnv`` with the same seeds: ``reset(seed=s)``
    seeds sub-env i with ``s + i`` (a list seeds each one), and autoresets draw the next case seed from the
    sub-env's own generator as a single env's unseeded ``reset()`` does.

    :param num_envs: number of sub-environments B.
    :param scenario: scenario name or instance (see :class:`CrowdNavEnv`).
    :param autoreset_mode: gymnasium's ``NEXT_STEP`` (default) or ``SAME_STEP`` (final obs in ``info``).
    :param options: any other :class:`CrowdNavEnv` option.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        scenario="circle_crossing",
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **options: Any,
    ) -> None:
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode not in _SUPPORTED_AUTORESET:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in _SUPPORTED_AUTORESET]}")
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.config = build_config(scenario, **options)
        self.sim = CrowdBatch(self.config, num_envs=num_envs)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.config.max_humans, self.sim.max_segments)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.case_seeds = np.full(num_envs, -1, dtype=np.int64)
        self._generators: list[np.random.Generator | None] = [None] * num_envs
        self._pending_reset = np.zeros(num_envs, dtype=bool)
        self._started = False

    def _reset_rows(self, rows: np.ndarray, seeds: list[int | None] | None = None) -> np.ndarray:
        """Start new episodes in sub-envs ``rows``, all in one batch reset; their case seeds.

        A given seed reseeds the sub-env's generator and is the case seed (``reset(seed=...)``); without one the
        case seed is drawn from the sub-env's generator, as a single env's unseeded ``reset()`` draws it.
        """
        case_seeds = np.empty(len(rows), dtype=np.int64)
        for k, index in enumerate(rows.tolist()):
            seed = None if seeds is None else seeds[k]
            if seed is not None:
                self._generators[index], _ = seeding.np_random(int(seed))
            elif self._generators[index] is None:
                self._generators[index], _ = seeding.np_random()
            case_seeds[k] = int(seed) if seed is not None else draw_case_seed(self._generators[index])
        self.sim.reset_envs(rows, self.sim.generate_many(case_seeds))
        self.case_seeds[rows] = case_seeds
        return case_seeds

    def _add_reset_infos(self, infos: dict, rows: np.ndarray, case_seeds: np.ndarray) -> dict:
        """What ``_add_info`` adds for the reset infos ``{"case_seed": s, "time": 0.0}`` of ``rows``, in one go
        (the same arrays and masks; rows reset here were not stepped, so they hold no other entry)."""
        for key, values, dtype in (("case_seed", case_seeds, np.int64), ("time", 0.0, np.float64)):
            if key not in infos:
                infos[key] = np.zeros(self.num_envs, dtype=dtype)
                infos["_" + key] = np.zeros(self.num_envs, dtype=bool)
            infos[key][rows] = values
            infos["_" + key][rows] = True
        return infos

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"need {self.num_envs} seeds, got {len(seeds)}")
        layout = check_reset_options(options)
        if layout is not None:
            raise ValueError("options['layout'] is for single environments; reset sub-envs individually")
        rows = np.arange(self.num_envs)
        infos = self._add_reset_infos({}, rows, self._reset_rows(rows, seeds))
        self._pending_reset[:] = False
        self._started = True
        return self.sim.observe(), infos

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        if actions.shape[1] != 2:
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {np.shape(actions)}")
        resetting = self._pending_reset.copy()
        result = self.sim.step(actions, active=~resetting)
        infos = result.batched_infos()
        rows = np.flatnonzero(resetting)
        if len(rows):
            infos = self._add_reset_infos(infos, rows, self._reset_rows(rows))
        done = result.terminated | result.truncated
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP and done.any():
            final_obs = self.sim.observe()
            ended = np.flatnonzero(done)
            for i in ended:
                final = {"final_obs": {k: v[i] for k, v in final_obs.items()}, "final_info": result.info(i)}
                infos = self._add_info(infos, final, i)
            self._reset_rows(ended)
            self._pending_reset[:] = False
        else:
            self._pending_reset = done
        return self.sim.observe(), result.rewards, result.terminated, result.truncated, infos

    def state(self, index: int) -> dict[str, np.ndarray]:
        """World-frame state of sub-environment ``index``."""
        return self.sim.state(index)
