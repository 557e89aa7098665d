"""MASTPolicy: the multi-agent spatial transformer of the paper ("Spatial Transformer").

``h⁰_i = MLP([z_i ‖ x_i])``; ``L`` masked attention layers over neighbours within ``r_c``
(self included), each ``h_i += W_o Σ_j A_ij (W_v h_j + W_e e_ij)`` with
``e_ij = [p_j − p_i ‖ d_ij] / r_c`` followed by a pre-norm residual MLP; 2-D rotary
encoding of queries and keys at the first layer only; ``π_i = h_i^(L)``; the action is
``MLP(π_i)``. ``W_v``, ``W_e``, ``W_o`` act per head (``d_h × d_h``, ``d_h × 3``), as in
the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from compass_rl.modules.backbone import Backbone, BackboneConfig, Neighbourhood, mlp


@dataclass(frozen=True, kw_only=True)
class MastConfig(BackboneConfig):
    """MAST (paper: 4 layers, hidden 256, 8 heads of 32, λ = 96 m, r_c = 4 m).

    Attributes:
        heads: attention heads; ``hidden / heads`` must be divisible by 4 so that every
            head holds channel pairs of both axes.
        wavelength: rotary period λ [m]; frequencies ``ω_f = 2πf/λ``, ``f = 1 … hidden/4``.
    """

    heads: int = 8
    wavelength: float = 96.0

    def __post_init__(self):
        super().__post_init__()
        if self.heads < 1 or self.hidden % self.heads:
            raise ValueError(f"hidden={self.hidden} is not divisible by heads={self.heads}: "
                             "pick hidden as a multiple of heads")
        if (self.hidden // self.heads) % 4:
            raise ValueError(f"head width {self.hidden // self.heads} (hidden/heads) is not "
                             "divisible by 4: each head needs channel pairs for both axes; "
                             "pick hidden as a multiple of 4 * heads")
        if not self.wavelength > 0:
            raise ValueError(f"wavelength={self.wavelength} is invalid: the rotary period λ "
                             "must be > 0 (paper: 96 m)")

    @staticmethod
    def associated_class():
        return MASTPolicy


class Rotary2D(nn.Module):
    """2-D rotary encoding with every head seeing both axes and every frequency band.

    Head ``h``'s channel pair ``r`` is rotated by ``ω_f p^a`` with axis ``a = r mod 2`` and
    frequency index ``f = (r // 2) · H + h``: pairs alternate x / y inside each head and the
    ``hidden/4`` frequencies are dealt round the heads, so each head resolves coarse and
    fine displacements along both axes (the public MAST code gives contiguous halves to x
    and y, so with few heads a head sees one axis only).
    """

    def __init__(self, *, heads: int, head_dim: int, wavelength: float):
        super().__init__()
        pairs = head_dim // 2
        r = torch.arange(pairs)
        h = torch.arange(heads)[:, None]
        freq = (r // 2) * heads + h + 1  # f = 1 ... hidden / 4
        self.register_buffer("omega", 2 * math.pi * freq.float() / wavelength, persistent=False)
        self.register_buffer("axis", (r % 2).expand(heads, pairs).clone(), persistent=False)

    def angles(self, pos: torch.Tensor) -> torch.Tensor:
        """``[*, 2]`` positions (or displacements) -> ``[*, H, d_h/2]`` angles."""
        return self.omega * pos[..., self.axis]

    @staticmethod
    def rotate(x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Rotate channel pairs of ``x`` ``[*, H, d_h]`` by ``theta`` ``[*, H, d_h/2]``."""
        a, b = x[..., 0::2], x[..., 1::2]
        cos, sin = theta.cos(), theta.sin()
        return torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1).flatten(-2).to(x.dtype)


class HeadLinear(nn.Module):
    """A per-head linear map ``[*, H, d_in] -> [*, H, d_out]`` (block-diagonal)."""

    def __init__(self, heads: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(heads, d_out, d_in) / math.sqrt(d_in))
        self.bias = nn.Parameter(torch.zeros(heads, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...hi,hoi->...ho", x, self.weight) + self.bias


class MASTLayer(nn.Module):
    """One round of masked attention with neighbours, then a pre-norm residual MLP.

    :meth:`forward` runs the fleet at once; :meth:`send` and :meth:`receive` are the same
    layer as one robot runs it (what it broadcasts; how it updates its own token from what
    its neighbours sent), used by :class:`~compass_rl.modules.DecentralizedExecutor`.
    """

    def __init__(self, *, hidden: int, heads: int, rotary: Rotary2D | None):
        super().__init__()
        self.heads, self.head_dim = heads, hidden // heads
        self.norm = nn.LayerNorm(hidden)
        self.q = nn.Linear(hidden, hidden)
        self.k = nn.Linear(hidden, hidden)
        self.v = HeadLinear(heads, self.head_dim, self.head_dim)
        self.e = HeadLinear(heads, 3, self.head_dim)
        self.o = HeadLinear(heads, self.head_dim, self.head_dim)
        self.mlp_norm = nn.LayerNorm(hidden)
        self.mlp = mlp([hidden, 2 * hidden, hidden])
        self.rotary = rotary

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.heads, self.head_dim))

    def _finish(self, h, out_v, out_e):
        """h + W_o(Σ A W_v x_j + W_e Σ A e_ij), then the residual MLP."""
        h = h + self.o(self.v(out_v) + self.e(out_e)).flatten(-2)
        return h + self.mlp(self.mlp_norm(h))

    def forward(self, h: torch.Tensor, hood: Neighbourhood) -> torch.Tensor:
        x = self.norm(h)
        q, k, v = self._split(self.q(x)), self._split(self.k(x)), self._split(x)
        if self.rotary is not None:
            theta = self.rotary.angles(hood.pos)
            q, k = self.rotary.rotate(q, theta), self.rotary.rotate(k, theta)
        # W_v is linear: Σ_j A_ij W_v x_j = W_v Σ_j A_ij x_j.
        out_v, out_e = hood.attend(q, k, v)
        return self._finish(h, out_v, out_e)

    # ----------------------------------------------------------- one robot at a time
    def send(self, h_j: torch.Tensor) -> dict[str, torch.Tensor]:
        """What robot j broadcasts: its key and its normalised token ``[d]`` each."""
        x = self.norm(h_j)
        return {"key": self.k(x), "value": x}

    def receive(self, h_i: torch.Tensor, inbox: dict[str, torch.Tensor],
                disp: torch.Tensor, r_c: float) -> torch.Tensor:
        """Robot i's new token from its neighbours' messages (``[m, d]``, itself included)
        and their measured displacements ``p_j - p_i`` (``[m, 2]``)."""
        q = self._split(self.q(self.norm(h_i)))  # [H, dh]
        k = self._split(inbox["key"])  # [m, H, dh]
        if self.rotary is not None:
            # q_iᵀ R(ω p_i)ᵀ R(ω p_j) k_j = q_iᵀ R(ω (p_j - p_i)) k_j: only the measured
            # displacement is needed.
            k = self.rotary.rotate(k, self.rotary.angles(disp))
        att = (torch.einsum("hd,mhd->hm", q, k) / math.sqrt(self.head_dim)).softmax(dim=-1)
        edge = torch.cat([disp, disp.norm(dim=-1, keepdim=True)], dim=-1) / max(r_c, 1e-6)
        out_v = torch.einsum("hm,mhd->hd", att, self._split(inbox["value"]))
        out_e = torch.einsum("hm,mc->hc", att, edge)
        return self._finish(h_i, out_v, out_e)


class MASTPolicy(Backbone):
    """The paper's multi-agent spatial transformer as a TensorDict module.

    Examples:
        >>> policy = MASTPolicy(config=MastConfig(), context_dim=576, obs_dim=5)
        >>> td = TensorDict({"agents": {"context": torch.randn(1, 64, 576),
        ...     "observation": torch.randn(1, 64, 5),
        ...     "position": torch.randn(1, 64, 2) * 8}}, batch_size=[1])
        >>> policy(td)["agents", "action"].shape
        torch.Size([1, 64, 2])
    """

    def _build_layers(self):
        c = self.config
        rotary = Rotary2D(heads=c.heads, head_dim=c.hidden // c.heads, wavelength=c.wavelength)
        return [MASTLayer(hidden=c.hidden, heads=c.heads, rotary=rotary if i == 0 else None)
                for i in range(c.layers)]

    def _propagate(self, h, hood):
        for layer in self.blocks:
            h = layer(h, hood)
        return h
