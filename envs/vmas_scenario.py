"""A VMAS scenario with the native env's dynamics, for ``torchrl.envs.libs.vmas.VmasEnv``.

Same double integrator (mass 1, drag 0, no collisions, one substep, semi-implicit
Euler), same norm clipping, same initial-state sampler and seeds, same local
observation. Positions and velocities are returned as VMAS ``info`` entries
(``("agents", "info", "position")``...). VMAS loops over agents in Python, so it is
much slower than the native env at large N; it exists for parity and for users who
already build on VMAS.

Examples:
    >>> from torchrl.envs.libs.vmas import VmasEnv
    >>> env = VmasEnv(LanguageFlockingScenario(), num_envs=2, continuous_actions=True,
    ...               max_steps=10, n_agents=8)
"""

from __future__ import annotations

import torch
from vmas.simulator.core import Agent, Sphere, World
from vmas.simulator.scenario import BaseScenario
from vmas.simulator.utils import ScenarioUtils

from compass_rl.config import EnvConfig
from compass_rl.envs.dynamics import (clip_norm, fleet_generator, local_observation,
                                      sample_initial_state, tracking_reward)
from compass_rl.language.headings import CRUISE_SPEED, heading_to_velocity


class LanguageFlockingScenario(BaseScenario):
    """Language flocking in VMAS under one constant command.

    Scenario kwargs: ``n_agents``, ``dt``, ``a_max``, ``r_c``, ``density``,
    ``init_speed``, ``init_seed`` (the native env's ``seed``: same initial states; VmasEnv's
    own ``seed`` only seeds torch), ``heading`` (deg) and ``speed`` (m/s); defaults as
    :class:`compass_rl.config.EnvConfig`. Invalid values raise the same errors.
    """

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> World:
        defaults = EnvConfig()
        self.config = EnvConfig(
            n_agents=kwargs.pop("n_agents", defaults.n_agents), dt=kwargs.pop("dt", defaults.dt),
            a_max=kwargs.pop("a_max", defaults.a_max), r_c=kwargs.pop("r_c", defaults.r_c),
            density=kwargs.pop("density", defaults.density),
            init_speed=kwargs.pop("init_speed", defaults.init_speed),
            seed=kwargs.pop("init_seed", defaults.seed))
        heading = float(kwargs.pop("heading", 90.0))
        speed = float(kwargs.pop("speed", CRUISE_SPEED))
        ScenarioUtils.check_kwargs_consumed(kwargs)
        self.target_vel = heading_to_velocity(torch.tensor(heading), torch.tensor(speed)).to(device)
        self._episode = torch.zeros(batch_dim, dtype=torch.long)
        world = World(batch_dim, device, dt=self.config.dt, substeps=1, drag=0.0)
        for i in range(self.config.n_agents):
            world.add_agent(Agent(name=f"agent_{i}", collide=False, shape=Sphere(0.1),
                                  u_range=self.config.a_max, mass=1.0))
        self._obs_cache = None
        # VMAS resets once while building the env; that draw must not consume episode 0,
        # so the user's first reset sees the same initial state as the native env's.
        self._construction_reset = True
        return world

    def reset_world_at(self, env_index: int | None = None) -> None:
        cfg = self.config
        fleets = range(self.world.batch_dim) if env_index is None else [int(env_index)]
        for b in fleets:
            gen = fleet_generator(cfg.seed, b, int(self._episode[b]))
            if not self._construction_reset:
                self._episode[b] += 1
            pos, vel = sample_initial_state(n_agents=cfg.n_agents, density=cfg.density,
                                            init_speed=cfg.init_speed, generator=gen)
            for i, agent in enumerate(self.world.agents):
                agent.set_pos(pos[i].to(self.world.device), batch_index=b)
                agent.set_vel(vel[i].to(self.world.device), batch_index=b)
        self._construction_reset = False
        self._obs_cache = None

    def process_action(self, agent: Agent) -> None:
        agent.action.u = clip_norm(agent.action.u, self.config.a_max)

    def post_step(self) -> None:
        self._obs_cache = None

    def _stacked(self) -> tuple[torch.Tensor, torch.Tensor]:
        pos = torch.stack([a.state.pos for a in self.world.agents], dim=1)
        vel = torch.stack([a.state.vel for a in self.world.agents], dim=1)
        return pos, vel

    def observation(self, agent: Agent) -> torch.Tensor:
        if self._obs_cache is None:  # VMAS asks agent by agent; compute the fleet once
            pos, vel = self._stacked()
            self._obs_cache = local_observation(pos, vel, r_c=self.config.r_c,
                                                sparse=self.config.use_sparse)
        return self._obs_cache[:, self.world.agents.index(agent)]

    def reward(self, agent: Agent) -> torch.Tensor:
        return tracking_reward(agent.state.vel, self.target_vel).squeeze(-1)

    def info(self, agent: Agent) -> dict[str, torch.Tensor]:
        return {"position": agent.state.pos, "velocity": agent.state.vel}
