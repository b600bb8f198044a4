"""Offline transitions in SB3 replay buffers: filling a buffer from transition arrays, minibatches from tensors.

The arrays come from :func:`sb3_crowdswitch.dataset_files.load_transitions`; this module knows SB3's buffer
layout (``(rows, n_envs, ...)`` cells) and nothing of Minari.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


def buffer_capacity(n_transitions: int, requested: int | None, extra: int, n_envs: int) -> int:
    """
    The capacity of a buffer for ``n_transitions``: ``requested`` raised to ``n_transitions`` if given, else
    ``n_transitions + extra``, rounded up to whole rows of ``n_envs`` cells (so SB3 keeps exactly that many rows).
    """
    capacity = max(requested, n_transitions) if requested is not None else n_transitions + extra
    return math.ceil(capacity / n_envs) * n_envs


def scale_dataset_actions(
    actions: np.ndarray, action_space: spaces.Box, scale: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """
    Dataset actions clipped to the action Box (with a warning saying how many lay outside) and mapped to
    [-1, 1] by ``scale`` (the policy's ``scale_action``), as SB3 stores actions.
    """
    low, high = action_space.low, action_space.high
    outside = int(np.sum(np.any((actions < low - 1e-6) | (actions > high + 1e-6), axis=1)))
    if outside:
        warnings.warn(
            f"{outside} dataset actions lie outside the action space and were clipped", stacklevel=4
        )
    return scale(np.clip(actions, low, high)).astype(np.float32)


def fill_buffer(buffer: ReplayBuffer, data: dict[str, Any]) -> None:
    """Vectorised fill of an empty SB3 (Dict)ReplayBuffer with ``n`` transitions, laid out over ``n_envs``."""
    n, n_envs = len(data["rewards"]), buffer.n_envs
    rows = math.ceil(n / n_envs)
    if rows > buffer.buffer_size:
        raise ValueError(f"{n} transitions do not fit a buffer of {buffer.buffer_size} x {n_envs}")
    # (row, env) cells beyond n repeat the first transitions (at most n_envs - 1 duplicates)
    index = np.arange(rows * n_envs) % n

    def cells(values: np.ndarray) -> np.ndarray:
        return values[index].reshape(rows, n_envs, *values.shape[1:])

    if isinstance(buffer, DictReplayBuffer):
        for key in buffer.observations:
            buffer.observations[key][:rows] = cells(data["observations"][key])
            buffer.next_observations[key][:rows] = cells(data["next_observations"][key])
    else:
        buffer.observations[:rows] = cells(data["observations"][None])
        buffer.next_observations[:rows] = cells(data["next_observations"][None])
    buffer.actions[:rows] = cells(data["actions"])
    buffer.rewards[:rows] = cells(data["rewards"].astype(np.float32))
    # truncation is not terminal: the target bootstraps through time limits
    buffer.dones[:rows] = cells(data["terminations"].astype(np.float32))
    buffer.timeouts[:rows] = 0.0
    buffer.pos = rows % buffer.buffer_size
    buffer.full = rows == buffer.buffer_size


class BufferTensors:
    """
    The transitions of an SB3 ``ReplayBuffer`` / ``DictReplayBuffer`` as flat tensors on the buffer's device,
    sampled with the same ``np.random`` draws as ``buffer.sample()`` (same batches for the same seed).

    SB3's ``sample`` gathers every field with numpy fancy indexing and copies each into a new tensor: about a
    dozen array operations per gradient step. Here the fields are viewed once (on the CPU the tensors share the
    buffer's memory) and a step costs one ``index_select`` per field. The view is valid while the buffer's
    ``pos`` and ``full`` stay as they were (:meth:`matches`); offline training never changes them.

    :param buffer: a buffer without ``optimize_memory_usage`` (its next observations are stored)
    """

    def __init__(self, buffer: ReplayBuffer) -> None:
        if buffer.optimize_memory_usage:
            raise ValueError(
                "BufferTensors needs a buffer with next observations (optimize_memory_usage=False)"
            )
        self.buffer = buffer
        self.state = (buffer.pos, buffer.full)
        n_cells = buffer.buffer_size * buffer.n_envs

        def flat(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array.reshape(n_cells, *array.shape[2:]), device=buffer.device)

        if isinstance(buffer, DictReplayBuffer):
            self.observations = {key: flat(value) for key, value in buffer.observations.items()}
            self.next_observations = {key: flat(value) for key, value in buffer.next_observations.items()}
        else:
            self.observations = flat(buffer.observations)
            self.next_observations = flat(buffer.next_observations)
        self.actions = flat(buffer.actions)
        # as SB3: a transition cut by a time limit is not terminal
        self.dones = flat((buffer.dones * (1 - buffer.timeouts)).astype(buffer.dones.dtype)).reshape(-1, 1)
        self.rewards = flat(buffer.rewards).reshape(-1, 1)

    def matches(self, buffer: ReplayBuffer) -> bool:
        """Whether this view still describes ``buffer``'s transitions."""
        return buffer is self.buffer and (buffer.pos, buffer.full) == self.state

    def sample(self, batch_size: int) -> ReplayBufferSamples:
        """``buffer.sample(batch_size)`` without a VecNormalize env, as tensors gathered on the device."""
        buffer = self.buffer
        upper_bound = buffer.buffer_size if buffer.full else buffer.pos
        # the draws of SB3's BaseBuffer.sample and ReplayBuffer._get_samples, in their order
        batch_inds = np.random.randint(0, upper_bound, size=batch_size)  # noqa: NPY002  (SB3 seeds np.random)
        env_indices = np.random.randint(0, high=buffer.n_envs, size=(len(batch_inds),))  # noqa: NPY002
        index = th.as_tensor(batch_inds * buffer.n_envs + env_indices, device=self.actions.device)

        def take(values):
            if isinstance(values, dict):
                return {key: value.index_select(0, index) for key, value in values.items()}
            return values.index_select(0, index)

        return ReplayBufferSamples(
            observations=take(self.observations),
            actions=take(self.actions),
            next_observations=take(self.next_observations),
            dones=take(self.dones),
            rewards=take(self.rewards),
        )


def sampler(
    buffer: ReplayBuffer, vec_normalize_env: VecNormalize | None, cached: BufferTensors | None
) -> tuple[Callable[[int], ReplayBufferSamples], BufferTensors | None]:
    """
    The minibatch source of offline training on ``buffer`` and the :class:`BufferTensors` behind it (``cached``
    while it still :meth:`~BufferTensors.matches` the buffer): the same batches as SB3's ``sample()`` for the
    same seed, without its per-step array copies. SB3's ``sample()`` itself (and ``None``) where those tensors
    cannot stand in for it: a VecNormalize env, a buffer of another class, ``optimize_memory_usage``.
    """
    if (
        vec_normalize_env is not None
        or type(buffer) not in (ReplayBuffer, DictReplayBuffer)
        or buffer.optimize_memory_usage
    ):
        return (lambda batch_size: buffer.sample(batch_size, env=vec_normalize_env)), None
    tensors = cached if cached is not None and cached.matches(buffer) else BufferTensors(buffer)
    return tensors.sample, tensors
