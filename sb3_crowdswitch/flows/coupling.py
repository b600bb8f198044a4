"""RealNVP affine coupling whose scale and shift come from GATv2 over the pedestrian graph (eqs. 7-8).

The binary mask ``b`` is over the *feature* dimension, the same for every node: the masked features of all
nodes condition, through attention, the affine map of the other features.  The Jacobian is therefore block
triangular and its log-determinant is the sum of the log-scales, and a node permutation permutes the output
(the flow is permutation equivariant, the density invariant).  A node-wise mask would break both.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torch_geometric.nn import GATv2Conv


def is_dense(graph: torch.Tensor | None) -> bool:
    """Whether ``graph`` is a dense crowd's validity: a (B, n) bool mask, or None for crowds without padding
    (every node valid: nothing to mask, which spares a shield's step the masking ops); else an ``edge_index``."""
    return graph is None or graph.dtype == torch.bool


def attention_block(valid: torch.Tensor | None) -> torch.Tensor | None:
    """(B, 1, n, 1) bool: True where node j of a dense crowd sends no messages (a padded row); None without
    padding (``valid`` None).

    An empty crowd lets its padding send, so every softmax stays finite (its outputs are unused). Idempotent:
    an already prepared mask passes through, so a flow computes it once for all its couplings.
    """
    if valid is None or valid.ndim == 4:
        return valid
    senders = valid | ~valid.any(dim=1, keepdim=True)
    return ~senders[:, None, :, None]


class _PairLogits(torch.autograd.Function):
    """GATv2's attention logits ``a_h . LeakyReLU(x_r[i] + x_l[j])`` of every pair, (B, i, j, H), computed with
    the kernels autograd would run for ``einsum("bijhc,hc->bijh", leaky_relu(x_r_i + x_l_j), att)`` and giving
    the same bits forward and backward, in fewer and cheaper passes over the (B, n, n, H, C) pair tensor: the
    activation runs in place, and the backward forms the pair gradient in the pair's own layout instead of
    einsum's head-major one, so the activation's backward reads both contiguously (that pass is about three
    times as fast) and overwrites it in place.
    """

    @staticmethod
    def forward(ctx, x_r: torch.Tensor, x_l: torch.Tensor, att: torch.Tensor, slope: float) -> torch.Tensor:
        batch, nodes, heads, channels = x_l.shape
        pair = torch.nn.functional.leaky_relu_(x_r.unsqueeze(2) + x_l.unsqueeze(1), slope)
        # einsum's own reduction: a batched product over the heads, the pair viewed head-major
        by_head = pair.permute(3, 0, 1, 2, 4).view(heads, -1, channels)
        logits = torch.bmm(by_head, att.reshape(heads, channels, 1))
        ctx.save_for_backward(pair, att)
        ctx.slope = slope
        return logits.view(heads, batch, nodes, nodes).permute(1, 2, 3, 0)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        pair, att = ctx.saved_tensors
        heads, channels = att.shape[-2:]
        by_head = pair.permute(3, 0, 1, 2, 4).view(heads, -1, channels)
        grad_by_head = grad.unsqueeze(-1).permute(3, 0, 1, 2, 4).reshape(heads, -1, 1)
        grad_att = torch.bmm(by_head.transpose(1, 2), grad_by_head).view(att.shape)
        # einsum's pair gradient is a product of one-column matrices, one rounding of g * a per entry: the same
        # products, formed in the pair's layout (g spread over the channels first: a broadcast product with a
        # stride-0 inner axis is 2x slower) and then masked by the activation's slope in place
        grad_pre = grad.unsqueeze(-1).expand(pair.shape).contiguous().mul_(att.reshape(heads, channels))
        torch.ops.aten.leaky_relu_backward.grad_input(grad_pre, pair, ctx.slope, True, grad_input=grad_pre)
        return grad_pre.sum(2), grad_pre.sum(1), grad_att, None


def _linear(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    # F.linear on the layer's own parameters skips nn.Module's call overhead (it dominates for one crowd)
    return F.linear(x, layer.weight, layer.bias)


def dense_gatv2(conv: GATv2Conv, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``conv`` on fully connected graphs (self-loops included) held densely: the same function as
    ``conv(x[valid], edge_index)`` on :func:`~sb3_crowdswitch.flows.graph.crowd_graph`'s edges, computed from
    the conv's own parameters.

    PyG's message passing costs a fixed Python overhead per call that dominates for small crowds; with at
    most a few dozen pedestrians the dense (B, n, n) attention is cheaper both for one state and for a batch.

    :param x: (B, n, F) node features (padded rows may hold anything finite).
    :param valid: (B, n) bool validity, or :func:`attention_block` of it; padded nodes send no messages
        (their own outputs are meaningless); None when every node is valid.
    :return: (B, n, heads * out_channels).
    """
    batch, nodes, _ = x.shape
    heads, channels = conv.heads, conv.out_channels
    small = batch * nodes * nodes * heads * channels < 65536
    residual = None
    if small and not torch.is_grad_enabled() and _mergeable(conv):
        x_l, x_r, residual = _merged_maps(conv, x)
    else:
        x_l = _linear(conv.lin_l, x).view(batch, nodes, heads, channels)  # sources j
        x_r = (
            x_l if conv.share_weights else _linear(conv.lin_r, x).view(batch, nodes, heads, channels)
        )  # targets i
    sources = x_l.unsqueeze(1)  # (B, 1, j, H, C)
    # logits a^T LeakyReLU(W_r x_i + W_l x_j), then sum_j alpha_ij W_l x_j per head; each computed two
    # equivalent ways: broadcasting is fastest for a few crowds (einsum / matmul setup dominates), not for many
    if small:
        pair = F.leaky_relu(x_r.unsqueeze(2) + sources, conv.negative_slope)  # (B, i, j, H, C)
        logits = (pair * conv.att).sum(dim=-1)
    else:
        logits = _PairLogits.apply(x_r, x_l, conv.att, conv.negative_slope)
    blocked = attention_block(valid)
    if blocked is not None:
        logits = logits.masked_fill(blocked, float("-inf"))
    alpha = torch.softmax(logits, dim=2)  # (B, i, j, H)
    if small:
        out = (alpha.unsqueeze(-1) * sources).sum(dim=2)
    else:
        out = torch.matmul(alpha.permute(0, 3, 1, 2), x_l.transpose(1, 2)).transpose(1, 2)
    out = out.reshape(batch, nodes, heads * channels)
    if residual is not None:
        return out + residual
    if (
        conv.res is not None
    ):  # GATv2Conv's residual has no bias of its own: add the conv's bias in the same op
        return out + F.linear(x, conv.res.weight, conv.bias)
    return out if conv.bias is None else out + conv.bias


def _mergeable(conv: GATv2Conv) -> bool:
    """Whether :func:`_merged_maps` applies: separate source and target maps and a residual, all with biases."""
    return (
        not conv.share_weights
        and conv.res is not None
        and conv.bias is not None
        and conv.lin_l.bias is not None
        and conv.lin_r.bias is not None
    )


def _merged_maps(conv: GATv2Conv, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``W_l x``, ``W_r x`` (B, n, H, C) and the residual with the conv's bias (B, n, H * C) in one matrix
    product against the three maps' stacked weights: each output column is the same dot product as in its own
    product, so the values are the same bits (tested), at a third of the calls -- which decide the cost for a
    few crowds. Used without autograd only: training keeps the three products, and their gradients' bits."""
    width = conv.heads * conv.out_channels
    weight = torch.cat([conv.lin_l.weight, conv.lin_r.weight, conv.res.weight])
    bias = torch.cat([conv.lin_l.bias, conv.lin_r.bias, conv.bias])
    maps = F.linear(x, weight, bias)
    split = (conv.heads, conv.out_channels)
    return (
        maps.narrow(-1, 0, width).unflatten(-1, split),
        maps.narrow(-1, width, width).unflatten(-1, split),
        maps.narrow(-1, 2 * width, width),
    )


class GATv2Conditioner(nn.Module):
    """Per-node outputs from GATv2 message passing followed by a small node-wise MLP.

    The last layer starts at zero, so an untrained coupling is the identity (a stable start for the flow).

    :param in_dim: input features per node.
    :param out_dim: outputs per node.
    :param hidden: width of the GATv2 layers (split over the heads) and of the MLP.
    :param heads: attention heads per GATv2 layer (must divide ``hidden``).
    :param conv_layers: number of GATv2 layers.
    """

    def __init__(
        self, in_dim: int, out_dim: int, hidden: int = 64, heads: int = 4, conv_layers: int = 1
    ) -> None:
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden ({hidden}) must be a multiple of heads ({heads})")
        if conv_layers < 1:
            raise ValueError(f"conv_layers must be >= 1, got {conv_layers}")
        dims = [in_dim] + [hidden] * conv_layers
        # residual=True gives each node a direct path to its own features; without it a node's own value
        # reaches s and t only through its attention-weighted self-loop
        self.convs = nn.ModuleList(
            GATv2Conv(d, hidden // heads, heads=heads, add_self_loops=False, residual=True) for d in dims[:-1]
        )
        self.mlp = nn.Sequential(nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, out_dim))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        """PyG path: ``x`` (M, in_dim) nodes of a batched graph with ``edge_index``."""
        h = x
        for k, conv in enumerate(self.convs):
            h = conv(h if k == 0 else F.elu(h), edge_index)
        return self.mlp(h)

    def forward_dense(self, x: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """Dense path: ``x`` (B, n, in_dim) padded crowds, ``valid`` (B, n) (None: no padding); same function
        as :meth:`forward`."""
        h = x
        for k, conv in enumerate(self.convs):
            h = dense_gatv2(conv, h if k == 0 else F.elu(h), valid)
        h = F.elu(_linear(self.mlp[1], F.elu(h)))  # self.mlp, unrolled (same function, less overhead)
        return _linear(self.mlp[3], h)


class GATv2AffineCoupling(nn.Module):
    """One affine coupling ``y = b*x + (1-b)*(x*exp(s(b*x)) + t(b*x))`` with GATv2 scale/shift nets.

    :param mask: (d,) bool, True for the features that pass through unchanged and condition the others.
    :param hidden: conditioner width.
    :param heads: conditioner attention heads.
    :param conv_layers: GATv2 layers per conditioner.
    :param scale_clamp: log-scales are bounded to ``(-scale_clamp, scale_clamp)`` by ``c * tanh(s / c)``.
    :param share_conditioner: one GATv2 net outputs both s and t (cheaper); False gives the paper's separate
        ``f_g^s`` and ``f_g^t``.
    """

    def __init__(
        self,
        mask: torch.Tensor,
        hidden: int = 64,
        heads: int = 4,
        conv_layers: int = 1,
        scale_clamp: float = 2.0,
        share_conditioner: bool = True,
    ) -> None:
        super().__init__()
        mask = torch.as_tensor(mask, dtype=torch.bool)
        if mask.ndim != 1 or mask.all() or not mask.any():
            raise ValueError("mask must be a 1-d bool vector with both True and False entries")
        if scale_clamp <= 0:
            raise ValueError(f"scale_clamp must be > 0, got {scale_clamp}")
        self.register_buffer("cond_idx", mask.nonzero().flatten())
        self.register_buffer("trans_idx", (~mask).nonzero().flatten())
        self.scale_clamp = float(scale_clamp)
        k, m = len(self.cond_idx), len(self.trans_idx)
        self._transformed = m
        if share_conditioner:
            self.st_net = GATv2Conditioner(k, 2 * m, hidden, heads, conv_layers)
        else:
            self.s_net = GATv2Conditioner(k, m, hidden, heads, conv_layers)
            self.t_net = GATv2Conditioner(k, m, hidden, heads, conv_layers)
        self.share_conditioner = share_conditioner

    def scale_shift(
        self, x_cond: torch.Tensor, graph: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounded log-scale and shift for the transformed features.

        :param x_cond: conditioning features, (M, k) nodes (PyG path) or (B, n, k) padded crowds (dense path).
        :param graph: ``edge_index`` (2, E) for the PyG path, or the (B, n) bool validity for the dense path
            (None: no padding).
        """
        dense = is_dense(graph)
        nets = (self.st_net,) if self.share_conditioner else (self.s_net, self.t_net)
        outs = [net.forward_dense(x_cond, graph) if dense else net(x_cond, graph) for net in nets]
        if self.share_conditioner:  # the two halves as views (what chunk(2) gives, in fewer ops)
            m = self._transformed
            s, t = outs[0].narrow(-1, 0, m), outs[0].narrow(-1, m, m)
        else:
            s, t = outs
        return self.scale_clamp * torch.tanh(s / self.scale_clamp), t

    def forward(self, x: torch.Tensor, graph: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Data -> latent direction: ``(y, log_det)`` with ``log_det`` per node ((M,) or (B, n)).

        :param x: (M, d) nodes with ``graph`` = ``edge_index``, or (B, n, d) with ``graph`` = validity mask
            (None: no padding).
        """
        s, t = self.scale_shift(x.index_select(-1, self.cond_idx), graph)
        moved = torch.addcmul(t, x.index_select(-1, self.trans_idx), torch.exp(s))
        return x.index_copy(-1, self.trans_idx, moved), s.sum(dim=-1)

    def inverse(self, y: torch.Tensor, graph: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent -> data direction: ``(x, log_det)`` of the inverse map, per node."""
        s, t = self.scale_shift(y.index_select(-1, self.cond_idx), graph)  # conditioning features unchanged
        moved = (y.index_select(-1, self.trans_idx) - t) * torch.exp(-s)
        return y.index_copy(-1, self.trans_idx, moved), -s.sum(dim=-1)
