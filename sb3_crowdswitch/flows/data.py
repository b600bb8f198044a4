"""Crowd states for the flow: from a Minari dataset, a stacked observation dict or a list of observations."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: the per-human observation row (crowdsim.observation)
HUMAN_FEATURES = ("px", "py", "vx", "vy", "radius", "dist", "radius_sum")


def feature_indices(features: Sequence[int | str]) -> tuple[int, ...]:
    """Column indices of the human rows from indices or names of :data:`HUMAN_FEATURES`."""
    out = []
    for f in features:
        if isinstance(f, str):
            if f not in HUMAN_FEATURES:
                raise ValueError(f"unknown human feature {f!r}; known: {HUMAN_FEATURES}")
            out.append(HUMAN_FEATURES.index(f))
        elif 0 <= int(f) < len(HUMAN_FEATURES):
            out.append(int(f))
        else:
            raise ValueError(f"human feature index {f} out of range 0..{len(HUMAN_FEATURES) - 1}")
    if len(set(out)) != len(out) or len(out) < 2:
        raise ValueError(f"features must be at least 2 distinct columns, got {tuple(features)}")
    return tuple(out)


def crowd_arrays(observation) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(humans (B, n, 7), mask (B, n), single)`` from one observation, a batch, or a list of observations."""
    if isinstance(observation, (list, tuple)):
        if not observation:
            raise ValueError("empty list of observations")
        observation = {k: np.stack([o[k] for o in observation]) for k in ("humans", "mask")}
    if not isinstance(observation, dict) or "humans" not in observation or "mask" not in observation:
        raise TypeError("expected a crowd observation dict with 'humans' and 'mask' (before any flattening)")
    humans = np.asarray(observation["humans"], dtype=np.float32)
    mask = np.asarray(observation["mask"], dtype=np.float32)
    single = humans.ndim == 2
    if single:
        humans, mask = humans[None], mask[None]
    if humans.ndim != 3 or humans.shape[2] != len(HUMAN_FEATURES) or mask.shape != humans.shape[:2]:
        raise ValueError(
            f"observation['humans'] must be (n, 7) or (B, n, 7) with a matching mask, got {humans.shape} and {mask.shape}"
        )
    return humans, mask, single


def dataset_states(data) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(humans, mask, groups)`` for fitting; ``groups`` holds each state's episode for Minari data (else None).

    Minari stores T + 1 observations per episode; all of them are states the robot saw, so all are kept.
    """
    if hasattr(data, "iterate_episodes"):
        humans, masks, groups = [], [], []
        for k, episode in enumerate(data.iterate_episodes()):
            obs = episode.observations
            if not isinstance(obs, dict) or "humans" not in obs:
                raise TypeError("the dataset's observations are not crowd observations (Dict with 'humans', 'mask')")
            humans.append(np.asarray(obs["humans"], dtype=np.float32))
            masks.append(np.asarray(obs["mask"], dtype=np.float32))
            groups.append(np.full(len(humans[-1]), k))
        if not humans:
            raise ValueError("the dataset has no episodes")
        return np.concatenate(humans), np.concatenate(masks), np.concatenate(groups)
    humans, mask, _ = crowd_arrays(data)
    return humans, mask, None
