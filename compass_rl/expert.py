"""The centralised potential-field expert that supervises training (paper: the oracle).

Four terms summed per robot, then norm-clipped to ``a_max``:

``u_i = k_a (vbar - v_i) + k_t (v* - v_i) + (k_c / R) (pbar - p_i)
+ k_r sum_{j: d_ij < d_r} (1 - d_ij / d_r)^2 (p_i - p_j) / d_ij``

with ``vbar`` / ``pbar`` the fleet's mean velocity / centroid, ``v*`` the commanded
velocity and ``R = sqrt(N / (pi density))`` the nominal fleet radius. Alignment,
cohesion and repulsion sum to zero over the fleet, so only tracking moves the centre of
mass (unless ``cohesion_radius`` spares isolated robots the cohesion term). The expert
sees the whole fleet, which a decentralised policy cannot; with ``local_radius`` > 0,
``vbar`` and ``pbar`` are each robot's neighbourhood means instead, so every term is
observable from neighbours (the neighbourhood means do not sum to zero exactly).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from compass_rl import keys
from compass_rl.config import ExpertConfig, dataclass_from_mapping
from compass_rl.envs.dynamics import clip_norm
from compass_rl.graph import RadiusGraph
from compass_rl.language.headings import heading_to_velocity


def expert_acceleration(pos: torch.Tensor, vel: torch.Tensor, target_vel: torch.Tensor, *,
                        config: ExpertConfig, a_max: float, sparse: bool) -> torch.Tensor:
    """The expert's accelerations ``[B, N, 2]`` for states ``pos``, ``vel`` ``[B, N, 2]``."""
    N = pos.shape[-2]
    radius = math.sqrt(N / (math.pi * config.density))
    if config.local_radius > 0:  # neighbourhood means; a robot alone is its own mean
        graph = RadiusGraph.build(pos, radius=config.local_radius, sparse=sparse)
        count = graph.count().unsqueeze(-1)
        alone = (count == 0).to(pos.dtype)
        vbar = graph.sum_neighbors(vel) / count.clamp_min(1) + alone * vel
        pbar = graph.sum_neighbors(pos) / count.clamp_min(1) + alone * pos
    else:
        vbar, pbar = vel.mean(dim=-2, keepdim=True), pos.mean(dim=-2, keepdim=True)
    align = config.k_align * (vbar - vel)
    track = config.k_track * (target_vel - vel)
    cohesion = (config.k_cohesion / radius) * (pbar - pos)
    if config.cohesion_radius > 0:  # isolated robots: no pull they could not observe
        near = RadiusGraph.build(pos, radius=config.cohesion_radius, sparse=sparse).count()
        cohesion = cohesion * (near > 0).unsqueeze(-1).to(cohesion.dtype)
    d_r = config.d_repulsion

    def push(disp, dist):  # disp = p_j - p_i; push i away from j
        w = (1 - dist / d_r).clamp_min(0).pow(2) / dist.clamp_min(1e-6)
        return -disp * w.unsqueeze(-1)

    repulsion = config.k_repulsion * RadiusGraph.build(pos, radius=d_r, sparse=sparse).sum_edges(push)
    return clip_norm(align + track + cohesion + repulsion, a_max)


#: Named expert gains, one yaml each under ``compass_rl/conf/expert/`` (``expert=<name>`` in
#: every recipe):
#: ``paper``, the paper's centralised oracle; ``neighbour``, the neighbour-only expert whose
#: every term a robot observes at r_c (no centroid pull; alignment to the neighbours' mean
#: within 4 m; repulsion range 3.5 m). A decentralised student cannot see the fleet's centroid
#: or mean velocity, so it learns the neighbour-only expert exactly and the paper's only on
#: average (docs/results.md has the measurements).
EXPERTS: dict[str, ExpertConfig] = {
    "paper": ExpertConfig(),
    "neighbour": ExpertConfig(k_cohesion=0.0, d_repulsion=3.5, local_radius=4.0),
}


def expert_config_from(mapping: dict) -> ExpertConfig:
    """The gains of an ``expert`` config group entry (its ``name`` is the yaml's label)."""
    return dataclass_from_mapping(ExpertConfig, {k: v for k, v in mapping.items() if k != "name"})


class CentralizedExpert(TensorDictModuleBase):
    """The expert as a TensorDict policy or DAgger relabeller.

    Keyword Args:
        config: gains (:class:`ExpertConfig`).
        a_max: acceleration limit (use the env's).
        out_key: ``("agents", "action")`` to fly, ``("agents", "expert_action")`` to
            label states another policy visited.
        sparse: cell-list neighbour search for the repulsion term (large fleets).

    Examples:
        >>> from compass_rl import keys
        >>> expert = CentralizedExpert(config=ExpertConfig(), a_max=5.0,
        ...                            out_key=keys.EXPERT_ACTION)
    """

    in_keys = [keys.POSITION, keys.VELOCITY, keys.TARGET_HEADING, keys.TARGET_SPEED]

    def __init__(self, *, config: ExpertConfig, a_max: float, out_key=keys.ACTION,
                 sparse: bool = False):
        super().__init__()
        if not isinstance(config, ExpertConfig):
            raise TypeError(f"config must be an ExpertConfig, got {type(config).__name__}")
        if not (math.isfinite(a_max) and a_max > 0):
            raise ValueError(f"a_max={a_max!r} is invalid: a_max must be a finite number > 0")
        self.config = config
        self.a_max = float(a_max)
        self.sparse = sparse
        self.out_keys = [out_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = heading_to_velocity(tensordict.get(keys.TARGET_HEADING).squeeze(-1),
                                     tensordict.get(keys.TARGET_SPEED).squeeze(-1))
        u = expert_acceleration(tensordict.get(keys.POSITION), tensordict.get(keys.VELOCITY),
                                target, config=self.config, a_max=self.a_max, sparse=self.sparse)
        tensordict.set(self.out_keys[0], u)
        return tensordict
