"""A backbone in MAST's place: a message-passing GNN.

The same ``r_c`` graph (self included), the same number of hops and the same edge
features ``e_ij = [p_j − p_i ‖ d_ij] / r_c`` as MAST, mean aggregation instead of attention:
``h_i += W_o GELU(W_s x_i + W_m mean_j x_j + W_e mean_j e_ij)`` with ``x = LN(h)``, then a
pre-norm residual MLP.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from compass_rl.modules.backbone import Backbone, BackboneConfig, Neighbourhood, mlp


@dataclass(frozen=True, kw_only=True)
class GnnConfig(BackboneConfig):
    """Message-passing GNN over the r_c graph (same hops and edge features as MAST)."""

    @staticmethod
    def associated_class():
        return GNNPolicy


class GNNLayer(nn.Module):
    """One round of mean message passing, then a pre-norm residual MLP."""

    def __init__(self, *, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.self_w = nn.Linear(hidden, hidden)
        self.message = nn.Linear(hidden, hidden, bias=False)
        self.edge = nn.Linear(3, hidden, bias=False)
        self.out = nn.Linear(hidden, hidden)
        self.mlp_norm = nn.LayerNorm(hidden)
        self.mlp = mlp([hidden, 2 * hidden, hidden])

    def _finish(self, h, x, mean_x, mean_e):
        h = h + self.out(nn.functional.gelu(self.self_w(x) + self.message(mean_x)
                                            + self.edge(mean_e)))
        return h + self.mlp(self.mlp_norm(h))

    def forward(self, h: torch.Tensor, hood: Neighbourhood) -> torch.Tensor:
        x = self.norm(h)
        mean_x, mean_e = hood.mean(x)
        return self._finish(h, x, mean_x, mean_e)

    def send(self, h_j: torch.Tensor) -> dict[str, torch.Tensor]:
        """What robot j broadcasts: its normalised token."""
        return {"value": self.norm(h_j)}

    def receive(self, h_i, inbox, disp, r_c):
        """Robot i's update from its neighbours' messages ``[m, d]`` and displacements."""
        edge = torch.cat([disp, disp.norm(dim=-1, keepdim=True)], dim=-1) / max(r_c, 1e-6)
        return self._finish(h_i, self.norm(h_i), inbox["value"].mean(0), edge.mean(0))


class GNNPolicy(Backbone):
    """Message-passing GNN backbone (``backbone=gnn``)."""

    def _build_layers(self):
        return [GNNLayer(hidden=self.config.hidden) for _ in range(self.config.layers)]

    def _propagate(self, h, hood):
        for layer in self.blocks:
            h = layer(h, hood)
        return h
