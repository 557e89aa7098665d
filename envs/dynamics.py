"""Physics shared by the native env and the VMAS scenario, so both backends agree.

Double integrator in 2-D stepped by semi-implicit Euler (VMAS's scheme):
``v <- v + u dt`` then ``p <- p + v dt``, with ``u`` norm-clipped to ``a_max``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from compass_rl.graph import RadiusGraph

#: Width of the local observation ``[v_i (2), mu_Ni (1), v_e (2)]``.
OBS_DIM = 5


def fleet_generator(seed: int, fleet: int, episode: int) -> torch.Generator:
    """A generator seeded by ``(seed, fleet, episode)``: each fleet's draws are reproducible
    on their own, whatever the batch size or the order of resets."""
    state = np.random.SeedSequence([seed, fleet, episode]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def sample_initial_state(*, n_agents: int, density: float, init_speed: float,
                         generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions uniform on the disk of radius ``sqrt(N / (pi density))``, velocities
    uniform in ``[-init_speed, init_speed]`` per axis (paper's initial conditions).

    Returns:
        ``(pos, vel)``, each ``[N, 2]`` float32.
    """
    radius = math.sqrt(n_agents / (math.pi * density))
    u = torch.rand(n_agents, 3, generator=generator)
    r = radius * u[:, 0].sqrt()  # sqrt for uniform area density
    phi = 2 * math.pi * u[:, 1]
    pos = torch.stack((r * torch.cos(phi), r * torch.sin(phi)), dim=-1)
    vel = (torch.rand(n_agents, 2, generator=generator) * 2 - 1) * init_speed
    return pos, vel


def clip_norm(u: torch.Tensor, a_max: float) -> torch.Tensor:
    """Scale each vector ``[..., 2]`` down to norm ``a_max`` if longer (direction kept)."""
    norm = u.norm(dim=-1, keepdim=True)
    return u * torch.clamp(a_max / norm.clamp_min(1e-12), max=1.0)


def integrate(pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor, dt: float):
    """One semi-implicit Euler step; ``u`` is already clipped. Returns ``(pos, vel)``."""
    vel = vel + u * dt
    return pos + vel * dt, vel


def local_observation(pos: torch.Tensor, vel: torch.Tensor, *, r_c: float,
                      sparse: bool) -> torch.Tensor:
    """Per-robot observation from neighbours within ``r_c`` only.

    ``x_i = [v_i, mu_Ni, v_e]``: own velocity, mean distance to the neighbours, and the
    velocity error ``v_i - mean_{j in N_i} v_j``. A robot with no neighbour sees
    ``mu_Ni = r_c`` (nobody closer than the range) and ``v_e = 0``.

    Args:
        pos, vel: ``[B, N, 2]``.
        r_c: communication radius.
        sparse: use cell lists (``O(N k)`` memory) instead of N x N distances.

    Returns:
        ``[B, N, 5]``.
    """
    graph = RadiusGraph.build(pos, radius=r_c, sparse=sparse)
    count = graph.count().unsqueeze(-1)
    has = count > 0
    safe = count.clamp_min(1.0)
    mu = torch.where(has, graph.sum_edges(lambda d, r: r.unsqueeze(-1)) / safe,
                     torch.full_like(count, r_c))
    v_e = torch.where(has, vel - graph.sum_neighbors(vel) / safe, torch.zeros_like(vel))
    return torch.cat((vel, mu, v_e), dim=-1)


def tracking_reward(vel: torch.Tensor, target_vel: torch.Tensor) -> torch.Tensor:
    """Diagnostic reward ``-||v_i - v*||`` ``[B, N, 1]`` (training imitates the expert)."""
    return -(vel - target_vel).norm(dim=-1, keepdim=True)
