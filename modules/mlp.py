"""A backbone in MAST's place without communication: a per-robot MLP, ``layers`` pre-norm
residual blocks on ``h⁰ = MLP([z ‖ x])`` (the paper's engine table flies it as individual
agents).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from compass_rl.modules.backbone import Backbone, BackboneConfig, mlp


@dataclass(frozen=True, kw_only=True)
class MlpConfig(BackboneConfig):
    """Per-robot MLP: no communication (``r_c`` and the neighbour settings are unused)."""

    @staticmethod
    def associated_class():
        return MLPPolicy


class MLPBlock(nn.Module):
    """A pre-norm residual MLP block (no messages)."""

    def __init__(self, *, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.mlp = mlp([hidden, 2 * hidden, hidden])

    def forward(self, h: torch.Tensor, hood=None) -> torch.Tensor:
        return h + self.mlp(self.norm(h))

    def send(self, h_j):
        return {}

    def receive(self, h_i, inbox, disp, r_c):
        return self(h_i)


class MLPPolicy(Backbone):
    """Per-robot MLP backbone (``backbone=mlp``): no communication."""

    communicates = False

    def _build_layers(self):
        return [MLPBlock(hidden=self.config.hidden) for _ in range(self.config.layers)]

    def _propagate(self, h, hood):
        for block in self.blocks:
            h = block(h)
        return h
