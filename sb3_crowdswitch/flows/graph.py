"""Pedestrian graphs: padded crowd rows -> PyG-style node tensor, fully connected ``edge_index`` and ``batch``.

Each crowd state is one graph whose nodes are its valid pedestrian rows (mask 1), connected to every other
node of the same graph and to itself.  The self-loops are put into ``edge_index`` here (and GATv2's own
``add_self_loops`` is off) so a one-pedestrian graph works and no loop is added twice.  Edge indices only
depend on the crowd sizes, so those of a uniform batch are cached per (graphs, nodes per graph).
"""

from __future__ import annotations

from functools import lru_cache

import torch


@lru_cache(maxsize=64)
def _uniform_edges(num_graphs: int, num_nodes: int) -> torch.Tensor:
    """Complete digraphs with self-loops for ``num_graphs`` graphs of ``num_nodes`` nodes each: (2, B*n*n)."""
    local = torch.arange(num_nodes)
    src = local.repeat(num_nodes)  # j
    dst = local.repeat_interleave(num_nodes)  # i, so messages flow j -> i
    offsets = (torch.arange(num_graphs) * num_nodes)[:, None]
    return torch.stack([(src + offsets).reshape(-1), (dst + offsets).reshape(-1)])


def crowd_graph(
    features: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flatten padded crowd rows into one batched graph.

    :param features: (B, n, d) node features; rows where ``valid`` is False are ignored whatever they hold.
    :param valid: (B, n) bool, the real pedestrians.
    :return: ``x`` (M, d) valid rows in row-major order, ``edge_index`` (2, E) fully connected within each
        graph (self-loops included), ``batch`` (M,) graph index of each node.
    """
    num_graphs, width = valid.shape
    counts = valid.sum(dim=1)
    if num_graphs and bool((counts == width).all()):
        # every row valid (the common case: fixed crowd size): no gather, cached edges
        x = features.reshape(num_graphs * width, -1)
        batch = torch.arange(num_graphs, device=valid.device).repeat_interleave(width)
        return x, _uniform_edges(num_graphs, width).to(valid.device), batch
    flat_valid = valid.reshape(-1)
    x = features.reshape(num_graphs * width, -1)[flat_valid]
    batch = torch.arange(num_graphs, device=valid.device).repeat_interleave(counts)
    node_id = torch.cumsum(flat_valid.long(), 0).reshape(num_graphs, width) - 1
    pairs = valid[:, :, None] & valid[:, None, :]  # (B, i, j), self-pairs included
    b, i, j = pairs.nonzero(as_tuple=True)
    edge_index = torch.stack([node_id[b, j], node_id[b, i]])
    return x, edge_index, batch
