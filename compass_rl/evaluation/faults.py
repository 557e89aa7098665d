"""Communication faults between robots: delayed and lost MAST messages.

In MAST each robot broadcasts, at every layer, its normalised token (the value) and its
key; a neighbour attends over what it received (see :meth:`MASTLayer.send` /
:meth:`MASTLayer.receive`). :class:`FaultyChannel` runs a MAST backbone's layers as if
every message from another robot arrived ``delay_steps`` control steps late (the
sender's key and value of that layer as computed then) and each such message were lost
with probability ``loss``, independently per receiver, sender and control step. A robot's
own token is never delayed or lost, and displacements are measured on reception (the
rotary and edge features use the current positions).

Set it on a backbone with ``backbone.channel = FaultyChannel(...)``; ``None`` is the
perfect channel. It runs the dense neighbour path (N below ``sparse_from``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import torch

from compass_rl.modules.backbone import Neighbourhood
from compass_rl.modules.mast import MASTLayer, MASTPolicy


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Attributes:
        delay_steps: control steps every message from another robot arrives late.
        loss: probability that a message from another robot is lost.
        seed: seeds the losses.
    """

    delay_steps: int = 0
    loss: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.delay_steps < 0 or not 0 <= self.loss <= 1:
            raise ValueError(f"delay_steps={self.delay_steps} must be >= 0 and loss={self.loss} "
                             "in [0, 1]")


class FaultyChannel:
    """Delayed and lost messages for a :class:`MASTPolicy` (one flight: build a new one or
    call :meth:`reset` between flights)."""

    def __init__(self, config: FaultConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        # the last delay_steps steps' sent tokens [x per layer], oldest first
        self.history: deque = deque(maxlen=max(1, self.config.delay_steps))
        self.generator = torch.Generator().manual_seed(self.config.seed)

    def propagate(self, backbone, h: torch.Tensor, hood: Neighbourhood) -> torch.Tensor:
        """The backbone's layers over tokens ``h`` ``[B, N, d]`` through the faulty channel."""
        if not isinstance(backbone, MASTPolicy):
            raise TypeError(f"communication faults are modelled for MAST, not "
                            f"{type(backbone).__name__}: use backbone=mast")
        if hood.sparse:
            raise ValueError("communication faults run the dense neighbour path: fly fewer "
                             "robots than policy.sparse_from or set policy.neighbor_mode=dense")
        B, N, _ = h.shape
        keep = hood.mask
        if self.config.loss > 0:
            drop = torch.rand(B, N, N, generator=self.generator) < self.config.loss
            keep = keep & (~drop | torch.eye(N, dtype=torch.bool))
        sent = []
        k = self.config.delay_steps
        old = self.history[0] if k and len(self.history) == k else None  # sent k steps ago
        for layer_index, layer in enumerate(backbone.blocks):
            x = layer.norm(h)
            sent.append(x.detach())
            stale = x if old is None or old[layer_index].shape != x.shape else old[layer_index]
            h = _faulty_layer(layer, h, x, stale, hood, keep)
        self.history.append(sent)
        return h


def _faulty_layer(layer: MASTLayer, h, x, stale, hood: Neighbourhood, keep) -> torch.Tensor:
    """One MAST layer where senders' keys and values come from ``stale`` (their tokens of
    ``delay`` steps ago), the robot's own from ``x``, over the kept edges."""
    split = layer._split
    q, k_own, v_own = split(layer.q(x)), split(layer.k(x)), split(x)
    k_old, v_old = split(layer.k(stale)), split(stale)
    if layer.rotary is not None:
        theta = layer.rotary.angles(hood.pos)
        q, k_own, k_old = (layer.rotary.rotate(t, theta) for t in (q, k_own, k_old))
    scale = math.sqrt(layer.head_dim)
    logits = torch.einsum("bihd,bjhd->bhij", q, k_old) / scale
    own = (q * k_own).sum(-1).permute(0, 2, 1) / scale  # [B, H, N]
    eye = torch.eye(logits.shape[-1], dtype=torch.bool)
    logits = torch.where(eye, own[..., None], logits)
    att = logits.masked_fill(~keep[:, None], -math.inf).softmax(dim=-1)
    diag = att.diagonal(dim1=-2, dim2=-1).permute(0, 2, 1)[..., None]  # [B, N, H, 1]
    out_v = torch.einsum("bhij,bjhd->bihd", att, v_old) + diag * (v_own - v_old)
    mean_disp = torch.einsum("bhij,bjc->bihc", att, hood.pos) - hood.pos[:, :, None, :]
    mean_dist = torch.einsum("bhij,bij->bih", att, hood.dist)
    out_e = torch.cat([mean_disp, mean_dist[..., None]], dim=-1) / max(hood.r_c, 1e-6)
    return layer._finish(h, out_v, out_e)
