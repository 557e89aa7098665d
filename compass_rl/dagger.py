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

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from compass_rl import keys
from compass_rl.config import Command, CommandSchedule
from compass_rl.corpus import Prompt
from compass_rl.policy import REC_FEEDBACK, CompassPolicy

TRAJ_ID = "traj_id"


@dataclass(frozen=True)
class BetaConfig:
    """The β schedule.

    Attributes:
        start: β of the first round (1: the expert flies).
        decay: factor applied after a validation the learner passes.
        minimum: β never goes below this.
        keep_up_heading_deg: median settled heading error the learner must reach alone.
        keep_up_fragments: fragments it may have at most (median over validation flights).
    """

    start: float = 1.0
    decay: float = 0.7
    minimum: float = 0.0
    keep_up_heading_deg: float = 10.0
    keep_up_fragments: int = 4

    def __post_init__(self):
        if not (0 <= self.minimum <= self.start <= 1 and 0 < self.decay <= 1):
            raise ValueError(f"beta: need 0 <= minimum <= start <= 1 and 0 < decay <= 1, got "
                             f"start={self.start}, decay={self.decay}, minimum={self.minimum}")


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
            self.beta = max(c.minimum, self.beta * c.decay)
        return ok

    def state_dict(self) -> dict:
        return {"beta": self.beta}

    def load_state_dict(self, state: dict) -> None:
        self.beta = float(state["beta"])


def make_buffer(*, capacity: int, slice_steps: int, batch_slices: int, scratch_dir,
                ) -> TensorDictReplayBuffer:
    """A memory-mapped buffer of fleet-steps sampled as single-episode slices."""
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(capacity, scratch_dir=scratch_dir),
        sampler=SliceSampler(slice_len=slice_steps, traj_key=TRAJ_ID, strict_length=True),
        batch_size=slice_steps * batch_slices)


def command_for(prompt: Prompt) -> CommandSchedule:
    """The env schedule that commands ``prompt`` with its ground truth."""
    return CommandSchedule.constant(Command(text=prompt.text, heading=prompt.heading,
                                            speed=prompt.speed, prompt_index=prompt.index))


class DAggerCollector:
    """Fly β-mixtures, relabel with the expert, extend the buffer.

    Args:
        env: a :class:`~compass_rl.envs.LanguageFlockingEnv` (its batch = fleets per round).
        learner: the policy being trained.
        expert: the centralised expert writing ``("agents", "expert_action")``.
        buffer: where fleet-steps go (see :func:`make_buffer`).
        prompts: the training prompts; each fleet draws one per round.
        episode_steps: control steps per episode (paper: 10 s = 100).
        store_feedback: also store the feedback token of every step (the loop stage's TBPTT
            restarts from it at a slice start).
    """

    def __init__(self, *, env, learner: CompassPolicy, expert, buffer, prompts: list[Prompt],
                 episode_steps: int, store_feedback: bool):
        if not prompts:
            raise ValueError("no training prompts: select classes with prompts in the train split")
        if episode_steps < 1:
            raise ValueError(f"episode_steps={episode_steps} is invalid: it must be >= 1")
        self.env, self.learner, self.expert, self.buffer = env, learner, expert, buffer
        self.prompts, self.episode_steps, self.store_feedback = prompts, episode_steps, store_feedback
        self.next_traj = 0

    @torch.no_grad()
    def collect(self, *, beta: float, generator: torch.Generator, progress: bool = False) -> dict:
        """One round: every fleet flies one episode; returns counts and the learner's share."""
        env = self.env
        B, N = env.batch_size[0], env.n_agents
        picks = torch.randint(len(self.prompts), (B,), generator=generator).tolist()
        env.set_schedule([command_for(self.prompts[i]) for i in picks])
        env.set_seed(int(torch.randint(2 ** 31 - 1, (1,), generator=generator)))
        td = env.reset()
        traj = torch.arange(self.next_traj, self.next_traj + B)
        self.next_traj += B
        records, learner_share = [], 0.0
        for _ in tqdm(range(self.episode_steps), desc="collect", unit="step", disable=not progress,
                      leave=False):
            td = self.learner(td)
            learner_action = td.get(keys.ACTION)
            td = self.expert(td)
            expert_action = td.get(keys.EXPERT_ACTION)
            use_expert = torch.rand(B, N, 1, generator=generator) < beta
            td.set(keys.ACTION, torch.where(use_expert, expert_action, learner_action))
            learner_share += float((~use_expert).float().mean())
            records.append(self._record(td, traj))
            td = step_mdp(env.step(td), keep_other=True)
        batch = torch.stack(records, dim=1).reshape(-1)  # [B * T], fleet-major
        self.buffer.extend(batch)
        return {"fleet_steps": batch.shape[0], "learner_share": learner_share / self.episode_steps,
                "prompts": [self.prompts[i].text for i in picks]}

    def _record(self, td, traj) -> TensorDict:
        agents = {k: td.get((keys.AGENTS, k)) for k in
                  ("observation", "position", "velocity", "target_heading", "target_speed",
                   "prompt_index", "expert_action")}
        if self.store_feedback:
            agents["feedback"] = td.get(REC_FEEDBACK)
        B, N = td.get(keys.POSITION).shape[:2]
        return TensorDict({keys.AGENTS: TensorDict(agents, batch_size=[B, N]),
                           keys.TIME: td.get(keys.TIME), TRAJ_ID: traj.clone()}, batch_size=[B])
