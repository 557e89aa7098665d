"""Radius graphs over fleets: dense N x N masks or cell-list edge lists.

Robots ``i != j`` of one fleet are neighbours iff ``||p_j - p_i|| <= radius``. The
dense form costs ``O(B N^2)`` memory; the sparse form bins robots into square cells of
side ``radius`` and only compares robots in adjacent cells (padded neighbour lists), so
its memory is ``O(B N k)`` for ``k`` candidates per robot. Both expose the same
reductions, so callers never branch on the representation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

EdgeFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def neighbor_candidates(pos: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate neighbours of every robot by cell lists, padded to a common width ``K``.

    Robots are binned into square cells of side ``radius`` and sorted by (fleet, cell x,
    cell y). The 3 x 3 cells around a robot form three strips of consecutive keys, i.e.
    three contiguous ranges of the sorted order, so the candidates are gathered without
    any per-cell Python loop. Every true neighbour is among the candidates.

    Args:
        pos: positions ``[B, N, 2]``.
        radius: cell side (> 0).

    Returns:
        ``(cand, valid)``, both ``[B * N, K]``: flat indices ``b * N + j`` of candidates
        (never of another fleet) and which of the ``K`` slots hold one.
    """
    B, N, _ = pos.shape
    device = pos.device
    key, sorted_key, order, width = _cell_order(pos, radius)
    lo, hi = _strip_ranges(key, sorted_key, width)  # [BN, 3]
    length = int((hi - lo).max())
    slot = lo.unsqueeze(-1) + torch.arange(length, device=device)  # [BN, 3, L]
    valid = slot < hi.unsqueeze(-1)
    cand = order[slot.clamp_max(B * N - 1)]
    return cand.reshape(B * N, 3 * length), valid.reshape(B * N, 3 * length)


def _cell_order(pos: torch.Tensor, radius: float):
    """Robots binned into square cells of side ``radius`` and sorted by (fleet, cell x,
    cell y): ``(key, sorted_key, order, width)``; the 3 x 3 cells around key ``c`` are the
    key ranges ``c + s * width + [-1, 1]`` for ``s`` in -1, 0, 1."""
    B, N, _ = pos.shape
    flat = pos.reshape(B * N, 2).detach()
    cell = torch.floor(flat / radius).long()
    cell = cell - cell.min(dim=0).values + 1  # >= 1 so the stencil never goes negative
    width = int(cell.max()) + 2
    fleet = torch.arange(B, device=pos.device).repeat_interleave(N)
    key = (fleet * width + cell[:, 0]) * width + cell[:, 1]
    sorted_key, order = torch.sort(key)
    return key, sorted_key, order, width


def _strip_ranges(keys: torch.Tensor, sorted_key: torch.Tensor, width: int):
    """``(lo, hi)`` ``[*, 3]``: the three strips of 3 x 3 cells around cell ``keys`` as
    ranges ``[lo, hi)`` of the sorted order."""
    strips = keys.unsqueeze(-1) + torch.tensor([-width, 0, width], device=keys.device)
    return torch.searchsorted(sorted_key, strips - 1), torch.searchsorted(sorted_key, strips + 2)


@dataclass
class CellBlocks:
    """Robots in blocks of ``size`` consecutive robots of the cell order, with every robot
    any of them may hear: dense attention per block instead of per-robot neighbour lists.

    A block's keys are the union of its robots' 3 x 3 cells of side ``radius``: three
    contiguous ranges of the cell order (made disjoint), so every neighbour within
    ``radius`` of a block member is among them and no robot appears twice.

    Attributes:
        query: ``[nb, size]`` flat index ``b * N + i`` of each block's robots (padding
            slots repeat the last robot).
        query_valid: ``[nb, size]`` real slots.
        key: ``[nb, L]`` flat index of each block's keys (padding slots repeat one).
        key_valid: ``[nb, L]`` real slots.
        slot_of: ``[B * N]`` each robot's slot in ``query`` flattened.
    """

    query: torch.Tensor
    query_valid: torch.Tensor
    key: torch.Tensor
    key_valid: torch.Tensor
    slot_of: torch.Tensor

    def unblock(self, t: torch.Tensor) -> torch.Tensor:
        """Per-slot values ``[nb, size, ...]`` -> per-robot values ``[B * N, ...]``."""
        return t.flatten(0, 1)[self.slot_of]

    @classmethod
    def build(cls, pos: torch.Tensor, radius: float, *, size: int) -> "CellBlocks":
        """Blocks of the fleets ``pos`` ``[B, N, 2]`` (cells of side ``radius`` > 0)."""
        total = pos.shape[0] * pos.shape[1]
        device = pos.device
        _, sorted_key, order, width = _cell_order(pos, radius)
        blocks = -(-total // size)
        slot = torch.arange(blocks * size, device=device).view(blocks, size)
        query_valid = slot < total
        slot = slot.clamp_max(total - 1)
        # the sorted order is monotone, so a block's ranges run from its first robot's
        # lower bounds to its last robot's upper bounds
        lo, _ = _strip_ranges(sorted_key[slot[:, 0]], sorted_key, width)
        _, hi = _strip_ranges(sorted_key[slot[:, -1]], sorted_key, width)
        start = torch.maximum(lo, torch.cat([lo[:, :1], hi[:, :-1]], dim=1))
        length = (hi - start).clamp_min(0)  # [nb, 3] disjoint ranges
        ends = length.cumsum(1)
        span = int(ends[:, -1].max())
        j = torch.arange(span, device=device)
        strip = (j[None, :, None] >= ends[:, None, :]).sum(-1).clamp_max(2)  # [nb, L]
        offset = j[None] - (ends - length).gather(1, strip)
        position = (start.gather(1, strip) + offset).clamp_max(total - 1)
        slot_of = torch.empty_like(order)
        slot_of[order] = torch.arange(total, device=device)
        return cls(query=order[slot], query_valid=query_valid, key=order[position],
                   key_valid=j[None] < ends[:, -1:], slot_of=slot_of)


class RadiusGraph:
    """Neighbourhoods of every robot of every fleet at one instant.

    Build it with :meth:`build`; reduce over neighbours with :meth:`count`,
    :meth:`sum_neighbors` and :meth:`sum_edges`. Self-loops are excluded.

    Examples:
        >>> pos = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [9.0, 0.0]]])
        >>> RadiusGraph.build(pos, radius=4.0, sparse=True).count()
        tensor([[1., 1., 0.]])
    """

    def __init__(self, *, pos: torch.Tensor, radius: float, sparse: bool):
        self.shape = pos.shape[:2]
        self.radius = float(radius)
        self.sparse = sparse
        B, N = self.shape
        if sparse and radius > 0:
            self.cand, valid = neighbor_candidates(pos, radius)
            flat = pos.reshape(B * N, 2)
            self.disp = flat.index_select(0, self.cand.reshape(-1)).reshape(
                *self.cand.shape, 2) - flat.unsqueeze(1)  # p_j - p_i, [BN, K, 2]
            self.dist = self.disp.norm(dim=-1)
            own = torch.arange(B * N, device=pos.device).unsqueeze(1)
            self.mask = valid & (self.dist <= radius) & (self.cand != own)
        elif sparse:  # r = 0: nobody communicates
            self.cand = torch.zeros(B * N, 0, dtype=torch.long, device=pos.device)
            self.disp = pos.new_zeros(B * N, 0, 2)
            self.dist = pos.new_zeros(B * N, 0)
            self.mask = torch.zeros(B * N, 0, dtype=torch.bool, device=pos.device)
        else:
            self.disp = pos.unsqueeze(-3) - pos.unsqueeze(-2)  # [B, i, j, 2] = p_j - p_i
            self.dist = self.disp.norm(dim=-1)
            eye = torch.eye(N, dtype=torch.bool, device=pos.device)
            self.mask = (self.dist <= radius) & ~eye if radius > 0 else torch.zeros_like(
                self.dist, dtype=torch.bool)

    @classmethod
    def build(cls, pos: torch.Tensor, *, radius: float, sparse: bool) -> "RadiusGraph":
        """Neighbour structure of positions ``[B, N, 2]`` within ``radius``."""
        return cls(pos=pos, radius=radius, sparse=sparse)

    def sum_edges(self, fn: EdgeFn) -> torch.Tensor:
        """``sum_j fn(p_j - p_i, d_ij)`` over each robot's neighbours.

        Args:
            fn: maps displacements ``[..., 2]`` and distances ``[...]`` to per-edge values
                ``[..., C]``; it sees ``[B*N, K, ...]`` (sparse) or ``[B, N, N, ...]``
                (dense); values in unused slots are discarded.

        Returns:
            ``[B, N, C]``.
        """
        values = fn(self.disp, self.dist) * self.mask.unsqueeze(-1)
        return values.sum(dim=-2).reshape(*self.shape, -1)

    def sum_neighbors(self, x: torch.Tensor) -> torch.Tensor:
        """``sum_j x_j`` over each robot's neighbours, for ``x`` of shape ``[B, N, C]``."""
        B, N = self.shape
        if self.sparse:
            flat = x.reshape(B * N, -1)
            gathered = flat.index_select(0, self.cand.reshape(-1)).reshape(
                *self.cand.shape, flat.shape[-1])
            return (gathered * self.mask.unsqueeze(-1)).sum(dim=1).reshape(B, N, -1)
        return self.mask.to(x.dtype) @ x

    def count(self) -> torch.Tensor:
        """Number of neighbours of each robot ``[B, N]`` (float)."""
        return self.mask.sum(-1).float().reshape(self.shape)
