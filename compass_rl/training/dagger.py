"""DAgger collection: β-mixtures of expert and learner, every visited state relabelled.

Each round flies a batch of fleets, each under its own training prompt, for one episode.
At every control step each robot executes the expert's action with probability β and the
learner's otherwise; the expert labels every visited state (``("agents",
"expert_action")``), and the fleet-steps are appended to a torchrl replay buffer
(``LazyMemmapStorage``) with a trajectory id per (round, fleet), so the TBPTT sampler cuts
slices inside one episode of one fleet.

β starts at 1 and is multiplied by ``decay`` after a validation only while the learner
"keeps up" on a fixed validation set: flown alone, its median settled heading error is at
most ``keep_up_heading_deg`` and it keeps one fragment. Lowering β before the learner
tracks velocity fills the buffer with broken-up, off-distribution states.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyMemmapStorage, RandomSampler, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from compass_rl import keys
from compass_rl.config import CommandSchedule, EnvConfig, command_for
from compass_rl.language.corpus import Prompt
from compass_rl.modules.policy import REC_FEEDBACK, REC_Z, CompassPolicy
from compass_rl.precision import reuse_weight_casts
from compass_rl.envs import make_env

TRAJ_ID = "traj_id"


@dataclass(frozen=True)
class BetaConfig:
    """The β schedule.

    Attributes:
        start: β of the first round (1: the expert flies).
        decay: factor applied after a validation the learner passes.
        keep_up_heading_deg: median settled heading error the learner must reach alone.
        keep_up_fragments: fragments it may have at most (median over validation flights).
    """

    start: float = 1.0
    decay: float = 0.5
    keep_up_heading_deg: float = 10.0
    keep_up_fragments: int = 16

    def __post_init__(self):
        if not (0 <= self.start <= 1 and 0 < self.decay <= 1):
            raise ValueError(f"dagger: need 0 <= start <= 1 and 0 < decay <= 1, got "
                             f"start={self.start}, decay={self.decay}")


class BetaSchedule:
    """β, lowered only while validation says the learner keeps up."""

    def __init__(self, config: BetaConfig):
        self.config = config
        self.beta = config.start

    def update(self, validation: dict) -> bool:
        """Lower β if ``validation`` (median heading error, fragments) passes; True if so."""
        c = self.config
        ok = (validation["heading_error_deg"] is not None
              and validation["heading_error_deg"] <= c.keep_up_heading_deg
              and validation["fragments"] <= c.keep_up_fragments)
        if ok:
            self.beta = self.beta * c.decay
        return ok

    def state_dict(self) -> dict:
        return {"beta": self.beta}

    def load_state_dict(self, state: dict) -> None:
        self.beta = float(state["beta"])


def make_buffer(*, capacity: int, slice_steps: int, batch_slices: int, scratch_dir,
                ) -> TensorDictReplayBuffer:
    """A memory-mapped buffer of fleet-steps sampled as single-episode slices
    (``slice_steps=1``: independent fleet-steps, for a policy without recurrence)."""
    if slice_steps < 1 or batch_slices < 1:
        raise ValueError(f"slice_steps={slice_steps} and batch_slices={batch_slices} must both "
                         "be >= 1")
    sampler = (RandomSampler() if slice_steps == 1 else
               SliceSampler(slice_len=slice_steps, traj_key=TRAJ_ID, strict_length=True))
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(capacity, scratch_dir=scratch_dir), sampler=sampler,
        batch_size=slice_steps * batch_slices)


class DAggerMixture(TensorDictModuleBase):
    """The DAgger behaviour policy as one TensorDict module: the learner acts, the expert
    labels the state (``("agents", "expert_action")``), and each robot executes the expert's
    action with probability β. A torchrl collector runs it like any policy; β is a buffer,
    so ``update_policy_weights_()`` carries it to collector workers with the weights.

    Args:
        learner: the policy being trained.
        expert: the relabelling expert (it writes ``keys.EXPERT_ACTION``).
        generator: draws the mixing; ``None`` uses the process's global RNG (collector
            workers, seeded by the collector).
    """

    def __init__(self, *, learner: CompassPolicy, expert, generator: torch.Generator | None = None):
        super().__init__()
        self.learner, self.expert, self.generator = learner, expert, generator
        self.register_buffer("beta", torch.ones(()))
        self.in_keys = list(dict.fromkeys([*learner.in_keys, *expert.in_keys]))
        self.out_keys = list(dict.fromkeys([*learner.out_keys, keys.EXPERT_ACTION]))

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.learner(td)
        learner_action = td.get(keys.ACTION)
        td = self.expert(td)
        expert_action = td.get(keys.EXPERT_ACTION)
        use_expert = torch.rand(*learner_action.shape[:-1], 1, generator=self.generator,
                                device=learner_action.device) < self.beta
        td.set(keys.ACTION, torch.where(use_expert, expert_action, learner_action))
        return td


def _check_round(prompts: list[Prompt], episode_steps: int) -> None:
    if not prompts:
        raise ValueError("no training prompts: select classes with prompts in the train split")
    if episode_steps < 1:
        raise ValueError(f"episode_steps={episode_steps} is invalid: it must be >= 1")


def _feedback_dtype(learner: CompassPolicy) -> torch.dtype:
    """The dtype feedback tokens are stored in: the LM's (a bf16 LM reads f in bf16, so
    storing more is memory without information)."""
    return learner.reasoner.engine.dtype if learner.reasoner is not None else torch.float32


def _records(td: TensorDictBase, traj: torch.Tensor, store_feedback: bool,
             feedback_dtype: torch.dtype = torch.float32, store_z: bool = False) -> TensorDict:
    """What the buffer keeps of fleet-steps ``td`` (any leading batch shape ``S``)."""
    names = ["observation", "position", "velocity", "target_heading", "target_speed",
             "prompt_index", "expert_action"]
    agents = {k: td.get((keys.AGENTS, k)) for k in names}
    if store_feedback:
        agents["feedback"] = td.get(REC_FEEDBACK).to(feedback_dtype)
    if store_z:  # the z each robot flew this step with, in the LM's dtype
        agents["z"] = td.get(REC_Z).to(feedback_dtype)
    S = td.get(keys.POSITION).shape[:-2]
    N = td.get(keys.POSITION).shape[-2]
    return TensorDict({keys.AGENTS: TensorDict(agents, batch_size=[*S, N]),
                       keys.TIME: td.get(keys.TIME), TRAJ_ID: traj.expand(S).clone()},
                      batch_size=S)


class DAggerCollector:
    """Fly β-mixtures, relabel with the expert, extend the buffer (in this process).

    Args:
        env: a :class:`~compass_rl.envs.LanguageFlockingEnv` (its batch = fleets per round).
        learner: the policy being trained.
        expert: the centralised expert writing ``("agents", "expert_action")``.
        buffer: where fleet-steps go (see :func:`make_buffer`).
        prompts: the training prompts; each fleet draws one per round.
        commands: the schedule each prompt is flown with, in the order of ``prompts``
            (default: each prompt alone).
        episode_steps: control steps per episode (paper: 10 s = 100).
        store_feedback: also store the feedback token of every step (the loop stage's TBPTT
            restarts from it at a slice start), in the LM's dtype.
        store_z: also store every robot's z of every step, in the LM's dtype (what
            ``loss.replay_z`` trains on).
    """

    def __init__(self, *, env, learner: CompassPolicy, expert, buffer, prompts: list[Prompt],
                 episode_steps: int, store_feedback: bool, store_z: bool = False,
                 commands: list[CommandSchedule] | None = None):
        _check_round(prompts, episode_steps)
        self.env, self.buffer, self.store_z = env, buffer, store_z
        self.commands = _check_commands(prompts, commands)
        self.mixture = DAggerMixture(learner=learner, expert=expert)
        self.prompts, self.episode_steps, self.store_feedback = prompts, episode_steps, store_feedback
        self.feedback_dtype = _feedback_dtype(learner)
        self.next_traj = 0

    @torch.no_grad()
    def collect(self, *, beta: float, generator: torch.Generator, progress: bool = False) -> dict:
        """One round: every fleet flies one episode; returns counts and the learner's share."""
        env = self.env
        B = env.batch_size[0]
        picks = torch.randint(len(self.prompts), (B,), generator=generator).tolist()
        env.set_schedule([self.commands[i] for i in picks])
        env.set_seed(int(torch.randint(2 ** 31 - 1, (1,), generator=generator)))
        self.mixture.beta.fill_(beta)
        self.mixture.generator = generator
        td = env.reset()
        traj = torch.arange(self.next_traj, self.next_traj + B)
        self.next_traj += B
        records, learner_share = [], 0.0
        with reuse_weight_casts():
            for _ in tqdm(range(self.episode_steps), desc="collect", unit="step",
                          disable=not progress, leave=False):
                td = self.mixture(td)
                learner_share += float((td.get(keys.ACTION) != td.get(keys.EXPERT_ACTION))
                                       .any(-1).float().mean())
                records.append(_records(td, traj, self.store_feedback, self.feedback_dtype,
                                        self.store_z))
                td = step_mdp(env.step(td), keep_other=True)
        batch = torch.stack(records, dim=1).reshape(-1)  # [B * T], fleet-major
        self.buffer.extend(batch)
        return {"fleet_steps": batch.shape[0], "learner_share": learner_share / self.episode_steps,
                "prompts": [self.prompts[i].text for i in picks]}


def make_pool_env(*, config: EnvConfig, commands: list[CommandSchedule]):
    """A training env whose fleets draw one of ``commands`` (a training prompt's schedule) at
    every reset and truncate after ``config.max_steps`` (what a collector worker runs;
    picklable through ``partial``)."""
    env = make_env(config=config, schedule=commands[0])
    env.set_command_pool(commands)
    return env


def _check_commands(prompts: list[Prompt],
                    commands: list[CommandSchedule] | None) -> list[CommandSchedule]:
    if commands is None:
        return [command_for(p) for p in prompts]
    if len(commands) != len(prompts):
        raise ValueError(f"{len(commands)} commands for {len(prompts)} prompts: give one "
                         "schedule per prompt")
    return list(commands)


class MultiProcessDAggerCollector:
    """The same DAgger rounds through torchrl's :class:`~torchrl.collectors.MultiSyncCollector`:
    ``workers`` processes, each with its own env of ``config.batch_size`` fleets and a copy of
    the :class:`DAggerMixture`, whose weights and β are synchronised before every round.

    A round is one episode of every fleet of every worker (``frames_per_batch`` = workers ×
    fleets × episode steps and the envs truncate at the episode length, so batches hold
    whole episodes). Fleets draw their prompts at reset (:meth:`set_command_pool`) and
    workers are seeded ``seed + w``, so the data do not depend on process timing; the
    mixing draws come from each worker's global RNG, so resuming continues the run but is
    not bit-identical to an uninterrupted one (the in-process :class:`DAggerCollector` is).

    Args:
        config: the env config of one worker (``max_steps`` is set to ``episode_steps``).
        workers: collector processes (>= 1).
        learner, expert, buffer, prompts, episode_steps, store_feedback, store_z, commands:
            as :class:`DAggerCollector`.
        seed: seeds the workers' envs and RNGs.
    """

    def __init__(self, *, config: EnvConfig, workers: int, learner: CompassPolicy, expert,
                 buffer, prompts: list[Prompt], episode_steps: int, store_feedback: bool,
                 store_z: bool = False, seed: int = 0,
                 commands: list[CommandSchedule] | None = None):
        from torchrl.collectors import MultiSyncCollector
        from torchrl.weight_update import SharedMemWeightSyncScheme

        if workers < 1:
            raise ValueError(f"workers={workers} is invalid: use >= 1 (0 is the in-process "
                             "DAggerCollector)")
        _check_round(prompts, episode_steps)
        config = dataclasses.replace(config, max_steps=episode_steps)
        self.buffer, self.prompts, self.store_feedback = buffer, prompts, store_feedback
        self.store_z = store_z
        self.feedback_dtype = _feedback_dtype(learner)
        self.episode_steps, self.workers = episode_steps, workers
        self.mixture = DAggerMixture(learner=learner, expert=expert)
        self.collector = MultiSyncCollector(
            [functools.partial(make_pool_env, config=config,
                               commands=_check_commands(prompts, commands))] * workers,
            policy=self.mixture, frames_per_batch=workers * config.batch_size * episode_steps,
            total_frames=-1, cat_results="stack", auto_register_policy_transforms=False,
            # workers hold their own copy of the weights and β, refreshed by
            # update_policy_weights_() before every round: no optimiser step reaches a round
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
        self.collector.set_seed(seed)
        self._batches = iter(self.collector)
        self.next_traj = 0

    @torch.no_grad()
    def collect(self, *, beta: float, generator: torch.Generator | None = None,
                progress: bool = False) -> dict:
        """One round on every worker (``generator`` is unused: workers draw their own)."""
        self.mixture.beta.fill_(beta)
        self.collector.update_policy_weights_()
        batch = next(self._batches)
        batch = batch.reshape(-1, batch.shape[-1])  # [fleets of all workers, T]
        F = batch.shape[0]
        traj = torch.arange(self.next_traj, self.next_traj + F)[:, None]
        self.next_traj += F
        learner_share = float((batch.get(keys.ACTION) != batch.get(keys.EXPERT_ACTION))
                              .any(-1).float().mean())
        records = _records(batch, traj, self.store_feedback, self.feedback_dtype,
                           self.store_z).reshape(-1)  # fleet-major
        self.buffer.extend(records)
        text = {p.index: p.text for p in self.prompts}
        prompts = [text[i] for i in batch.get(keys.PROMPT_INDEX)[:, 0, 0].tolist()]
        return {"fleet_steps": records.shape[0], "learner_share": learner_share,
                "prompts": prompts}

    def shutdown(self) -> None:
        """Stop the worker processes."""
        self.collector.shutdown()
