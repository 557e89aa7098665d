"""Diagnostics that ask a trained policy one question each, against the expert.

:func:`crowding_response`: a fleet already flying the command (every velocity at the
target) on a jittered square lattice. The expert's label there is its repulsion (and
cohesion) alone, so the question is whether the policy answers crowding from the relative
positions it sees. Students trained with DAgger's β held near 1 answered with nothing:
0.03 m/s^2 where the expert pushed 4.2 on a 1 m lattice; the oracle stage trained on
independent fleet-steps answers 2.3 (README, Metrics).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from compass_rl import keys
from compass_rl.config import COMM_RADIUS
from compass_rl.envs.dynamics import local_observation
from compass_rl.language.headings import heading_to_velocity
from compass_rl.modules.policy import REC_PI


def cruising_lattice(*, spacing: float, side: int, heading: float, speed: float, r_c: float,
                     jitter: float = 0.3, seed: int = 0) -> TensorDict:
    """One fleet of ``side ** 2`` robots on a square lattice, every robot at the command.

    Args:
        spacing: lattice constant [m].
        side: robots per row.
        heading: commanded heading [deg], aeronautical; every velocity points there.
        speed: commanded speed [m/s].
        r_c: communication radius of the observation [m].
        jitter: standard deviation of the position noise, as a fraction of ``spacing``.
        seed: seed of the jitter.

    Returns:
        An env-style tensordict of batch ``[1]`` (free-text prompt index ``-1``, time 0).
    """
    if not (spacing > 0 and side >= 2 and r_c >= 0 and jitter >= 0):
        raise ValueError(f"spacing={spacing}, side={side}, r_c={r_c}, jitter={jitter} are "
                         "invalid: need spacing > 0, side >= 2, r_c >= 0 and jitter >= 0")
    n = side * side
    grid = torch.stack(torch.meshgrid(torch.arange(side, dtype=torch.float32),
                                      torch.arange(side, dtype=torch.float32),
                                      indexing="ij"), dim=-1).reshape(1, n, 2) * spacing
    noise = torch.randn(1, n, 2, generator=torch.Generator().manual_seed(seed))
    pos = grid + jitter * spacing * noise
    heading_t = torch.full((1, n, 1), float(heading))
    speed_t = torch.full((1, n, 1), float(speed))
    vel = heading_to_velocity(heading_t.squeeze(-1), speed_t.squeeze(-1))
    agents = TensorDict({
        "observation": local_observation(pos, vel, r_c=r_c, sparse=False),
        "position": pos, "velocity": vel, "target_heading": heading_t, "target_speed": speed_t,
        "prompt_index": torch.full((1, n), -1, dtype=torch.long),
    }, batch_size=(1, n))
    return TensorDict({keys.AGENTS: agents, keys.TIME: torch.zeros(1, 1)}, batch_size=[1])


@torch.no_grad()
def crowding_response(policy: TensorDictModuleBase, expert: TensorDictModuleBase, *,
                      spacings=(1.0, 2.0, 3.0), side: int = 8, heading: float = 90.0,
                      speed: float = 5.0, r_c: float = COMM_RADIUS, seed: int = 0) -> list[dict]:
    """The policy's and the expert's accelerations on cruising lattices.

    Args:
        policy: writes ``("agents", "action")`` from the env's keys (for a language
            policy, built for the free-text command of ``heading`` / ``speed``).
        expert: the expert it imitates (writes ``("agents", "action")``).
        spacings: lattice constants to probe [m].
        side, heading, speed, r_c, seed: see :func:`cruising_lattice`.

    Returns:
        One row per spacing: ``expert_norm`` and ``policy_norm`` (mean acceleration norms,
        m/s^2), ``cosine`` (median cosine between the two per robot) and ``ratio``
        (``policy_norm / expert_norm``).
    """
    rows = []
    for spacing in spacings:
        td = cruising_lattice(spacing=spacing, side=side, heading=heading, speed=speed,
                              r_c=r_c, seed=seed)
        a = policy(td.clone()).get(keys.ACTION)
        b = expert(td.clone()).get(keys.ACTION)
        cos = torch.nn.functional.cosine_similarity(a, b, dim=-1)
        expert_norm, policy_norm = float(b.norm(dim=-1).mean()), float(a.norm(dim=-1).mean())
        rows.append({"spacing": float(spacing), "expert_norm": expert_norm,
                     "policy_norm": policy_norm, "cosine": float(cos.median()),
                     "ratio": policy_norm / expert_norm if expert_norm > 0 else math.nan})
    return rows


def _median(x: torch.Tensor) -> float:
    return float(x.float().median())


@torch.no_grad()
def feedback_sensitivity(policy, env, *, duration: float = 10.0, eps: float = 0.01,
                         seed: int = 0) -> dict:
    """How far the feedback loop moves z, and through z the action, in a flight of ``env``.

    At every reasoning step after the first, for every robot with output token π:
    z_loop = z(rest + ψ(π)) (what the loop reads), z_rest = z(rest) (the language stage's
    z) and z(rest + ψ(π + δ)) for a random δ of norm ``eps`` |π|.

    Args:
        policy: a ``loop``-stage :class:`~compass_rl.modules.policy.CompassPolicy`.
        env: the env to fly (its schedule holds the command).
        duration: flight length [s].
        eps: relative size of the perturbation δ of π.
        seed: seed of δ.

    Returns:
        Medians over robots and reasoning steps: ``pi_norm``; ``feedback_norm`` (|ψ(π)|,
        the part of f that π sets) against ``rest_norm``; ``f_resolved`` (the share of f's
        elements that differ from the rest token's once cast to the engine's dtype, the
        input the LM reads: 1.0 in float32, the elements where ψ(π) crosses a rounding
        step in bfloat16); ``dz_feedback`` (|z_loop - z_rest|)
        against ``z_norm``; ``dz_dpi`` (|Δz| / |δ|); ``action_change`` (|a(z_loop) -
        a(z_rest)| in the same state, m/s^2); ``steps`` probed.
    """
    from torchrl.envs.utils import step_mdp


    if policy.stage != "loop":
        raise ValueError(f"feedback_sensitivity probes a loop-stage policy, not {policy.stage!r}")
    gen = torch.Generator().manual_seed(seed)
    rest = policy.feedback.rest
    stats = {k: [] for k in ("pi_norm", "feedback_norm", "f_resolved", "dz_feedback", "z_norm",
                             "dz_dpi", "action_change")}
    lm_dtype = policy.reasoner.engine.dtype
    td = env.reset()
    for step in range(int(round(duration / env.config.dt))):
        pi = td.get(REC_PI, None)
        if pi is not None and step % policy.reason_every == 0:
            rows = policy.programs.lookup(td.get(keys.PROMPT_INDEX))
            f = policy.feedback.adapt(pi)
            z_loop = policy.reasoner.step(f, rows)
            z_rest = policy.reasoner.step(policy.rest_feedback(pi, pi.shape[:-1]), rows)
            delta = torch.randn(pi.shape, generator=gen).to(pi)
            delta *= eps * pi.norm(dim=-1, keepdim=True) / delta.norm(dim=-1, keepdim=True)
            z_moved = policy.reasoner.step(policy.feedback.adapt(pi + delta), rows)
            obs, pos = td.get(keys.OBSERVATION), td.get(keys.POSITION)
            act = [policy.backbone.act(policy.backbone.tokens(policy.context(td, z), obs, pos))
                   for z in (z_loop, z_rest)]
            stats["pi_norm"].append(pi.norm(dim=-1).flatten())
            stats["feedback_norm"].append((f - rest).norm(dim=-1).flatten())
            stats["f_resolved"].append((f.to(lm_dtype) != rest.to(lm_dtype)).float()
                                       .mean(-1).flatten())
            stats["dz_feedback"].append((z_loop - z_rest).norm(dim=-1).flatten())
            stats["z_norm"].append(z_rest.norm(dim=-1).flatten())
            stats["dz_dpi"].append(((z_moved - z_loop).norm(dim=-1)
                                    / delta.norm(dim=-1)).flatten())
            stats["action_change"].append((act[0] - act[1]).norm(dim=-1).flatten())
        td = env.step(policy(td))
        td = step_mdp(td, keep_other=True, reward_keys=env.reward_keys, done_keys=env.done_keys,
                      action_keys=env.action_keys)
    out = {k: _median(torch.cat(v)) for k, v in stats.items() if v}
    return out | {"rest_norm": float(rest.norm()), "steps": len(stats["pi_norm"])}


@torch.no_grad()
def command_spread(policy, prompt_indices: list[int]) -> float:
    """Median distance between the z (at f = rest) of different prompts: the scale on
    which z tells commands apart, to set :func:`feedback_sensitivity`'s ``dz_feedback``
    against."""
    index = torch.tensor(prompt_indices).reshape(1, -1)
    z = policy.z_at_rest(policy.programs.lookup(index))[0].float()
    d = torch.cdist(z, z)
    return _median(d[~torch.eye(len(prompt_indices), dtype=torch.bool)])
