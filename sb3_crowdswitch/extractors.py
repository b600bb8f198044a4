"""Features extractors for the crowd observation space.

The crowd observation (CrowdNav's rotated joint state, padded to a fixed number of humans) is

``gymnasium.spaces.Dict(robot=Box(6), humans=Box(max_humans, 7), mask=Box(0, 1, (max_humans,)))``

- ``robot``: ``[dg, v_pref, theta, r, vx, vy]`` (distance to goal, preferred speed, heading (0 for a holonomic
  robot), radius, velocity in the goal-aligned frame);
- ``humans``: per human ``[px, py, vx, vy, r_h, dist, r + r_h]`` in the goal-aligned robot frame;
- ``mask``: 1 for a real human, 0 for a padded row.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from crowdsim.observation import HUMAN_DIM, ROBOT_DIM

CROWD_KEYS = ("robot", "humans", "mask")


def _crowd_space_problem(
    space: spaces.Space, robot_dim: int | None = ROBOT_DIM, human_dim: int | None = HUMAN_DIM
) -> str | None:
    """Return why ``space`` is not a crowd observation space, or ``None`` if it is one."""
    if not isinstance(space, spaces.Dict):
        return f"expected a gymnasium.spaces.Dict, got {type(space).__name__}"
    keys = set(space.spaces)
    if keys != set(CROWD_KEYS):
        missing, extra = sorted(set(CROWD_KEYS) - keys), sorted(keys - set(CROWD_KEYS))
        return f"expected exactly the keys {list(CROWD_KEYS)} (missing {missing}, unexpected {extra})"
    for key in CROWD_KEYS:
        sub = space.spaces[key]
        if not isinstance(sub, spaces.Box):
            return f"space[{key!r}] must be a Box, got {type(sub).__name__}"
        if not np.issubdtype(sub.dtype, np.floating):
            return f"space[{key!r}] must have a floating dtype, got {sub.dtype}"
    robot, humans, mask = (space.spaces[k].shape for k in CROWD_KEYS)
    if len(robot) != 1:
        return f"space['robot'] must be 1-D, got shape {robot}"
    if len(humans) != 2:
        return f"space['humans'] must be 2-D (max_humans, features), got shape {humans}"
    if mask != (humans[0],):
        return f"space['mask'] must have shape ({humans[0]},) to match space['humans'] {humans}, got {mask}"
    if robot_dim is not None and robot[0] != robot_dim:
        return f"space['robot'] must have {robot_dim} features, got {robot[0]}"
    if human_dim is not None and humans[1] != human_dim:
        return f"space['humans'] must have {human_dim} features per human, got {humans[1]}"
    return None


def is_crowd_observation_space(space: spaces.Space) -> bool:
    """Whether ``space`` is the crowd observation space (robot 6, humans (N, 7), mask (N,), float Boxes)."""
    return _crowd_space_problem(space) is None


def _mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    # RGL's w_r / w_h: ReLU after every layer, the last one included (graph_model.py, mlp(..., last_relu=True)).
    layers: list[nn.Module] = []
    for dim in [*hidden, out_dim]:
        layers += [nn.Linear(in_dim, dim), nn.ReLU()]
        in_dim = dim
    return nn.Sequential(*layers)


class RelationalGraphExtractor(BaseFeaturesExtractor):
    """
    Embedded Gaussian relational graph of RGL (Chen et al., "Relational Graph Learning for Crowd Navigation",
    IROS 2020; ChanganVR/RelationalGraphLearning ``crowd_nav/policy/graph_model.py``) as an SB3 features extractor.

    The robot and every human are embedded by two MLPs (ReLU after the last layer too), stacked into the node
    matrix ``X = [robot; humans]`` of shape ``(B, 1 + N, x_dim)``. The similarity is
    ``A = softmax_j(X W_a X^T)`` where the softmax runs over *valid* nodes only (the robot and the humans with
    ``mask > 0.5``). ``num_layers`` graph convolutions ``H <- ReLU(A H W_l) (+ H)`` follow, with the skip
    connection of RGL's configuration (``layerwise_graph=False``: A is computed once from X). The output is the
    robot node's final feature.

    Padded humans have exactly no influence: their inputs are replaced by zeros before the embedding and their
    columns of A are exactly 0, so the output does not depend on what the padded rows contain. The output is
    invariant to the order of the humans, and with no valid human the robot attends only to itself.

    Deviation from RGL: ``W_a`` and ``W_l`` are Xavier-initialised instead of ``torch.randn``, which saturates the
    softmax at initialisation for ``x_dim = 32``.

    :param observation_space: the crowd observation space, ``Dict(robot=Box(d_r), humans=Box(N, d_h),
        mask=Box(N))`` (CrowdNav: ``d_r = 6``, ``d_h = 7``); other feature sizes are accepted.
    :param features_dim: size of the output (the robot node's final feature); RGL's ``final_state_dim`` 32.
    :param x_dim: node embedding size; RGL's ``X_dim`` 32.
    :param robot_hidden: hidden sizes of the robot embedding MLP; RGL's ``wr_dims`` [64] (then ``x_dim``).
    :param human_hidden: hidden sizes of the human embedding MLP; RGL's ``wh_dims`` [64] (then ``x_dim``).
    :param num_layers: number of graph-convolution layers; RGL's ``num_layer`` 2.
    :param skip_connection: add ``H`` to each layer's output where the sizes match (RGL's ``skip_connection``);
        the last layer has no skip when ``features_dim != x_dim``.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        features_dim: int = 32,
        x_dim: int = 32,
        robot_hidden: Sequence[int] = (64,),
        human_hidden: Sequence[int] = (64,),
        num_layers: int = 2,
        skip_connection: bool = True,
    ) -> None:
        problem = _crowd_space_problem(observation_space, robot_dim=None, human_dim=None)
        if problem is not None:
            raise ValueError(f"RelationalGraphExtractor needs the crowd observation space: {problem}")
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        super().__init__(observation_space, features_dim)
        self.robot_dim = observation_space["robot"].shape[0]
        self.max_humans, self.human_dim = observation_space["humans"].shape
        self.skip_connection = skip_connection

        self.robot_mlp = _mlp(self.robot_dim, robot_hidden, x_dim)
        self.human_mlp = _mlp(self.human_dim, human_hidden, x_dim)
        self.w_a = nn.Parameter(th.empty(x_dim, x_dim))
        dims = [x_dim] * num_layers + [features_dim]
        self.gcn = nn.ModuleList(nn.Linear(dims[i], dims[i + 1], bias=False) for i in range(num_layers))
        nn.init.xavier_uniform_(self.w_a)
        for layer in self.gcn:
            nn.init.xavier_uniform_(layer.weight)

    def _check_shapes(self, robot: th.Tensor, humans: th.Tensor, mask: th.Tensor) -> None:
        # SB3's predict() checks shapes already; this catches direct calls with the wrong layout.
        n, d = self.max_humans, self.human_dim
        if robot.shape[1:] != (self.robot_dim,) or humans.shape[1:] != (n, d) or mask.shape[1:] != (n,):
            raise ValueError(
                f"RelationalGraphExtractor expects robot (B, {self.robot_dim}), humans (B, {n}, {d}), "
                f"mask (B, {n}); got {tuple(robot.shape)}, {tuple(humans.shape)}, {tuple(mask.shape)}"
            )

    def node_mask(self, mask: th.Tensor) -> th.Tensor:
        """``(B, 1 + N)`` boolean mask of the valid nodes; the robot node (index 0) is always valid."""
        robot_valid = th.ones_like(mask[:, :1], dtype=th.bool)
        return th.cat([robot_valid, mask > 0.5], dim=1)

    def similarity(self, x: th.Tensor, valid: th.Tensor) -> th.Tensor:
        """Embedded Gaussian similarity ``softmax_j(x W_a x^T)`` over valid columns ``j``: ``(B, 1+N, 1+N)``."""
        logits = th.matmul(th.matmul(x, self.w_a), x.transpose(1, 2))
        # -inf gives exactly 0 after softmax; every row keeps the robot column, so no row is all -inf.
        logits = logits.masked_fill(~valid.unsqueeze(1), float("-inf"))
        return th.softmax(logits, dim=-1)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        robot, humans, mask = (observations[k] for k in CROWD_KEYS)
        self._check_shapes(robot, humans, mask)
        valid = self.node_mask(mask)
        # where() (not a product) so that NaN/inf in padded rows cannot leak through 0 * NaN.
        humans = th.where(valid[:, 1:, None], humans, th.zeros_like(humans))
        x_humans = self.human_mlp(humans) * valid[:, 1:, None]
        x = th.cat([self.robot_mlp(robot).unsqueeze(1), x_humans], dim=1)
        adjacency = self.similarity(x, valid)
        h = x
        for layer in self.gcn:
            out = th.relu(layer(th.matmul(adjacency, h)))
            # out-of-place add: RGL's in-place `next_H += H` breaks autograd (RGL issue #23)
            h = out + h if self.skip_connection and out.shape == h.shape else out
        return h[:, 0]
