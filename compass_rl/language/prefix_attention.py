"""Attention of the two loop tokens against shared prefix keys and values.

A reasoning step runs only f and g through the first ℓ layers; their queries attend to the
stored keys/values of each robot's program P ‖ T and to each other. Robots that read the
same program share one stored row: the queries of a program's robots are stacked and meet
its keys in one matmul, so no per-robot copy of the prefix is ever made (at N = 1024 robots
on one program that copy was the step's largest memory and bandwidth cost).

Without gradients on the CPU (flights, DAgger collection, evaluation) and where robots share
programs, the prefix part runs in one fused flash-attention call per layer, whose
log-sum-exp merges it exactly with the two loop keys; with gradients (training through the
LM) the scores are formed explicitly, since the fused kernel's log-sum-exp carries none, and
so they are where every robot reads its own program.

The function is registered with transformers' ``AttentionInterface`` as
:data:`ATTENTION_NAME`. Without the ``compass_prefix`` keyword it is exactly transformers'
SDPA attention, so prefix encoding, full forwards and generation are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import ALL_MASK_ATTENTION_FUNCTIONS, sdpa_mask

#: The attention implementation an engine's LM runs with.
ATTENTION_NAME = "compass_prefix"
#: Above this ratio of padded to real query rows, programs are not grouped (each robot
#: then reads its program's keys through a gather, which costs the same as grouping).
MAX_PADDING = 2.0
#: Without gradients on the CPU, the fused kernel runs where the stored key rows it repeats
#: over the query heads (programs x tokens) are at most this many times the query rows
#: (robots x loop tokens), i.e. where robots share programs.
FUSED_KEY_RATIO = 1.0


@dataclass
class PrefixGroups:
    """Which robots read which stored program, laid out for grouped attention.

    Robots are placed in ``G`` groups of ``width`` slots; group ``k`` reads stored program
    ``programs[k]``, and robot ``r`` sits at flat slot ``slots[r]`` of the ``G * width``.

    Attributes:
        keys: per layer ``[U, kv_heads, T, head_dim]`` stored keys (rotated).
        values: per layer, as ``keys``.
        programs: ``[G]`` stored program of each group.
        slots: ``[R]`` flat slot of each robot.
        width: slots per group.
        key_mask: ``[G, T]`` True on the real tokens of each group's program.
        lengths: ``[G]`` real tokens of each group's program.
        every_program: ``programs`` is ``0 .. U-1``, so the stored rows are read in place.
        in_place: robot ``r`` sits at slot ``r`` and no slot is padding, so queries need no
            copy into the group layout.
        tail_keys: per layer ``[U, kv_heads, 1, head_dim]``: one more stored token after
            each program (a held feedback token), or None.
        tail_values: per layer, as ``tail_keys``.
        captured: when a list, each layer appends the loop tokens' rotated keys and values
            ``[R, kv_heads, Q, head_dim]`` to it (how a held token's are computed to keep).
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    programs: torch.Tensor
    slots: torch.Tensor
    width: int
    key_mask: torch.Tensor
    lengths: torch.Tensor
    every_program: bool = False
    in_place: bool = False
    tail_keys: list[torch.Tensor] | None = None
    tail_values: list[torch.Tensor] | None = None
    captured: list | None = None
    _masks: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, *, keys, values, mask, lengths, index: torch.Tensor,
              tail: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
              capture: bool = False) -> "PrefixGroups":
        """Group robots reading programs ``index`` ``[R]`` of a cache of ``mask`` ``[U, T]``;
        ``tail``: (keys, values) of one more token after every program, read as its last."""
        programs, inverse, counts = torch.unique(index, return_inverse=True, return_counts=True)
        rows, width = index.numel(), int(counts.max())
        if programs.numel() * width > MAX_PADDING * rows:
            programs, slots, width = index, torch.arange(rows, device=index.device), 1
        else:
            order = torch.argsort(inverse, stable=True)
            start = torch.cumsum(counts, 0) - counts
            rank = torch.empty_like(inverse)
            rank[order] = torch.arange(rows, device=index.device) - start[inverse[order]]
            slots = inverse * width + rank
        every = programs.numel() == mask.shape[0] and torch.equal(
            programs, torch.arange(mask.shape[0], device=programs.device))
        in_place = programs.numel() * width == rows and torch.equal(
            slots, torch.arange(rows, device=slots.device))
        key_mask, lengths = mask[programs].bool(), lengths[programs]
        if tail is not None:
            key_mask = torch.cat([key_mask, key_mask.new_ones(key_mask.shape[0], 1)], dim=-1)
            lengths = lengths + 1
        return cls(keys=keys, values=values, programs=programs, slots=slots, width=width,
                   key_mask=key_mask, lengths=lengths, every_program=every, in_place=in_place,
                   tail_keys=None if tail is None else tail[0],
                   tail_values=None if tail is None else tail[1],
                   captured=[] if capture else None)

    def attend(self, layer: int, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
               *, scaling: float, sliding_window: int | None = None) -> torch.Tensor:
        """Attention output ``[R, Q, H, D]`` of the loop tokens at ``layer``.

        Args:
            query: ``[R, H, Q, D]`` rotated queries of the Q loop tokens.
            key: ``[R, kv, Q, D]`` their rotated keys.
            value: ``[R, kv, Q, D]`` their values.
        """
        R, H, Q, D = query.shape
        kv = key.shape[1]
        gq = H // kv * Q  # query rows per key/value head and robot
        G, W = self.programs.numel(), self.width
        if self.captured is not None:
            self.captured.append((key, value))
        K, V = self.keys[layer], self.values[layer]
        if not self.every_program:  # else group k reads program k: no copy
            K, V = K.index_select(0, self.programs), V.index_select(0, self.programs)
        if self.tail_keys is not None:
            K = torch.cat([K, self.tail_keys[layer].index_select(0, self.programs)], dim=-2)
            V = torch.cat([V, self.tail_values[layer].index_select(0, self.programs)], dim=-2)
        K, V = K.to(query.dtype), V.to(query.dtype)
        T = K.shape[-2]
        if self._fused_pays(query, key, value, T):
            return self._attend_fused(query, key, value, K, V, scaling=scaling,
                                      sliding_window=sliding_window)

        spread = self._spread
        q = spread(query.reshape(R, kv, gq, D))
        k, v = spread(key), spread(value)
        q_groups = q.view(G, W, kv, gq, D).transpose(1, 2).reshape(G, kv, W * gq, D)
        s_prefix = (q_groups @ K.transpose(-1, -2)).view(G, kv, W, gq, T)
        s_loop = (q @ k.transpose(-1, -2)).view(G, W, kv, gq, Q).transpose(1, 2)
        scores = torch.cat([s_prefix, s_loop], dim=-1).float() * scaling
        scores = scores.masked_fill(~self._visible(Q, gq, T, sliding_window), float("-inf"))
        probs = scores.softmax(-1).to(query.dtype)
        out = (probs[..., :T].reshape(G, kv, W * gq, T) @ V).view(G, kv, W, gq, D)
        out = out.transpose(1, 2).reshape(G * W, kv, gq, D)
        out = out + probs[..., T:].transpose(1, 2).reshape(G * W, kv, gq, Q) @ v
        out = self._gather(out).reshape(R, H, Q, D)
        return out.transpose(1, 2)

    def _fused_pays(self, query, key, value, T: int) -> bool:
        """Whether :meth:`_attend_fused` runs: on the CPU, without gradients, and where the
        stored keys it repeats over the query heads (``G * T`` rows) are at most
        :data:`FUSED_KEY_RATIO` times the query rows (``R * Q``); with a program per robot
        the explicit scores cost less (``benchmarks/lm_latent.py``)."""
        if query.device.type != "cpu" or (torch.is_grad_enabled() and (
                query.requires_grad or key.requires_grad or value.requires_grad)):
            return False
        return self.programs.numel() * T <= FUSED_KEY_RATIO * query.shape[0] * query.shape[2]

    def _spread(self, t: torch.Tensor) -> torch.Tensor:
        """``[R, ...]`` -> ``[G * W, ...]`` in group layout, padding rows zero."""
        if self.in_place:
            return t
        rows = self.programs.numel() * self.width
        return t.new_zeros(rows, *t.shape[1:]).index_copy(0, self.slots, t)

    def _gather(self, t: torch.Tensor) -> torch.Tensor:
        """``[G * W, ...]`` in group layout -> ``[R, ...]``."""
        return t if self.in_place else t.index_select(0, self.slots)

    def _attend_fused(self, query, key, value, K, V, *, scaling: float,
                      sliding_window: int | None) -> torch.Tensor:
        """:meth:`attend` without gradients: the prefix part in torch's fused CPU flash
        attention, merged with the loop part through its log-sum-exp (float32).

        Queries stay in the projections' robot-major layout ``[rows, Q, H, D]``: the kernel
        reads them as ``[G, H, W * Q, D]`` through strides and writes its output in the
        same layout, so no query or output is copied; the stored keys are repeated over
        the query heads of their group instead (``T`` rows per program)."""
        R, H, Q, D = query.shape
        kv = key.shape[1]
        rep = H // kv
        G, W, T = self.programs.numel(), self.width, K.shape[-2]
        rows = self._spread(query.transpose(1, 2)).contiguous()  # [G * W, Q, H, D]
        q_heads = rows.view(G, W * Q, H, D).transpose(1, 2)  # [G, H, W * Q, D], a view
        visible = self._visible(Q, rep * Q, T, sliding_window)[:, 0, 0, :Q]  # [G, Q, T + Q]
        bias = self._prefix_bias(visible[..., :T], (Q, T, sliding_window), query.dtype)
        out_p, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(
            q_heads, K.repeat_interleave(rep, dim=1), V.repeat_interleave(rep, dim=1), 0.0,
            False, attn_mask=bias, scale=scaling)
        out_p = self._gather(out_p.transpose(1, 2).reshape(G * W, Q, H, D))  # [R, Q, H, D]
        lse = self._gather(lse.view(G, H, W, Q).permute(0, 2, 3, 1).reshape(G * W, Q, H))
        # loop scores [R, Q, H, Q]: every (query head, loop key head) pair in one small bmm,
        # then each query head's own key head
        pairs = query.transpose(1, 2).reshape(R, Q * H, D) @ key.transpose(1, 2).reshape(
            R, Q * kv, D).transpose(1, 2)
        pairs = pairs.view(R, Q, kv, rep, Q, kv).diagonal(dim1=2, dim2=5)  # [R,Q,rep,Q,kv]
        s_loop = pairs.permute(0, 1, 4, 2, 3).reshape(R, Q, H, Q).float() * scaling
        s_loop = s_loop.masked_fill(~visible[0, :, None, T:], float("-inf"))
        top = torch.maximum(lse, s_loop.amax(-1))
        w_prefix = (lse - top).exp()
        w_loop = (s_loop - top[..., None]).exp()
        total = w_prefix + w_loop.sum(-1)
        if bias is not None:  # a row whose prefix is all masked has no out_p
            out_p = torch.where(w_prefix[..., None] > 0, out_p, out_p.new_zeros(()))
        # out = (w_p out_p + Σ_j w_j v_j) / (w_p + Σ_j w_j) in float32, then one cast back
        out = out_p * (w_prefix / total)[..., None]
        weights = (w_loop / total[..., None]).view(R, Q, kv, rep, Q)
        per_group = out.view(R, Q, kv, rep, D)
        loop_values = value.transpose(1, 2)  # [R, Q, kv, D]
        for j in range(Q):
            per_group.addcmul_(weights[..., j, None], loop_values[:, None, j, :, None, :])
        return out.to(query.dtype)

    def _prefix_bias(self, visible: torch.Tensor, layout: tuple, dtype: torch.dtype
                     ) -> torch.Tensor | None:
        """The flash kernel's additive mask for prefix visibility ``[G, Q, T]`` (per loop
        token) of ``layout`` ``(Q, T, sliding_window)``: None when every key is visible,
        ``[G, 1, 1, T]`` when both loop tokens see the same keys, else ``[G, 1, W * Q, T]``.
        Built once per step and layout."""
        cache_key = ("bias", *layout, dtype)
        if cache_key in self._masks:
            return self._masks[cache_key]
        bias = None
        if not bool(visible.all()):
            G, Q, T = visible.shape
            if bool((visible == visible[:, :1]).all()):
                visible = visible[:, :1]
            else:
                visible = visible[:, None].expand(G, self.width, Q, T).reshape(G, -1, T)
            bias = torch.zeros(visible.shape, dtype=dtype, device=visible.device)
            bias = bias.masked_fill(~visible, float("-inf"))[:, None]
        self._masks[cache_key] = bias
        return bias

    def _visible(self, Q: int, gq: int, T: int, sliding_window: int | None) -> torch.Tensor:
        """``[G, 1, 1, gq, T + Q]`` which keys each query row may attend to; a
        sliding-window layer stores only its last ``T`` prefix slots. Built once per step
        and layout (every layer of one kind shares it)."""
        cached = self._masks.get((Q, gq, T, sliding_window))
        if cached is None:
            cached = self._masks[Q, gq, T, sliding_window] = self._build_visible(
                Q, gq, T, sliding_window)
        return cached

    def _build_visible(self, Q: int, gq: int, T: int, sliding_window: int | None) -> torch.Tensor:
        device = self.key_mask.device
        full = self.key_mask.shape[-1]
        q_tok = torch.arange(gq, device=device) % Q  # loop token of each query row
        loop = torch.arange(Q, device=device)[None, :] <= q_tok[:, None]  # causal
        prefix = self.key_mask[:, None, full - T:].expand(-1, gq, -1)  # [G, gq, T]
        if sliding_window is not None:
            # position of each stored slot in its program, and of each loop token
            slot = torch.arange(full - T, full, device=device)[None]
            key_pos = slot - (full - self.lengths[:, None])
            q_pos = self.lengths[:, None] + q_tok[None]  # [G, gq]
            prefix = prefix & (q_pos[:, :, None] - key_pos[:, None, :] < sliding_window)
            loop = loop & (q_tok[:, None] - torch.arange(Q, device=device)[None] < sliding_window)
        both = torch.cat([prefix, loop[None].expand(prefix.shape[0], -1, -1)], dim=-1)
        return both[:, None, None]


def prefix_attention(module, query, key, value, attention_mask, *, scaling=None, dropout=0.0,
                     compass_prefix: PrefixGroups | None = None, sliding_window=None,
                     softcap=None, **kwargs):
    """transformers' SDPA attention, or the grouped loop-token attention when a reasoning
    step passes ``compass_prefix``."""
    if compass_prefix is None:
        return sdpa_attention_forward(module, query, key, value, attention_mask, scaling=scaling,
                                      dropout=dropout, sliding_window=sliding_window,
                                      softcap=softcap, **kwargs)
    if softcap is not None:
        raise NotImplementedError("the cached reasoning step does not support attention logit "
                                  "soft-capping: use an engine without it")
    if scaling is None:
        scaling = query.shape[-1] ** -0.5
    out = compass_prefix.attend(module.layer_idx, query, key, value, scaling=scaling,
                                sliding_window=sliding_window)
    return out, None


AttentionInterface.register(ATTENTION_NAME, prefix_attention)
ALL_MASK_ATTENTION_FUNCTIONS.register(ATTENTION_NAME, sdpa_mask)
