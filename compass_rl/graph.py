"""Radius graphs over fleets: dense N x N masks or cell-list edge lists.

Robots ``i != j`` of one fleet are neighbours iff ``||p_j - p_i|| <= radius``. The
dense form costs ``O(B N^2)`` memory; the sparse form bins robots into square cells of
side ``radius`` and only compares robots in adjacent cells, so its memory is
``O(B N k)`` for ``k`` robots per neighbourhood. Both expose the same reductions, so
callers never branch on the representation.
"""

from __future__ import annotations

from typing import Callable

import torch

EdgeFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# Cell offsets of a 3 x 3 stencil.
_STENCIL = torch.tensor([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)])


def radius_edges(pos: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Directed edges ``(i, j)``, ``i != j``, with ``||p_j - p_i|| <= radius``, by cell lists.

    Args:
        pos: positions ``[B, N, 2]``.
        radius: neighbourhood radius (>= 0).

    Returns:
        ``(src, dst)``: flat indices into ``B * N`` robots (``b * N + i``); edges never
        cross fleets. Each unordered pair appears in both directions.
    """
    B, N, _ = pos.shape
    device = pos.device
    empty = torch.empty(0, dtype=torch.long, device=device)
    if radius <= 0 or N < 2:
        return empty, empty
    flat = pos.reshape(B * N, 2).detach()
    cell = torch.floor(flat / radius).long()
    cell = cell - cell.min(dim=0).values + 1  # >= 1 so the stencil stays non-negative
    width = int(cell.max()) + 2
    fleet = torch.arange(B, device=device).repeat_interleave(N)
    key = (fleet * width + cell[:, 0]) * width + cell[:, 1]
    order = torch.argsort(key)
    sorted_key = key[order]
    stencil = _STENCIL.to(device)
    nb_cell = cell.unsqueeze(1) + stencil  # [BN, 9, 2]
    nb_key = (fleet.unsqueeze(1) * width + nb_cell[..., 0]) * width + nb_cell[..., 1]
    start = torch.searchsorted(sorted_key, nb_key.reshape(-1), right=False)
    stop = torch.searchsorted(sorted_key, nb_key.reshape(-1), right=True)
    counts = stop - start
    total = int(counts.sum())
    if total == 0:
        return empty, empty
    src = torch.arange(B * N, device=device).repeat_interleave(9).repeat_interleave(counts)
    first = torch.cumsum(counts, 0) - counts
    within = torch.arange(total, device=device) - first.repeat_interleave(counts)
    dst = order[start.repeat_interleave(counts) + within]
    dist2 = (flat[dst] - flat[src]).pow(2).sum(-1)
    keep = (dist2 <= radius * radius) & (src != dst)
    return src[keep], dst[keep]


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
        if sparse:
            self.src, self.dst = radius_edges(pos, radius)
            flat = pos.reshape(B * N, 2)
            self.disp = flat[self.dst] - flat[self.src]  # p_j - p_i, [E, 2]
            self.dist = self.disp.norm(dim=-1)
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
                ``[..., C]``; it sees ``[E, ...]`` (sparse) or ``[B, N, N, ...]`` (dense).

        Returns:
            ``[B, N, C]``.
        """
        values = fn(self.disp, self.dist)
        B, N = self.shape
        if self.sparse:
            out = values.new_zeros(B * N, values.shape[-1])
            return out.index_add_(0, self.src, values).reshape(B, N, -1)
        return (values * self.mask.unsqueeze(-1)).sum(dim=-2)

    def sum_neighbors(self, x: torch.Tensor) -> torch.Tensor:
        """``sum_j x_j`` over each robot's neighbours, for ``x`` of shape ``[B, N, C]``."""
        B, N = self.shape
        if self.sparse:
            flat = x.reshape(B * N, -1)
            out = flat.new_zeros(flat.shape)
            return out.index_add_(0, self.src, flat[self.dst]).reshape(B, N, -1)
        return self.mask.to(x.dtype) @ x

    def count(self) -> torch.Tensor:
        """Number of neighbours of each robot ``[B, N]`` (float)."""
        B, N = self.shape
        if self.sparse:
            out = torch.zeros(B * N, device=self.dist.device)
            return out.index_add_(0, self.src, torch.ones_like(self.dist)).reshape(B, N)
        return self.mask.sum(-1).float()
