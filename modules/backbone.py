"""The backbone interface: reasoning state + local observation -> π and acceleration.

Every backbone (MAST, GNN, MLP) maps each robot's context ``c_i`` (the reasoning state
``z_i``, or the true command for the oracle stage) and its local observation ``x_i`` to an
output token ``π_i`` and an acceleration ``u_i = MLP(π_i)``; the FeedbackAdapter reads the
same ``π_i``. Positions enter only as differences ``p_j - p_i`` within the communication
radius, so every backbone is translation invariant and permutation equivariant, and the
same weights run at any N.

Backbones are chosen through :data:`BACKBONES` (name -> config dataclass) and built with
:func:`make_backbone`; a new backbone is a config dataclass + a :class:`Backbone` subclass
+ a registry entry, and the shared tests then run on it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from compass_rl.config import COMM_RADIUS
from compass_rl.graph import CellBlocks, neighbor_candidates
from compass_rl.keys import ACTION, CONTEXT, OBSERVATION, PI, POSITION
from compass_rl.precision import autocast

NEIGHBOR_MODES = ("auto", "dense", "sparse", "block")


@dataclass(frozen=True, kw_only=True)
class BackboneConfig:
    """Settings shared by every backbone.

    Attributes:
        hidden: token width ``d``.
        layers: rounds of neighbour communication (MAST/GNN layers); MLP: residual blocks.
        r_c: communication radius [m]; 0 means every robot sees only itself.
        max_neighbors: neighbours a robot listens to (itself included), the nearest first;
            the sparse path keeps ``O(N k)`` memory with it. At the paper's density a robot
            has ~13 neighbours within 4 m, so 32 leaves room for compressed flocks.
        neighbor_mode: ``dense`` (N x N masks), ``sparse`` (per-robot neighbour lists),
            ``block`` (dense attention within blocks of nearby robots, the fastest at large
            N) or ``auto`` (``block`` from ``sparse_from`` robots, else ``dense``). All four
            compute the same function.
        sparse_from: N from which ``auto`` leaves the dense path.
        encoder_hidden: hidden widths of the input MLP ``h⁰ = MLP([c ‖ x])``; empty: one
            hidden layer of width ``hidden``.
        seed: initialisation seed.
    """

    hidden: int = 256
    layers: int = 4
    r_c: float = COMM_RADIUS
    max_neighbors: int = 32
    neighbor_mode: str = "auto"
    sparse_from: int = 512
    encoder_hidden: tuple[int, ...] = ()
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "encoder_hidden", tuple(self.encoder_hidden))
        if any(not isinstance(w, int) or w < 1 for w in self.encoder_hidden):
            raise ValueError(f"encoder_hidden={list(self.encoder_hidden)} is invalid: give "
                             "positive layer widths, or [] for one layer of width hidden")
        if self.hidden < 1 or self.layers < 1:
            raise ValueError(f"hidden={self.hidden}, layers={self.layers}: both must be >= 1")
        if not self.r_c >= 0:
            raise ValueError(f"r_c={self.r_c} is invalid: the radius must be >= 0 (0: no "
                             "communication)")
        if self.max_neighbors < 1:
            raise ValueError(f"max_neighbors={self.max_neighbors} is invalid: it must be >= 1")
        if self.neighbor_mode not in NEIGHBOR_MODES:
            raise ValueError(f"neighbor_mode={self.neighbor_mode!r} is unknown: choose one of "
                             f"{NEIGHBOR_MODES}")

    #: Training stages the backbone takes part in (an ablation may allow fewer).
    stages = ("oracle", "language", "loop")
    #: How z may enter it (``CompassPolicy``'s ``context``).
    contexts = ("latent", "command")

    @staticmethod
    def associated_class() -> type[Backbone]:
        raise NotImplementedError


class Neighbourhood:
    """Each robot's neighbours within ``r_c`` (itself included), dense, as lists or in
    blocks.

    Dense: ``mask`` ``[B, N, N]``. Sparse: ``index`` ``[B*N, k]`` flat indices of the
    ``k`` nearest robots within ``r_c`` (``valid`` marks real slots) with their
    displacements; memory ``O(B N k)``. Block: :class:`~compass_rl.graph.CellBlocks` of
    nearby robots with a ``[nb, size, L]`` mask, so attention is a batched matmul per block
    (no per-robot gathers). All give the same reductions.

    Attributes:
        pos: positions ``[B, N, 2]`` relative to each fleet's centroid (a translation
            that leaves every difference unchanged and keeps rotary angles small).
    """

    #: Robots per chunk of the sparse attention: bounds its gathered tensors (128 robots x
    #: 32 neighbours x 256 channels are small enough to be reused by the allocator).
    CHUNK = 128
    #: Robots per block of the block path.
    BLOCK = 32

    def __init__(self, pos: torch.Tensor, *, r_c: float, max_neighbors: int, mode: str):
        B, N, _ = pos.shape
        if mode == "block" and not r_c > 0:
            mode = "sparse"  # nobody hears anybody: the lists hold only the robot itself
        self.shape, self.r_c, self.mode = (B, N), float(r_c), mode
        self.sparse = mode != "dense"
        self.pos = pos - pos.mean(dim=1, keepdim=True)
        scale = max(self.r_c, 1e-6)
        if mode == "block":
            self._build_blocks(max_neighbors)
        elif mode == "sparse":
            flat = self.pos.reshape(B * N, 2)
            if r_c > 0:
                cand, ok = neighbor_candidates(self.pos, r_c)
            else:
                cand, ok = torch.arange(B * N, device=pos.device)[:, None], None
            disp = flat[cand] - flat[:, None]
            dist = disp.norm(dim=-1)
            inside = dist <= r_c if ok is None else ok & (dist <= r_c)
            k = min(max_neighbors, cand.shape[1])
            # The k nearest within r_c; self (distance 0) always comes first.
            key = torch.where(inside, dist, torch.full_like(dist, math.inf))
            order = key.topk(k, dim=1, largest=False).indices
            self.index = cand.gather(1, order)
            self.valid = inside.gather(1, order)
            self.disp = disp.gather(1, order[..., None].expand(-1, -1, 2))
            self.dist = dist.gather(1, order)
            self.edge = torch.cat([self.disp, self.dist[..., None]], dim=-1) / scale  # [BN,k,3]
        else:
            disp = self.pos[:, None, :, :] - self.pos[:, :, None, :]  # [B, i, j, 2] = p_j - p_i
            self.dist = disp.norm(dim=-1)
            self.mask = self.dist <= r_c
            self.mask |= torch.eye(N, dtype=torch.bool, device=pos.device)
            if max_neighbors < N:
                kth = torch.where(self.mask, self.dist, torch.full_like(self.dist, math.inf))
                limit = kth.topk(max_neighbors, dim=-1, largest=False).values[..., -1:]
                self.mask &= self.dist <= limit
        self._scale = scale

    def _build_blocks(self, max_neighbors: int) -> None:
        """The block layout and its ``[nb, size, L]`` mask: keys within ``r_c`` of the same
        fleet, at most the ``max_neighbors`` nearest."""
        B, N = self.shape
        flat = self.pos.reshape(B * N, 2)
        self.blocks = blocks = CellBlocks.build(self.pos, self.r_c, size=self.BLOCK)
        self.block_pos = flat[blocks.key]  # [nb, L, 2]
        self.query_pos = flat[blocks.query]  # [nb, S, 2]
        dist = (self.block_pos[:, None] - self.query_pos[:, :, None]).norm(dim=-1)
        same = (blocks.key // N)[:, None] == (blocks.query // N)[:, :, None]
        mask = same & blocks.key_valid[:, None] & (dist <= self.r_c)
        if max_neighbors < mask.shape[-1] and bool((mask.sum(-1) > max_neighbors).any()):
            kth = torch.where(mask, dist, torch.full_like(dist, math.inf))
            limit = kth.topk(max_neighbors, dim=-1, largest=False).values[..., -1:]
            mask &= dist <= limit
        self.block_mask, self.block_dist = mask, dist
        # Keys and queries relative to their block's centre: small numbers, exact enough in
        # bf16 (the fleet-centred positions reach tens of metres).
        centre = self.query_pos.mean(dim=1, keepdim=True)
        self.query_rel, self.key_rel = self.query_pos - centre, self.block_pos - centre
        self._block_consts: dict[tuple, tuple] = {}

    def _block_inputs(self, dtype: torch.dtype, heads: int) -> tuple:
        """The block path's constants in the scores' dtype and head-major layout (batch
        ``heads * nb``, what ``baddbmm`` reads without a copy): the additive mask
        ``[heads * nb, S, L]``, key offsets ``[heads * nb, L, 2]``, distances ``[nb, S, L]``
        and the flat query and key indices. Built once per step and dtype, shared by every
        layer."""
        key = (dtype, heads)
        if key not in self._block_consts:
            nb, S, L = self.block_mask.shape
            bias = torch.zeros((nb, S, L), device=self.block_mask.device,
                               dtype=dtype).masked_fill(~self.block_mask, -math.inf)
            key_rel = self.key_rel.to(dtype)[None].expand(heads, nb, L, 2)
            self._block_consts[key] = (
                bias[None].expand(heads, nb, S, L).reshape(heads * nb, S, L),
                key_rel.reshape(heads * nb, L, 2), self.block_dist.to(dtype),
                self.blocks.query.flatten(), self.blocks.key.flatten())
        return self._block_consts[key]

    def _attend_blocks(self, q, k, v):
        """:meth:`attend` on the block layout: one masked batched matmul per block and head,
        the mask added inside it (``baddbmm``), everything in the dtype of ``q``. Blocks
        are gathered head-major (``[heads, robots, dh]`` rows), so every batched matmul
        reads its operands in place."""
        B, N, H, dh = q.shape
        nb, S = self.blocks.query.shape
        dtype = q.dtype
        bias, key_rel, dist, query_index, key_index = self._block_inputs(dtype, H)
        L = key_index.numel() // nb

        def gather(t, index, rows):  # [B, N, H, dh] -> [H * nb, rows, dh]
            heads = t.reshape(B * N, H, dh).to(dtype).transpose(0, 1)
            return heads.index_select(1, index).view(H * nb, rows, dh)

        qb = gather(q * (1 / math.sqrt(dh)), query_index, S)
        kb, vb = gather(k, key_index, L), gather(v, key_index, L)
        att = torch.baddbmm(bias, qb, kb.transpose(1, 2)).softmax(dim=-1).to(dtype)
        out_v = torch.bmm(att, vb).view(H, nb * S, dh)
        # Σ_j A_ij (p_j - p_i) = A p - p_i because each row of A sums to one.
        mean_pos = torch.bmm(att, key_rel).view(H, nb, S, 2).float()
        mean_disp = mean_pos - self.query_rel[None]
        mean_dist = (att.view(H, nb, S, L) * dist).sum(-1).float()  # [H, nb, S]
        out_e = torch.cat([mean_disp, mean_dist[..., None]], dim=-1) / self._scale
        slot = self.blocks.slot_of
        return (out_v.index_select(1, slot).transpose(0, 1).float().reshape(B, N, H, dh),
                out_e.view(H, nb * S, 3).index_select(1, slot).transpose(0, 1).reshape(
                    B, N, H, 3))

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Masked softmax attention over neighbours, per head.

        Args:
            q, k, v: ``[B, N, H, dh]``.

        Returns:
            ``(Σ_j A_ij v_j, Σ_j A_ij e_ij)``: ``[B, N, H, dh]`` and ``[B, N, H, 3]``.
        """
        B, N, H, dh = q.shape
        if self.mode == "block":
            return self._attend_blocks(q, k, v)
        if self.sparse:
            # gathers move memory, so they run in the compute dtype of q (bf16 under autocast)
            q, k, v = (t.reshape(B * N, H, dh).to(q.dtype) for t in (q, k, v))
            # Rows in chunks: the gathered neighbour keys and values are the largest
            # tensors, [rows, k, H, dh]; chunking caps them without changing the result.
            outs = [self._attend_rows(q, k, v, rows)
                    for rows in torch.arange(B * N, device=q.device).split(self.CHUNK)]
            out_v = torch.cat([o for o, _ in outs])
            out_e = torch.cat([e for _, e in outs])
            return out_v.reshape(B, N, H, dh), out_e.reshape(B, N, H, 3)
        logits = torch.einsum("bihd,bjhd->bhij", q, k) / math.sqrt(dh)
        att = logits.masked_fill(~self.mask[:, None], -math.inf).softmax(dim=-1)
        out_v = torch.einsum("bhij,bjhd->bihd", att, v)
        # Σ_j A_ij (p_j - p_i) = A p - p_i because each row of A sums to one.
        mean_disp = torch.einsum("bhij,bjc->bihc", att, self.pos) - self.pos[:, :, None, :]
        mean_dist = torch.einsum("bhij,bij->bih", att, self.dist)
        out_e = torch.cat([mean_disp, mean_dist[..., None]], dim=-1) / self._scale
        return out_v, out_e

    def _attend_rows(self, q, k, v, rows):
        """Attention of robots ``rows`` over their neighbour lists. Neighbour keys and
        values are gathered as embedding rows (the fastest gather here) and scored
        elementwise, so no gathered tensor is permuted or copied again (1.6x faster than
        batched matmuls on permuted gathers at N = 1024, float32)."""
        index, valid = self.index[rows], self.valid[rows]
        n, H, dh = len(rows), q.shape[1], q.shape[2]
        keys = torch.nn.functional.embedding(index, k.reshape(k.shape[0], -1))
        logits = (q[rows][:, None] * keys.view(n, -1, H, dh)).sum(-1).float() / math.sqrt(dh)
        att = logits.masked_fill(~valid[..., None], -math.inf).softmax(dim=1)  # [n, k, H]
        values = torch.nn.functional.embedding(index, v.reshape(v.shape[0], -1))
        out_v = (att.to(v.dtype)[..., None] * values.view(n, -1, H, dh)).sum(1)
        return out_v.float(), torch.einsum("nkh,nkc->nhc", att, self.edge[rows])

    def mean(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean_j x_j, mean_j e_ij)`` over each robot's neighbours; ``x`` ``[B, N, C]``."""
        B, N, C = x.shape
        if self.mode == "block":
            w = self.block_mask.to(x.dtype)
            w = w / w.sum(-1, keepdim=True).clamp_min(1)
            out_x = w @ x.reshape(B * N, C)[self.blocks.key]
            mean_disp = w @ self.block_pos - self.query_pos
            mean_dist = (w * self.block_dist).sum(-1, keepdim=True)
            out_e = torch.cat([mean_disp, mean_dist], dim=-1) / self._scale
            return (self.blocks.unblock(out_x).reshape(B, N, C),
                    self.blocks.unblock(out_e).reshape(B, N, 3))
        if self.sparse:
            w = self.valid.to(x.dtype)
            w = w / w.sum(-1, keepdim=True)
            out_x = torch.einsum("nk,nkc->nc", w, x.reshape(B * N, C)[self.index])
            out_e = torch.einsum("nk,nkc->nc", w, self.edge)
            return out_x.reshape(B, N, C), out_e.reshape(B, N, 3)
        w = self.mask.to(x.dtype)
        w = w / w.sum(-1, keepdim=True)
        mean_disp = w @ self.pos - self.pos
        mean_dist = (w * self.dist).sum(-1, keepdim=True)
        return w @ x, torch.cat([mean_disp, mean_dist], dim=-1) / self._scale


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with GELU between them."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.GELU()]
    return nn.Sequential(*layers[:-1])


class Backbone(TensorDictModuleBase, ABC):
    """Base of every backbone: input MLP, communication layers, action head.

    Reads ``context_key`` ``[*, N, context_dim]``, ``("agents", "observation")``
    ``[*, N, obs_dim]`` and ``("agents", "position")`` ``[*, N, 2]``; writes
    ``("agents", "pi")`` ``[*, N, hidden]`` and ``("agents", "action")`` ``[*, N, 2]``.

    Args:
        config: the backbone's config dataclass.
        context_dim: width of the context: the engine's ``hidden_size`` for z, or the
            oracle command's width.
        obs_dim: width of the local observation (from the env's spec).
        action_dim: width of the action (from the env's spec).
        context_key: where the context is read (default ``("agents", "context")``, where
            :class:`~compass_rl.modules.policy.CompassPolicy` puts z or the command).
    """

    def __init__(self, *, config: BackboneConfig, context_dim: int, obs_dim: int,
                 action_dim: int = 2, context_key=CONTEXT):
        super().__init__()
        for name, value in (("context_dim", context_dim), ("obs_dim", obs_dim),
                            ("action_dim", action_dim)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is invalid: it must be a positive integer")
        self.config = config
        self.context_dim, self.obs_dim, self.action_dim = context_dim, obs_dim, action_dim
        self.in_keys = [context_key, OBSERVATION, POSITION]
        self.out_keys = [PI, ACTION]
        #: How messages travel between robots: None is the perfect channel; e.g.
        #: :class:`compass_rl.evaluation.faults.FaultyChannel` delays and drops them.
        self.channel = None
        #: dtype of the matmuls (autocast; weights stay float32); outputs are float32.
        self.compute_dtype = torch.float32
        d = config.hidden
        with torch.random.fork_rng():
            torch.manual_seed(config.seed)
            self.encoder = mlp([context_dim + obs_dim, *(config.encoder_hidden or (d,)), d])
            self.blocks = nn.ModuleList(self._build_layers())
            self.head = nn.Sequential(nn.LayerNorm(d), mlp([d, d, action_dim]))

    @abstractmethod
    def _build_layers(self) -> list[nn.Module]:
        """The communication layers (built under the config's seed)."""

    @abstractmethod
    def _propagate(self, h: torch.Tensor, hood: Neighbourhood | None) -> torch.Tensor:
        """Tokens ``[B, N, d]`` after every layer (``hood`` is None for backbones that
        do not communicate)."""

    #: Whether the backbone exchanges messages with neighbours.
    communicates: bool = True

    def neighbor_path(self, n_agents: int) -> str:
        """The neighbour path at ``n_agents`` robots: ``auto`` is ``block`` from
        ``sparse_from`` robots, ``dense`` below."""
        mode = self.config.neighbor_mode
        if mode == "auto":
            return "block" if n_agents >= self.config.sparse_from else "dense"
        return mode

    def neighbourhood(self, pos: torch.Tensor) -> Neighbourhood:
        c = self.config
        return Neighbourhood(pos, r_c=c.r_c, max_neighbors=c.max_neighbors,
                             mode=self.neighbor_path(pos.shape[1]))

    def observe(self, obs: torch.Tensor) -> torch.Tensor:
        """The observation the backbone uses. With ``r_c = 0`` a robot sees only itself: the
        neighbour statistics after its own velocity (the env's layout ``[v_i, μ, v_e]``) take
        the values of a robot without neighbours (``μ = r_c = 0``, ``v_e = 0``)."""
        if self.config.r_c > 0:
            return obs
        return torch.cat([obs[..., :2], obs.new_zeros(*obs.shape[:-1], obs.shape[-1] - 2)], -1)

    def encode(self, context: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``h⁰ = MLP([c ‖ x])`` row by row."""
        return self.encoder(torch.cat([context, self.observe(obs)], dim=-1))

    def check_inputs(self, context, obs, pos) -> None:
        if context.shape[-1] != self.context_dim:
            raise ValueError(
                f"the context (z) has width {context.shape[-1]} but the backbone was built for "
                f"context_dim={self.context_dim}: build it with context_dim=engine.hidden_size "
                "of the engine in use")
        if obs.shape[-1] != self.obs_dim or pos.shape[-1] != 2:
            raise ValueError(f"observation width {obs.shape[-1]} / position width "
                             f"{pos.shape[-1]}: expected {self.obs_dim} / 2 (from the env spec)")
        if not (context.shape[:-1] == obs.shape[:-1] == pos.shape[:-1]) or pos.ndim < 2:
            raise ValueError(f"context {tuple(context.shape)}, observation {tuple(obs.shape)} "
                             f"and position {tuple(pos.shape)} must share [*, N]")
        if not torch.isfinite(pos).all():
            raise ValueError("positions contain NaN or inf: check the env state (a diverged "
                             "simulation) before calling the policy")

    def tokens(self, context: torch.Tensor, obs: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """π for every robot: ``[*, N, d]``."""
        self.check_inputs(context, obs, pos)
        lead, n = pos.shape[:-2], pos.shape[-2]
        flat = (-1, n)
        hood = self.neighbourhood(pos.reshape(*flat, 2)) if self.communicates else None
        with autocast(self.compute_dtype, pos.device):
            h = self.encode(context.reshape(*flat, self.context_dim),
                            obs.reshape(*flat, self.obs_dim))
            if self.channel is not None and hood is not None:
                h = self.channel.propagate(self, h, hood)
            else:
                h = self._propagate(h, hood)
        return h.reshape(*lead, n, -1).float()

    def act(self, pi: torch.Tensor) -> torch.Tensor:
        """Acceleration from π (the env clips it to ``a_max``)."""
        with autocast(self.compute_dtype, pi.device):
            return self.head(pi).float()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = [tensordict.get(k, None) for k in self.in_keys]
        if any(t is None for t in inputs):
            missing = [k for k, t in zip(self.in_keys, inputs) if t is None]
            raise KeyError(f"the backbone reads {self.in_keys}; the tensordict lacks {missing}")
        context, obs, pos = inputs
        pi = self.tokens(context, obs, pos)
        tensordict.set(PI, pi)
        tensordict.set(ACTION, self.act(pi))
        return tensordict


def make_backbone(config: BackboneConfig, *, context_dim: int, obs_dim: int,
                  action_dim: int = 2, context_key=CONTEXT) -> Backbone:
    """Build the backbone ``config`` describes (sizes from the engine and env specs)."""
    return config.associated_class()(config=config, context_dim=context_dim, obs_dim=obs_dim,
                                     action_dim=action_dim, context_key=context_key)
