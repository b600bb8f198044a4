"""Fitting a crowd observation to the observation space a model was trained on.

A model trained in the paper's setting has 5 pedestrian slots and no obstacle keys; the unseen scenarios
add obstacle edges and the dense crowd has 10 pedestrians.  Like a robot whose perception keeps a fixed
number of tracks, the model then sees the nearest pedestrians that fit its slots (the fallback and the
administrator still see everyone).  A crowd with fewer pedestrian rows than slots (a 3-human env, an empty
crowd) is padded with zero rows of mask 0, exactly as the env pads its own observation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from crowdsim.observation import HumanColumn


def fit_to_space(observation: Any, space: spaces.Space | None) -> Any:
    """Drop keys ``space`` lacks, keep the nearest pedestrians when there are more rows than slots and pad
    with empty rows (mask 0) when there are fewer; an observation that already fits passes through unchanged.

    Works on one observation or a batch (leading axis), an empty batch included.
    """
    if not (isinstance(observation, dict) and isinstance(space, spaces.Dict)):
        return observation
    view = {key: observation[key] for key in space.spaces if key in observation}
    humans_space = space.spaces.get("humans")
    if humans_space is None or "humans" not in view or "mask" not in view:
        return view
    humans, mask = np.asarray(view["humans"]), np.asarray(view["mask"])
    slots, rows = humans_space.shape[0], humans.shape[-2] if humans.ndim >= 2 else None
    if rows is None or rows == slots:
        return view
    batched = humans.ndim == 3
    humans, mask = (humans, mask) if batched else (humans[None], mask[None])
    if rows < slots:
        padded_humans = np.zeros((len(humans), slots, humans.shape[2]), dtype=humans.dtype)
        padded_mask = np.zeros((len(mask), slots), dtype=mask.dtype)
        padded_humans[:, :rows], padded_mask[:, :rows] = humans, mask
        humans, mask = padded_humans, padded_mask
    else:
        # padded rows sort last; among real ones the nearest come first
        distance = np.where(mask > 0.5, humans[..., HumanColumn.DISTANCE], np.inf)
        keep = np.argsort(distance, axis=1, kind="stable")[:, :slots]
        index = np.arange(len(humans))[:, None]
        humans, mask = humans[index, keep], mask[index, keep]
    view["humans"], view["mask"] = (humans, mask) if batched else (humans[0], mask[0])
    return view


class SpaceFitted:
    """A model whose ``predict`` first fits the observation to its space (see :func:`fit_to_space`).

    :param model: anything with SB3's ``predict`` and an ``observation_space``.
    """

    def __init__(self, model: Any) -> None:
        self.model = model
        self.observation_space = getattr(model, "observation_space", None)
        self.action_space = getattr(model, "action_space", None)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        view = fit_to_space(observation, self.observation_space)
        return self.model.predict(view, state=state, episode_start=episode_start, deterministic=deterministic)
