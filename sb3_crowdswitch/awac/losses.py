"""AWAC's loss pieces: the critic target, the advantage weights and the weighted actor loss.

Every per-sample tensor is ``(B, 1)``: SB3's replay samples give rewards/dones as ``(B, 1)``, critics return
``(B, 1)``, and the actor's log-prob is ``(B,)`` -- mixing ``(B,)`` with ``(B, 1)`` silently broadcasts to
``(B, B)``, so the functions check shapes and raise instead.
"""

from __future__ import annotations

import math

import torch as th

ADVANTAGE_MODES = ("clipped", "unclipped")
WEIGHTING_MODES = ("exp", "softmax")
#: per-sample statistics of a gradient step that AWAC logs as batch means (``train/<name>``)
LOGGED_STATS = ("actor_loss", "critic_loss", "q_values", "q_pi", "advantage", "log_prob", "std")


def check_hyperparameters(
    awac_lambda: float, advantage: str, weighting: str, max_weight: float | None
) -> None:
    """Raise a ValueError naming the first of AWAC's weighting hyperparameters that is out of range."""
    if not awac_lambda > 0:
        raise ValueError(f"awac_lambda must be > 0, got {awac_lambda}")
    if advantage not in ADVANTAGE_MODES:
        raise ValueError(f"advantage must be one of {ADVANTAGE_MODES}, got {advantage!r}")
    if weighting not in WEIGHTING_MODES:
        raise ValueError(f"weighting must be one of {WEIGHTING_MODES}, got {weighting!r}")
    if max_weight is not None and not max_weight > 0:
        raise ValueError(f"max_weight must be > 0 or None, got {max_weight}")


def _check_column(name: str, tensor: th.Tensor, batch_size: int | None = None) -> None:
    if (
        tensor.dim() != 2
        or tensor.shape[1] != 1
        or (batch_size is not None and tensor.shape[0] != batch_size)
    ):
        expected = f"({batch_size}, 1)" if batch_size is not None else "(B, 1)"
        raise ValueError(f"{name} must have shape {expected}, got {tuple(tensor.shape)}")


def td_target(rewards: th.Tensor, dones: th.Tensor, next_q: th.Tensor, gamma: float | th.Tensor) -> th.Tensor:
    """Critic target ``y = r + gamma (1 - done) min_i Q'_i(s', a')`` (Algorithm 1 l.6 plus the done mask)."""
    batch = rewards.shape[0]
    for name, tensor in (("rewards", rewards), ("dones", dones), ("next_q", next_q)):
        _check_column(name, tensor, batch)
    return rewards + gamma * (1.0 - dones) * next_q


def awac_weights(
    advantages: th.Tensor,
    awac_lambda: float,
    advantage: str = "clipped",
    weighting: str = "exp",
    max_weight: float | None = 100.0,
) -> th.Tensor:
    """
    Regression weights from advantages ``Q(s, a) - Q(s, a_hat)`` of shape ``(B, 1)``.

    ``advantage="clipped"``: ``W = max(0, A)`` (the paper's Algorithm 1 l.9); ``"unclipped"``: ``W = A``.
    ``weighting="exp"``: ``min(exp(W / lambda), max_weight)``; ``"softmax"``: ``B * softmax_batch(W / lambda)``
    (mean weight 1, as Nair et al.'s rlkit and d3rlpy; ``max_weight`` does not apply).
    """
    _check_column("advantages", advantages)
    if advantage == "clipped":
        advantages = advantages.clamp(min=0.0)
    scores = advantages / awac_lambda
    if weighting == "softmax":
        return th.softmax(scores, dim=0) * scores.shape[0]
    if max_weight is not None:
        # clamp before exp: the same result as clamping exp(.), without overflowing to inf first
        scores = scores.clamp(max=math.log(max_weight))
    return th.exp(scores)


def awac_actor_loss(log_prob: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """``-mean_B[log pi(a|s) * weight]`` (Algorithm 1 l.10) with ``log_prob`` ``(B,)`` or ``(B, 1)``."""
    _check_column("weights", weights)
    log_prob = log_prob.reshape(-1, 1)
    if log_prob.shape != weights.shape:
        raise ValueError(f"log_prob {tuple(log_prob.shape)} and weights {tuple(weights.shape)} differ")
    return -(log_prob * weights.detach()).mean()


def batch_statistics(stats: dict[str, th.Tensor], max_weight: float | None) -> dict[str, th.Tensor]:
    """
    What AWAC logs of a gradient step: the batch means of :data:`LOGGED_STATS`, the mean and largest weight
    and, with ``max_weight``, the fraction of weights at that clamp (all 0-d tensors, so one host copy serves).
    """
    weights = stats["weights"]
    logged = {key: stats[key].mean() for key in LOGGED_STATS}
    logged["mean_weight"] = weights.mean()
    logged["weight_max"] = weights.max()
    if max_weight is not None:
        logged["weight_clipped_fraction"] = (weights >= max_weight * (1 - 1e-6)).float().mean()
    return logged
