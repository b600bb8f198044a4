"""Graph normalizing flow: blocks of two GATv2 affine couplings (mask b, then its complement), N(0, I) prior."""

from __future__ import annotations

import itertools
import math
from typing import Any

import torch
from torch import nn

from sb3_crowdswitch.flows.coupling import GATv2AffineCoupling, attention_block, is_dense

LOG_2PI = math.log(2.0 * math.pi)


def block_masks(dim: int, depth: int) -> list[torch.Tensor]:
    """One balanced feature mask per block: first half, then even/odd, then the other splits in turn.

    Different splits across blocks let every feature condition every other one (for d = 4, px/py vs vx/vy,
    then px/vx vs py/vy, then px/vy vs py/vx); the complement b-bar is applied inside each block.
    """
    if dim < 2:
        raise ValueError(f"a coupling flow needs at least 2 features, got {dim}")
    half = dim // 2
    # every split containing feature 0 once (a split and its complement make the same block)
    splits = [tuple(range(half)), tuple(range(0, dim, 2)), *itertools.combinations(range(dim), half)]
    unique: list[tuple[int, ...]] = []
    for split in splits:
        if 0 in split and split not in unique:
            unique.append(split)
    masks = []
    for k in range(depth):
        mask = torch.zeros(dim, dtype=torch.bool)
        mask[list(unique[k % len(unique)])] = True
        masks.append(mask)
    return masks


class GraphFlow(nn.Module):
    """A RealNVP-style flow over node features of batched pedestrian graphs.

    Block ``k`` applies eq. 7 with mask ``b_k`` and then eq. 8 with ``1 - b_k``.

    :param dim: features per node.
    :param depth: number of blocks (2 couplings each).
    :param coupling: every coupling's settings, by keyword: those of :class:`GATv2AffineCoupling` after its
        mask (``hidden``, ``heads``, ``conv_layers``, ``scale_clamp``, ``share_conditioner``).
    """

    def __init__(self, dim: int, depth: int = 2, **coupling: Any) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.dim = dim
        couplings = []
        for mask in block_masks(dim, depth):
            for b in (mask, ~mask):
                couplings.append(GATv2AffineCoupling(b, **coupling))
        self.couplings = nn.ModuleList(couplings)

    def forward(self, x: torch.Tensor, graph: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Data -> latent: ``(z, log_det)`` with the log-determinant per node.

        Two equivalent layouts: PyG's, ``x`` (M, d) nodes with ``graph`` = ``edge_index`` (2, E) from
        :func:`~sb3_crowdswitch.flows.graph.crowd_graph`; or dense, ``x`` (B, n, d) padded crowds with ``graph``
        = (B, n) bool validity (fully connected; padded rows are carried along but influence nothing and get
        ``log_det`` 0), or None for dense crowds without padding.
        """
        dense = is_dense(graph)
        links = attention_block(graph) if dense else graph  # the dense attention mask, once for all couplings
        log_det = x.new_zeros(x.shape[:-1])
        for coupling in self.couplings:
            x, ld = coupling(x, links)
            log_det = log_det + ld
        if dense and graph is not None:
            log_det = log_det * graph
        return x, log_det

    def inverse(self, z: torch.Tensor, graph: torch.Tensor | None) -> torch.Tensor:
        """Latent -> data (same layouts as :meth:`forward`)."""
        links = attention_block(graph) if is_dense(graph) else graph
        for coupling in reversed(self.couplings):
            z, _ = coupling.inverse(z, links)
        return z

    @staticmethod
    def prior_nll(z: torch.Tensor) -> torch.Tensor:
        """``-log N(z; 0, I)`` per node, (M,) -- the per-node term of eq. 10."""
        return 0.5 * (z.pow(2).sum(dim=-1) + z.shape[-1] * LOG_2PI)

    def latent_terms(self, x: torch.Tensor, graph: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-node ``-log p_Z(f(x))`` and the flow's log-determinant; padded nodes of the dense layout get 0
        for both."""
        z, log_det = self(x, graph)
        latent = self.prior_nll(z)
        if graph is not None and graph.dtype == torch.bool:
            latent = latent * graph
        return latent, log_det

    def node_terms(self, x: torch.Tensor, graph: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-node ``-log p_Z(f(x))`` and ``-log p_X(x)`` (the latter sums to the graph's exact NLL);
        padded nodes of the dense layout get 0 for both."""
        latent, log_det = self.latent_terms(x, graph)
        return latent, latent - log_det
