"""CommandReader: z -> the commanded velocity, the auxiliary head of the language stage,
and the oracle's command features it reads them in."""

from __future__ import annotations

import torch
from torch import nn

from compass_rl.language.headings import CRUISE_SPEED, heading_to_velocity, velocity_to_heading
from compass_rl.precision import autocast

#: Width of the oracle context (east, north, speed), normalised by the cruise speed.
ORACLE_DIM = 3


def oracle_context(heading: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """``[*, N, 1]`` heading (deg) and speed (m/s) -> ``[*, N, 3]`` command features."""
    speed = speed.squeeze(-1)
    vel = heading_to_velocity(heading.squeeze(-1), speed)
    return torch.cat([vel, speed[..., None]], dim=-1) / CRUISE_SPEED


class CommandReader(nn.Module):
    """z ``[*, d_LM]`` -> the commanded velocity ``[*, 3]`` in the oracle's features
    ``[v̂ / 5, ŝ / 5]``: the auxiliary head of the language stage, an MLP (docs/ablations.md
    measures the linear read-out).

    With ``hidden = 0`` it is one linear map z -> command: a backbone reading it can be
    folded into a backbone reading z itself (:func:`compass_rl.training.aids.init_weights_from`).
    With ``anchors = K > 0`` the MLP scores K + 1 anchor commands — K headings evenly round
    the rose at cruise speed, and stop — and returns their softmax-weighted mean: a
    confident read-out lands exactly on a compass point, and a mix of two neighbouring
    anchors still gives any heading in between (at a slightly lower speed).

    Args:
        embedding_dim: d_LM.
        hidden: width of the hidden layer (0: linear).
        anchors: 0 (plain regression) or the number of anchor headings (8 or 16 usual).
        seed: seeds the initial weights.
    """

    def __init__(self, *, embedding_dim: int, hidden: int = 256, anchors: int = 0, seed: int = 0):
        super().__init__()
        if embedding_dim < 1 or hidden < 0 or anchors < 0:
            raise ValueError(f"CommandReader needs embedding_dim >= 1, hidden >= 0 and "
                             f"anchors >= 0, got {embedding_dim}, {hidden} and {anchors}")
        if hidden == 0 and anchors:
            raise ValueError("a linear reader (hidden=0) regresses the command: set anchors=0")
        out = anchors + 1 if anchors else ORACLE_DIM
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.net = (nn.Sequential(nn.Linear(embedding_dim, out)) if hidden == 0 else
                        nn.Sequential(nn.Linear(embedding_dim, hidden), nn.GELU(),
                                      nn.Linear(hidden, out)))
        self.anchors = anchors
        #: dtype of the matmuls (autocast; weights stay float32).
        self.compute_dtype = torch.float32
        if anchors:
            heading = torch.arange(anchors, dtype=torch.float32) * (360.0 / anchors)
            table = oracle_context(heading[:, None], torch.full((anchors, 1), CRUISE_SPEED))
            self.register_buffer("table", torch.cat([table, torch.zeros(1, ORACLE_DIM)]),
                                 persistent=False)

    def scores(self, z: torch.Tensor) -> torch.Tensor:
        """The MLP's output in float32: the command itself, or the anchors' scores."""
        with autocast(self.compute_dtype, z.device):
            return self.net(z).float()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.scores(z)
        if not self.anchors:
            return out
        return out.softmax(-1) @ self.table

    def confidence(self, z: torch.Tensor) -> torch.Tensor:
        """``[*, d_LM]`` -> ``[*]`` in [0, 1]: how sure the reading is, the larger of the stop
        anchor's weight and the read velocity's length in cruise speeds (the mean resultant
        length of the read headings; :mod:`compass_rl.modules.gate`)."""
        if not self.anchors:
            raise ValueError("the reading's confidence needs an anchor reader: set anchors > 0")
        w = self.scores(z).softmax(-1)
        return torch.maximum(w[..., -1], (w @ self.table)[..., :2].norm(dim=-1))

    def anchor_weights(self, command: torch.Tensor) -> torch.Tensor:
        """Commands ``[*, 3]`` -> the anchor weights ``[*, K + 1]`` that read their headings
        exactly: its speed share split between the two anchors around its heading (in the
        ratio that points their mean at it), the rest on stop."""
        k = self.anchors
        share = (command[..., 2] / self.table[0, 2]).clamp(0, 1)
        u = velocity_to_heading(command[..., :2]) / (360.0 / k)
        gap = 2 * torch.pi / k  # radians between two anchors
        up, down = torch.sin((u - u.floor()) * gap), torch.sin((1 - u + u.floor()) * gap)
        t = up / (up + down)
        lo = u.floor().long() % k
        weights = torch.zeros(*command.shape[:-1], k + 1, device=command.device)
        weights.scatter_(-1, lo[..., None], ((1 - t) * share)[..., None])
        weights.scatter_add_(-1, ((lo + 1) % k)[..., None], (t * share)[..., None])
        weights[..., k] = 1 - share
        return weights

    def error(self, z: torch.Tensor, command: torch.Tensor, kl_weight: float = 0.0
              ) -> torch.Tensor:
        """The fit's loss: the mean squared error of the read command against ``command``
        ``[*, 3]``, plus, with ``kl_weight`` > 0, that weight times the KL divergence from
        :meth:`anchor_weights` to the anchors' softmax (zero when read exactly; its gradient
        does not vanish as a read-out nears an anchor, the squared error's does)."""
        if not kl_weight:
            return (self(z) - command).square().sum(-1).mean()
        if not self.anchors:
            raise ValueError("kl_weight > 0 fits an anchor reader's scores: set reader_anchors > 0")
        logits = self.scores(z)
        squared = (logits.softmax(-1) @ self.table - command).square().sum(-1).mean()
        kl = nn.functional.kl_div(logits.log_softmax(-1), self.anchor_weights(command),
                                  reduction="none").sum(-1).mean()
        return squared + kl_weight * kl
