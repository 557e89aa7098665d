"""The vectorised language-flocking environment (TorchRL ``EnvBase``).

A batch of ``B`` fleets of ``N`` double-integrator robots under a schedule of operator
commands. Per-robot entries live under the ``"agents"`` group with shape ``[B, N, ...]``;
``done`` / ``terminated`` / ``truncated`` sit at the root with shape ``[B, 1]``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from compass_rl import keys
from compass_rl.config import CommandSchedule, EnvConfig
from compass_rl.language.headings import heading_to_velocity
from compass_rl.envs.dynamics import (OBS_DIM, clip_norm, fleet_generator, integrate, local_observation,
                           sample_initial_state, tracking_reward)


#: Offsets the seed of command-pool draws from that of initial states.
POOL_SALT = 0x5EED


class LanguageFlockingEnv(EnvBase):
    """Fleets of robots flying a schedule of language commands.

    Keyword Args:
        config: physical and communication parameters (:class:`EnvConfig`).
        schedule: the commands and when each starts (:class:`CommandSchedule`), shared by
            every fleet, or one schedule per fleet (all with the same start times);
            :meth:`set_schedule` replaces it between episodes.

    Observation (per robot, under ``"agents"``): ``observation`` ``[v_i, mu_Ni, v_e]``
    from neighbours within ``r_c`` only; ``position`` and ``velocity`` (the policy may use
    only relative geometry); ``target_heading`` / ``target_speed`` (the ground truth the
    expert tracks) and ``prompt_index`` (which corpus prompt each robot was given). The
    root ``time`` is the simulation time of the state in seconds.

    Action: ``("agents", "action")``, accelerations ``[B, N, 2]`` norm-clipped to ``a_max``.

    Examples:
        >>> from compass_rl.config import Command, CommandSchedule, EnvConfig
        >>> env = LanguageFlockingEnv(
        ...     config=EnvConfig(n_agents=8, batch_size=2, max_steps=10),
        ...     schedule=CommandSchedule.constant(Command.from_text("go east")))
        >>> env.rollout(5)["next", "agents", "position"].shape
        torch.Size([2, 5, 8, 2])
    """

    batch_locked = True

    def __init__(self, *, config: EnvConfig, schedule):
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        super().__init__(device=config.device, batch_size=torch.Size([config.batch_size]))
        self.config = config
        B, N = config.batch_size, config.n_agents
        self.set_schedule(schedule)
        self._pool: tuple[CommandSchedule, ...] | None = None
        self._episode = torch.zeros(B, dtype=torch.long)
        self._steps = torch.zeros(B, dtype=torch.long, device=self.device)
        self._pos = torch.zeros(B, N, 2, device=self.device)
        self._vel = torch.zeros(B, N, 2, device=self.device)
        self._seed = config.seed
        self._make_specs()

    @property
    def n_agents(self) -> int:
        """Robots per fleet."""
        return self.config.n_agents

    @property
    def group_map(self) -> dict[str, list[str]]:
        """TorchRL's multi-agent group map, as ``VmasEnv`` and BenchMARL read it: one group,
        ``"agents"``, holding ``agent_0 ... agent_{N-1}`` (stacked along the group's dim)."""
        return {keys.AGENTS: [f"agent_{i}" for i in range(self.config.n_agents)]}

    def _make_specs(self) -> None:
        B, N, dev = self.config.batch_size, self.config.n_agents, self.device
        agents = Composite(
            observation=Unbounded((B, N, OBS_DIM), device=dev),
            position=Unbounded((B, N, 2), device=dev),
            velocity=Unbounded((B, N, 2), device=dev),
            target_heading=Unbounded((B, N, 1), device=dev),
            target_speed=Unbounded((B, N, 1), device=dev),
            prompt_index=Unbounded((B, N), dtype=torch.long, device=dev),
            shape=(B, N), device=dev)
        self.observation_spec = Composite(
            agents=agents, time=Unbounded((B, 1), device=dev), shape=(B,), device=dev)
        a = self.config.a_max
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-a, a, (B, N, 2), device=dev), shape=(B, N),
                             device=dev), shape=(B,), device=dev)
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, N, 1), device=dev), shape=(B, N),
                             device=dev), shape=(B,), device=dev)
        flag = Categorical(2, (B, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=(B,), device=dev)

    def set_schedule(self, schedule) -> None:
        """Replace the commands: one :class:`CommandSchedule` for every fleet, or one per
        fleet (a sequence of ``batch_size`` schedules with the same start times). Takes
        effect at once; the time of each fleet runs on."""
        B = self.config.batch_size
        per_fleet = (list(schedule) if isinstance(schedule, (list, tuple)) else [schedule] * B)
        if len(per_fleet) != B or not all(isinstance(s, CommandSchedule) for s in per_fleet):
            raise TypeError(f"schedule must be a CommandSchedule or {B} of them (one per fleet)")
        if any(s.starts != per_fleet[0].starts for s in per_fleet):
            raise ValueError("per-fleet schedules must share their start times: "
                             f"got {sorted({s.starts for s in per_fleet})}")
        self.schedule = schedule
        self._per_fleet = per_fleet
        self._tables = self._command_tables(per_fleet, self.config.n_agents)

    def set_command_pool(self, pool) -> None:
        """Draw each fleet's schedule anew at every reset from ``pool`` (a sequence of
        :class:`CommandSchedule` with the same start times), or stop drawing (``None``).

        The draw of fleet ``b`` in its ``e``-th episode is seeded by ``(seed, b, e)`` like its
        initial state, so a fleet flies the same commands whatever process or batch it runs
        in: this is how collectors that only call ``reset`` / ``step`` (torchrl's
        multi-process collectors) train on many prompts.
        """
        if pool is None:
            self._pool = None
            return
        pool = tuple(pool)
        if not pool or not all(isinstance(s, CommandSchedule) for s in pool):
            raise TypeError("the command pool must be a non-empty sequence of CommandSchedule")
        if any(s.starts != pool[0].starts for s in pool):
            raise ValueError("the schedules of a command pool must share their start times")
        self._pool = pool
        self.set_schedule([pool[0]] * self.config.batch_size)  # replaced at the next reset

    def _command_tables(self, schedules: list[CommandSchedule], N: int) -> dict[str, torch.Tensor]:
        """Per-command per-fleet per-robot targets ``[C, B, N]``, indexed by start step."""
        heads, speeds, prompts = [], [], []
        for c in range(len(schedules[0].commands)):
            cmds = [s.commands[c] for s in schedules]
            heads.append(torch.tensor([[cmd.heading_or_zero] * N for cmd in cmds]))
            speeds.append(torch.tensor([[float(cmd.speed)] * N for cmd in cmds]))
            prompts.append(torch.stack([self._prompt_row(cmd.prompt_index, N) for cmd in cmds]))
        starts = torch.tensor([round(s / self.config.dt) for s in schedules[0].starts])
        dev = self.device
        return {"start": starts.to(dev), "heading": torch.stack(heads).to(dev),
                "speed": torch.stack(speeds).to(dev), "prompt": torch.stack(prompts).to(dev)}

    def set_robot_commands(self, heading, speed, prompt_index) -> None:
        """Give every robot its own command, at once and until the next :meth:`set_schedule`
        (a reset keeps it; a command pool draws anew at its next reset).

        Args:
            heading: target heading [deg, North 0, East 90, clockwise] per robot, ``[N]``
                (the same in every fleet) or ``[B, N]``; wrapped into ``[0, 360)``.
            speed: target speed [m/s] per robot (>= 0; 0 is stop), shaped like ``heading``.
            prompt_index: corpus prompt each robot was given (``-1``: none), shaped like
                ``heading``: which program a trained policy reads.

        Raises:
            ValueError: a shape other than ``[N]`` / ``[B, N]``, a non-finite heading or
                speed, or a negative speed.
        """
        B, N = self.config.batch_size, self.config.n_agents
        tables = {}
        for name, key, value, dtype in (("heading", "heading", heading, torch.float32),
                                        ("speed", "speed", speed, torch.float32),
                                        ("prompt_index", "prompt", prompt_index, torch.long)):
            t = torch.as_tensor(value, dtype=dtype)
            if t.shape not in ((N,), (B, N)):
                raise ValueError(f"{name} has shape {tuple(t.shape)}: give one value per robot, "
                                 f"[{N}] or [{B}, {N}]")
            tables[key] = t.expand(B, N).clone()
        for name in ("heading", "speed"):
            if not torch.isfinite(tables[name]).all():
                raise ValueError(f"{name} holds NaN or inf: give finite values")
        if (tables["speed"] < 0).any():
            raise ValueError("speed holds negative values: give speeds >= 0 (m/s)")
        tables["heading"] = tables["heading"] % 360.0
        dev = self.device
        self._tables = {"start": torch.zeros(1, dtype=torch.long, device=dev),
                        **{k: v[None].to(dev) for k, v in tables.items()}}

    @staticmethod
    def _prompt_row(index, N: int) -> torch.Tensor:
        if isinstance(index, int):
            return torch.full((N,), index, dtype=torch.long)
        return torch.tensor(index, dtype=torch.long).repeat(N // len(index) + 1)[:N]

    def _targets(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        idx = torch.searchsorted(self._tables["start"], self._steps, right=True) - 1
        fleet = torch.arange(self.config.batch_size, device=self.device)
        return (self._tables["heading"][idx, fleet].unsqueeze(-1),
                self._tables["speed"][idx, fleet].unsqueeze(-1), self._tables["prompt"][idx, fleet])

    def _observe(self) -> TensorDict:
        cfg = self.config
        heading, speed, prompt = self._targets()
        agents = TensorDict({
            "observation": local_observation(self._pos, self._vel, r_c=cfg.r_c,
                                             sparse=cfg.use_sparse),
            "position": self._pos.clone(), "velocity": self._vel.clone(),
            "target_heading": heading, "target_speed": speed, "prompt_index": prompt,
        }, batch_size=(cfg.batch_size, cfg.n_agents), device=self.device)
        time = (self._steps.float() * cfg.dt).unsqueeze(-1)
        return TensorDict({keys.AGENTS: agents, keys.TIME: time},
                          batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        cfg = self.config
        B = cfg.batch_size
        mask = None if tensordict is None else tensordict.get("_reset", None)
        fleets = range(B) if mask is None else mask.reshape(B).nonzero().flatten().tolist()
        if self._pool is not None:
            per_fleet = list(self._per_fleet)
            for b in fleets:
                draw = fleet_generator(self._seed + POOL_SALT, b, int(self._episode[b]))
                per_fleet[b] = self._pool[int(torch.randint(len(self._pool), (1,), generator=draw))]
            self.set_schedule(per_fleet)
        for b in fleets:
            gen = fleet_generator(self._seed, b, int(self._episode[b]))
            self._episode[b] += 1
            pos, vel = sample_initial_state(n_agents=cfg.n_agents, density=cfg.density,
                                            init_speed=cfg.init_speed, generator=gen)
            self._pos[b] = pos.to(self.device)
            self._vel[b] = vel.to(self.device)
            self._steps[b] = 0
        out = self._observe()
        false = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        u = tensordict.get(keys.ACTION)
        bad = ~torch.isfinite(u).all(dim=-1)
        if bad.any():
            where = bad.nonzero().tolist()[:8]
            raise ValueError(f"non-finite action for (fleet, robot) {where}: the policy must "
                             "output finite accelerations")
        u = clip_norm(u.to(self._vel.dtype), cfg.a_max)
        self._pos, self._vel = integrate(self._pos, self._vel, u, cfg.dt)
        self._steps = self._steps + 1
        out = self._observe()
        target = heading_to_velocity(out[keys.TARGET_HEADING].squeeze(-1),
                                     out[keys.TARGET_SPEED].squeeze(-1))
        out.set(keys.REWARD, tracking_reward(self._vel, target))
        truncated = torch.zeros(cfg.batch_size, 1, dtype=torch.bool, device=self.device)
        if cfg.max_steps is not None:
            truncated = (self._steps >= cfg.max_steps).unsqueeze(-1)
        out.update({"done": truncated.clone(), "terminated": torch.zeros_like(truncated),
                    "truncated": truncated})
        return out

    def _set_seed(self, seed: int | None) -> None:
        """Reseed: the next reset of fleet ``b`` draws episode 0 of ``(seed, b)``."""
        self._seed = 0 if seed is None else int(seed)
        self._episode.zero_()
