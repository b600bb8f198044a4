"""Maximum-likelihood training of a graph flow: Adam over shuffled crowd batches with dequantisation noise,
gradient clipping and early stopping on the held-out loss (the best weights are kept)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import torch

from sb3_crowdswitch.flows.config import TrainingConfig
from sb3_crowdswitch.flows.data import dataset_states, finite_states, graph_nodes, node_features
from sb3_crowdswitch.flows.flow import GraphFlow

#: ``(x (B, n, d), valid (B, n)) -> scalar loss``
Loss = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def fit_states(
    data, groups: np.ndarray | None, features: str, sensing_radius: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, int]:
    """The crowd states of ``data`` a flow is fitted on: those with at least one finite node.

    :param data: a Minari dataset, stacked observations or a list of observations.
    :param groups: (B,) episode of each state, or None (Minari data carries its own).
    :param features: the node feature map.
    :param sensing_radius: nodes are pedestrians within this distance of the robot (None: all).
    :return: ``(humans, mask, features, nodes, groups, skipped)`` of the kept states, and how many were not.
    :raises ValueError: fewer than 2 states kept, or ``groups`` of another length.
    """
    humans, mask, found = dataset_states(data)
    if groups is not None:
        groups = np.asarray(groups).reshape(-1)
        if len(groups) != len(humans):
            raise ValueError(f"groups has {len(groups)} entries for {len(humans)} states")
    else:
        groups = found
    valid = graph_nodes(humans, mask, sensing_radius)
    feats = node_features(humans, features)
    finite = finite_states(feats, valid)
    keep = valid.any(axis=1) & finite
    if keep.sum() < 2:
        where = "" if sensing_radius is None else f" within {sensing_radius} m of the robot"
        raise ValueError(f"need at least 2 finite crowd states with pedestrians{where} to fit the flow")
    groups = groups[keep] if groups is not None else None
    return humans[keep], mask[keep], feats[keep], valid[keep], groups, int((~keep).sum())


def standardisation(rows: np.ndarray, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """float32 mean and spread of the (M, d) feature ``rows`` of the training pedestrians.

    :raises ValueError: a feature is constant (the flow cannot fit a density on it).
    """
    std = rows.std(axis=0)
    constant = [names[k] for k in np.flatnonzero(std < 1e-6)]
    if constant:
        raise ValueError(f"feature(s) {constant} are constant in the training data: the flow cannot fit them")
    return rows.mean(axis=0).astype(np.float32), std.astype(np.float32)


def train_flow(
    flow: GraphFlow,
    loss_fn: Loss,
    train: tuple[torch.Tensor, torch.Tensor],
    held_out: tuple[torch.Tensor, torch.Tensor],
    config: TrainingConfig,
    progress_bar: bool = False,
) -> tuple[int, float]:
    """Fit ``flow`` in place; deterministic for a given ``config.seed`` and thread count.

    :param flow: the flow whose parameters ``loss_fn`` depends on.
    :param loss_fn: the loss of a batch (per-node negative log-likelihood).
    :param train: standardised (B, n, d) features and (B, n) validity of the training crowds.
    :param held_out: the same of the held-out crowds (may be empty: then the training loss is monitored).
    :param config: optimiser, batch, noise and stopping options.
    :param progress_bar: a tqdm bar over epochs with the training and held-out losses.
    :return: ``(epochs run, best monitored loss)``; the flow holds the best weights, in eval mode.
    """
    x_tr, v_tr = train
    x_val, v_val = held_out
    generator = torch.Generator().manual_seed(config.seed)
    # foreach: the same per-element arithmetic as the for-loop Adam torch picks on CPU (its foreach ops run
    # the same kernels tensor by tensor), in a few calls instead of about ten per parameter tensor. The
    # fused Adam would be faster still but computes differently and would move every fitted weight.
    optimizer = torch.optim.Adam(
        flow.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay, foreach=True
    )
    best, best_state, stale = math.inf, copy.deepcopy(flow.state_dict()), 0
    bar = None
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.max_epochs, desc="flow epochs", leave=False)
    has_val = len(x_val) > 0
    epochs = 0
    for _ in range(config.max_epochs):
        epochs += 1
        flow.train()
        order = torch.randperm(len(x_tr), generator=generator)
        losses = []
        for start in range(0, len(order), config.batch_size):
            idx = order[start : start + config.batch_size]
            xb = x_tr[idx]
            if config.noise_std > 0:
                xb = xb + config.noise_std * torch.randn(xb.shape, generator=generator).to(xb.device)
            loss = loss_fn(xb, v_tr[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(flow.parameters(), config.max_grad_norm)
            optimizer.step()
            losses.append(loss.item())
        flow.eval()
        with torch.inference_mode():
            monitored = loss_fn(x_val, v_val).item() if has_val else float(np.mean(losses))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{np.mean(losses):.3f}", val=f"{monitored:.3f}")
        if monitored < best - 1e-4:
            best, best_state, stale = monitored, copy.deepcopy(flow.state_dict()), 0
        else:
            stale += 1
            if stale >= config.patience:
                break
    if bar is not None:
        bar.close()
    flow.load_state_dict(best_state)
    flow.eval()
    return epochs, best
