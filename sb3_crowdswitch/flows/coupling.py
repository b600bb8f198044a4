"""RealNVP affine coupling whose scale and shift come from GATv2 over the pedestrian graph (eqs. 7-8).

The binary mask ``b`` is over the *feature* dimension, the same for every node: the masked features of all
nodes condition, through attention, the affine map of the other features.  The Jacobian is therefore block
triangular and its log-determinant is the sum of the log-scales, and a node permutation permutes the output
(the flow is permutation equivariant, the density invariant).  A node-wise mask would break both.
"""

from __future__ import annotations

import torch
from torch import nn
from torch_geometric.nn import GATv2Conv


class GATv2Conditioner(nn.Module):
    """Per-node outputs from GATv2 message passing followed by a small node-wise MLP.

    The last layer starts at zero, so an untrained coupling is the identity (a stable start for the flow).

    :param in_dim: input features per node.
    :param out_dim: outputs per node.
    :param hidden: width of the GATv2 layers (split over the heads) and of the MLP.
    :param heads: attention heads per GATv2 layer (must divide ``hidden``).
    :param conv_layers: number of GATv2 layers.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 64, heads: int = 4, conv_layers: int = 1) -> None:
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
        h = x
        for k, conv in enumerate(self.convs):
            h = conv(h if k == 0 else nn.functional.elu(h), edge_index)
        return self.mlp(h)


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
        if share_conditioner:
            self.st_net = GATv2Conditioner(k, 2 * m, hidden, heads, conv_layers)
        else:
            self.s_net = GATv2Conditioner(k, m, hidden, heads, conv_layers)
            self.t_net = GATv2Conditioner(k, m, hidden, heads, conv_layers)
        self.share_conditioner = share_conditioner

    def scale_shift(self, x_cond: torch.Tensor, edge_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounded log-scale and shift for the transformed features, (M, m) each."""
        if self.share_conditioner:
            s, t = self.st_net(x_cond, edge_index).chunk(2, dim=-1)
        else:
            s, t = self.s_net(x_cond, edge_index), self.t_net(x_cond, edge_index)
        return self.scale_clamp * torch.tanh(s / self.scale_clamp), t

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Data -> latent direction: returns ``(y, log_det)`` with ``log_det`` per node, (M,)."""
        s, t = self.scale_shift(x[:, self.cond_idx], edge_index)
        y = x.clone()
        y[:, self.trans_idx] = x[:, self.trans_idx] * torch.exp(s) + t
        return y, s.sum(dim=-1)

    def inverse(self, y: torch.Tensor, edge_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent -> data direction: returns ``(x, log_det)`` of the inverse map, per node."""
        s, t = self.scale_shift(y[:, self.cond_idx], edge_index)  # conditioning features are unchanged
        x = y.clone()
        x[:, self.trans_idx] = (y[:, self.trans_idx] - t) * torch.exp(-s)
        return x, -s.sum(dim=-1)
