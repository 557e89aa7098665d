"""CompassPolicy: the whole controller — reasoning at 1 Hz, a backbone at 10 Hz.

Three context sources, the stages of training:

* ``oracle``: the backbone reads the true command ``[v̂ / 5, ŝ / 5]`` (east, north, speed)
  instead of z: the upper bound of the language channel, and the diagnostic that separates
  flocking errors from language errors.
* ``language``: z from the :class:`~compass_rl.modules.LMReasoner` with the feedback token
  held at rest (ψ's ``rest`` token; 0 without one).
* ``loop``: the full COMPASS loop, ``f = rest + ψ(π)`` refreshed at every reasoning step from the
  latest π, ``z = φ_{1:ℓ}(P ‖ T ‖ f ‖ g)``.

The recurrent state lives in the tensordict under the root group ``"recurrent"`` (z, the f
that produced it, and the last π) so that rollouts and the TBPTT trainer carry it
explicitly; a step without it (the first of an episode) starts from f = rest.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from compass_rl import keys
from compass_rl.config import CONTEXTS
from compass_rl.modules.ablations import NeighbourText
from compass_rl.modules.backbone import Backbone
from compass_rl.modules.feedback import FeedbackAdapter
from compass_rl.modules.gate import (REC_GATE_PENDING, REC_GATE_PROMPT, REC_HELD, ConfidenceStep,
                                     GateStep, check_min_confidence)
from compass_rl.modules.reader import ORACLE_DIM, CommandReader, oracle_context
from compass_rl.modules.reasoner import LMReasoner

STAGES = ("oracle", "language", "loop")
#: Recurrent state carried between control steps.
REC_Z = (keys.RECURRENT, "z")
REC_FEEDBACK = (keys.RECURRENT, "feedback")
REC_PI = (keys.RECURRENT, "pi")
#: f of a slice's first step, stored in the rollout (TBPTT's truncation; absent in rollouts).
REC_START = (keys.RECURRENT, "start_feedback")
#: ``[B]`` whether each fleet reasons at this control step (written by :class:`FeedbackStep`).
REASONING = "reasoning_step"
#: The parts of a CompassPolicy its pipeline is built from.
PARTS = ("backbone", "reasoner", "feedback", "programs", "reader", "describer", "min_confidence")
#: The gate's recurrent state (:class:`~compass_rl.modules.gate.GateStep`).
GATE_STATE = (REC_GATE_PROMPT, REC_GATE_PENDING, REC_HELD)
class ProgramTable(nn.Module):
    """Which prefix-cache row each robot reads: the j-th robot of a fleet (in robot order)
    to read corpus prompt p reads row ``j mod K_p`` of p, one of its traces (each robot its
    own trace where enough exist). With one prompt per fleet, robot i reads row ``i mod
    K_p``; where robots of one fleet read several prompts (mixed phrasings, live
    sub-fleets), each prompt's robots still cycle through all of its rows.

    Args:
        rows: ``{corpus prompt index: [prefix rows of its traces]}``; key ``-1`` holds the
            traces of a command that is not in the corpus (free text flown by ``fly.py``).
    """

    def __init__(self, rows: dict[int, list[int]]):
        super().__init__()
        if not rows or any(len(r) == 0 for r in rows.values()):
            raise ValueError("the program table needs at least one trace per prompt")
        # One row per corpus index, plus a last row for key -1 (index -1 reads it).
        size = max(max(rows), -1) + 2
        rows = {(k if k >= 0 else size - 1): v for k, v in rows.items()}
        width = max(len(r) for r in rows.values())
        table = torch.full((size, width), -1, dtype=torch.long)
        count = torch.zeros(size, dtype=torch.long)
        for p, r in rows.items():
            table[p, : len(r)] = torch.tensor(r)
            count[p] = len(r)
        self.register_buffer("table", table, persistent=False)
        self.register_buffer("count", count, persistent=False)

    def rows(self) -> dict[int, list[int]]:
        """The ``{prompt index: program rows}`` the table was built from."""
        last = self.table.shape[0] - 1
        return {(-1 if p == last else p): self.table[p, :int(n)].tolist()
                for p, n in enumerate(self.count.tolist()) if n}

    def lookup(self, prompt_index: torch.Tensor) -> torch.Tensor:
        """``[*, N]`` corpus indices -> ``[*, N]`` prefix rows."""
        p = prompt_index.long()
        p = torch.where(p == -1, self.table.shape[0] - 1, p)
        known = (p >= 0) & (p < self.table.shape[0])
        known &= self.count[p.clamp(0, self.table.shape[0] - 1)] > 0
        if not known.all():
            missing = sorted(set(p[~known].tolist()))[:5]
            raise KeyError(f"corpus prompts {missing} have no thinking traces loaded: generate "
                           "them (recipes/generate_traces.py) or add them to the program table")
        if self.table.shape[1] == 1:  # one row per prompt (no traces): nothing to rank
            return self.table[p, 0]
        return self.table[p, _rank_within_prompt(p) % self.count[p]]


def _rank_within_prompt(prompt: torch.Tensor) -> torch.Tensor:
    """``[*, N]`` -> ``[*, N]``: how many robots before robot i (along the last dim) read
    the same prompt, e.g. ``[4, 7, 4, 4, 7] -> [0, 0, 1, 2, 1]``."""
    flat = prompt.reshape(-1, prompt.shape[-1])
    ordered, order = flat.sort(dim=-1, stable=True)
    pos = torch.arange(flat.shape[-1], device=flat.device).expand_as(flat)
    start = torch.ones_like(ordered, dtype=torch.bool)
    start[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    first = torch.where(start, pos, torch.zeros_like(pos)).cummax(dim=-1).values
    rank = torch.empty_like(pos).scatter_(-1, order, pos - first)
    return rank.reshape(prompt.shape)


class CompassPolicy(TensorDictModuleBase):
    """Context (oracle command or reasoning state) -> backbone -> acceleration.

    A control step is :attr:`pipeline`, a ``TensorDictSequential`` over documented keys:

    ============== ===================================== ====================================
    step           reads                                 writes
    ============== ===================================== ====================================
    FeedbackStep   position, time, recurrent z / f / π   ``("agents", "feedback")``, reasoning
    ReasonStep     feedback, prompt index, held z        ``("agents", "z")``
    ContextStep    z (or the target heading and speed)   ``("agents", "context")``
    backbone       context, observation, position        ``("agents", "pi")``, action
    CarryState     z, feedback, π                        ``("recurrent", "z" / "feedback" / "pi")``
    ============== ===================================== ====================================

    Rollouts call the policy; the TBPTT loss (:class:`~compass_rl.training.tbptt.SliceLoss`) runs the
    same pipeline over stored slices. Swapping a part (``policy.backbone = ...``,
    ``policy.feedback = ...``) swaps it in the pipeline.

    Args:
        backbone: any registered backbone, built with ``context_dim`` = 3 (oracle) or the
            engine's ``hidden_size``.
        stage: ``oracle``, ``language`` or ``loop``.
        reasoner: the LMReasoner (``language`` / ``loop``); its prefix cache must hold the
            programs the ``programs`` table points at.
        feedback: ψ (``loop``; optional otherwise, so a language-stage checkpoint can be
            continued in the loop stage).
        programs: the :class:`ProgramTable` (``language`` / ``loop``).
        reader: a :class:`CommandReader`, the auxiliary head regressing the commanded
            velocity from z (trained by :class:`~compass_rl.training.tbptt.SliceLoss` when its
            ``aux_weight`` > 0).
        context: how z enters the backbone. ``latent`` (the paper): z itself, into the
            backbone's input MLP (``context_dim = d_LM``). ``command``: the reader's
            estimate of the command, into a backbone of the oracle's shape
            (``context_dim = 3``), so an oracle-trained backbone is reused whole and
            language errors stay apart from flocking errors.
        reason_every: control steps per reasoning step (10 = 1 Hz at dt = 0.1 s).
        dt: control period (s), to tell reasoning steps from the state's time.
        describer: the language-only ablation's
            :class:`~compass_rl.modules.NeighbourText`: at every reasoning step each
            robot's program is its neighbourhood as text + its command, encoded afresh
            (``language`` stage, ``latent`` context; the program table is not read).
        min_confidence: hold the robots whose command is read with a confidence below it
            (:class:`~compass_rl.modules.gate.GateStep`; 0: never). Flights set it; training
            leaves it at 0.
    """

    def __init__(self, *, backbone: Backbone, stage: str, reasoner: LMReasoner | None = None,
                 feedback: FeedbackAdapter | None = None, programs: ProgramTable | None = None,
                 reader: CommandReader | None = None, context: str = "latent",
                 reason_every: int = 10, dt: float = 0.1, describer: NeighbourText | None = None,
                 min_confidence: float = 0.0):
        super().__init__()
        if stage not in STAGES:
            raise ValueError(f"stage={stage!r} is unknown: choose one of {STAGES}")
        if reason_every < 1:
            raise ValueError(f"reason_every={reason_every} is invalid: it must be >= 1")
        if stage != "oracle" and (reasoner is None or (programs is None and describer is None)):
            raise ValueError(f"stage={stage!r} needs a reasoner and a program table")
        if stage == "loop" and feedback is None:
            raise ValueError("stage='loop' needs a FeedbackAdapter (psi)")
        if context not in CONTEXTS:
            raise ValueError(f"context={context!r} is unknown: choose one of {CONTEXTS}")
        if context == "command" and stage != "oracle" and reader is None:
            raise ValueError("context='command' needs a CommandReader (reader=...)")
        if describer is not None and (stage != "language" or context != "latent"):
            raise ValueError(f"the language-only ablation (describer=...) flies stage "
                             f"'language' with context 'latent', got {stage!r} / {context!r}")
        want = (ORACLE_DIM if stage == "oracle" or context == "command"
                else reasoner.embedding_dim)
        if backbone.context_dim != want:
            raise ValueError(f"the backbone was built for context_dim={backbone.context_dim}; "
                             f"stage {stage!r} feeds it {want} (build it with context_dim={want})")
        if context == "command" and backbone.in_keys[0] == keys.Z:
            raise ValueError("context='command' feeds the backbone the reader's estimate, not z: "
                             "build the backbone with context_key=keys.CONTEXT (the default)")
        self.stage, self.reason_every, self.dt = stage, reason_every, float(dt)
        self.backbone, self.reasoner, self.feedback, self.programs = (backbone, reasoner,
                                                                      feedback, programs)
        self.reader, self.context_mode, self.describer = reader, context, describer
        self.min_confidence = check_min_confidence(min_confidence)
        self.in_keys = [keys.OBSERVATION, keys.POSITION, keys.TARGET_HEADING, keys.TARGET_SPEED,
                        keys.PROMPT_INDEX, keys.TIME]
        self.out_keys = [keys.ACTION, REC_Z, REC_FEEDBACK, REC_PI, keys.CONFIDENCE, keys.HELD,
                         *GATE_STATE]

    def set_compute_dtype(self, dtype: torch.dtype) -> "CompassPolicy":
        """Run the backbone, the reader and ψ under autocast to ``dtype`` (their weights
        stay float32; the LM's dtype is the engine's, ``engine.dtype``)."""
        for part in (self.backbone, self.reader, self.feedback):
            if part is not None:
                part.compute_dtype = dtype
        return self

    def is_reasoning_step(self, time: torch.Tensor) -> torch.Tensor:
        """``[B]`` whether the state at ``time`` (s) starts a reasoning period."""
        return torch.round(time.reshape(-1) / self.dt).long() % self.reason_every == 0

    def is_episode_start(self, time: torch.Tensor) -> torch.Tensor:
        """``[B]`` whether the state at ``time`` (s) is the first of an episode."""
        return torch.round(time.reshape(-1) / self.dt).long() == 0

    def rest_feedback(self, like: torch.Tensor, shape) -> torch.Tensor:
        """``[*shape, d_LM]`` feedback of robots that have none (an episode's first step, the
        language stage): ψ's rest token (see :class:`FeedbackAdapter`), or 0 without ψ."""
        return self.rest_token.to(like.dtype).expand(*shape, self.reasoner.embedding_dim).clone()

    @property
    def rest_token(self) -> torch.Tensor:
        """``[d_LM]`` f at rest: ψ's rest token, or 0 without ψ."""
        if self.feedback is None:
            return torch.zeros(self.reasoner.embedding_dim, device=self.reasoner.engine.device)
        return self.feedback.rest

    def z_at_rest(self, rows: torch.Tensor) -> torch.Tensor:
        """z of robots reading programs ``rows`` with f at rest (the language stage)."""
        return self.reasoner.step_at_rest(self.rest_token, rows)

    @property
    def z_changes(self) -> bool:
        """Whether z changes from one reasoning step to the next within an episode (the
        feedback loop, or the language-only ablation's state text)."""
        return self.stage == "loop" or self.describer is not None

    def reason(self, feedback: torch.Tensor, prompt_index: torch.Tensor,
               td: TensorDictBase | None = None) -> torch.Tensor:
        """z for feedback tokens ``[*, N, d_LM]`` and corpus prompts ``[*, N]``.

        In the ``language`` stage f is the rest token, so z depends on the program only: it is computed
        once per distinct program in the batch and shared by the robots reading it. With a
        describer the programs are written from the state ``td`` and encoded now.
        """
        if self.describer is not None:
            pos, vel = td.get(keys.POSITION), td.get(keys.OBSERVATION)[..., :2]
            programs = self.describer.programs(pos.reshape(-1, *pos.shape[-2:]),
                                               vel.reshape(-1, *vel.shape[-2:]),
                                               prompt_index.reshape(-1, prompt_index.shape[-1]))
            prefix = self.reasoner.encode(programs)
            rows = torch.arange(len(programs), device=feedback.device)
            z = self.reasoner.step(self.rest_feedback(feedback, (len(programs),)), rows,
                                   prefix=prefix)
            return z.reshape(*prompt_index.shape, -1)
        rows = self.programs.lookup(prompt_index)
        if self.stage != "language":
            return self.reasoner.step(feedback, rows)
        distinct, inverse = torch.unique(rows, return_inverse=True)
        return self.z_at_rest(distinct)[inverse]

    def context(self, td: TensorDictBase, z: torch.Tensor | None) -> torch.Tensor:
        if self.stage == "oracle":
            return oracle_context(td.get(keys.TARGET_HEADING), td.get(keys.TARGET_SPEED))
        if self.context_mode == "command":
            return self.reader(z)
        return z

    @property
    def pipeline(self) -> TensorDictSequential:
        """The control step as a ``TensorDictSequential`` (built from the current parts):
        :class:`FeedbackStep` -> :class:`ReasonStep` -> :class:`ConfidenceStep` (an anchor
        reader's confidence in each reading) -> :class:`ContextStep` -> the backbone ->
        :class:`GateStep` (with ``min_confidence`` > 0) -> :class:`CarryState` (the oracle:
        context, backbone, carry). It writes every intermediate key (f, z, the context, π);
        :meth:`forward` keeps only ``out_keys``."""
        if self.__dict__.get("_pipeline") is None:
            steps = ([] if self.stage == "oracle" else [FeedbackStep(self), ReasonStep(self)])
            if self.reads_confidence:
                steps.append(ConfidenceStep(self.reader))
            elif self.min_confidence and self.stage != "oracle":
                raise ValueError("min_confidence > 0 needs the reading's confidence, which an "
                                 "anchor reader gives (model.reader.anchors > 0): set "
                                 "min_confidence=0")
            steps += [ContextStep(self, out_key=self.backbone.in_keys[0]), self.backbone]
            if self.min_confidence and self.reads_confidence:
                steps.append(GateStep(self.min_confidence, dt=self.dt, reasoning_key=REASONING))
            steps.append(CarryState(self))
            self.__dict__["_pipeline"] = TensorDictSequential(*steps)
        return self.__dict__["_pipeline"]

    @property
    def reads_confidence(self) -> bool:
        """Whether each control step writes the reading's confidence (an anchor reader on z)."""
        return self.stage != "oracle" and bool(getattr(self.reader, "anchors", 0))

    def __setattr__(self, name, value):
        super().__setattr__(name, value)
        if name in PARTS:  # a swapped part: the next step rebuilds the pipeline
            self.__dict__["_pipeline"] = None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """One control step: the pipeline on ``td``, which gains the action and the
        recurrent state (z, f, π) the next step reads."""
        out = self.pipeline(td.copy())
        for key in self.out_keys:
            if key in out.keys(include_nested=True):
                td.set(key, out.get(key))
        return td


class _Step(TensorDictModuleBase):
    """A step of :attr:`CompassPolicy.pipeline`. It reads the policy's parts (ψ, the
    reasoner, the reader) where they live, so they stay in one state dict and swapping one
    on the policy swaps it here."""

    def __init__(self, policy: CompassPolicy):
        super().__init__()
        self.__dict__["policy"] = policy  # not a submodule: no second copy in a state dict


class FeedbackStep(_Step):
    """f of this control step and whether each fleet reasons (``[B]``, every
    ``reason_every`` control steps, and at the first step: no held z). At a reasoning step
    f = rest in the ``language`` stage and at an episode's first state, f = rest + ψ(π) of
    the step before in the ``loop`` stage; a slice's first step (TBPTT) starts from the f
    stored in the rollout (``REC_START``). Between reasoning steps f is held."""

    def __init__(self, policy: CompassPolicy):
        super().__init__(policy)
        self.in_keys = [keys.POSITION, keys.TIME, REC_Z, REC_FEEDBACK, REC_PI, REC_START]
        self.out_keys = [keys.FEEDBACK, REASONING]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        p, pos = self.policy, td.get(keys.POSITION)
        start = td.get(REC_Z, None) is None
        reason = (torch.ones(pos.shape[0], dtype=torch.bool, device=pos.device) if start
                  else p.is_reasoning_step(td.get(keys.TIME)))
        td.set(REASONING, reason)
        if not start and not bool(reason.any()):
            td.set(keys.FEEDBACK, td.get(REC_FEEDBACK))
            return td
        f = td.get(REC_START, None) if start else None
        if f is None:
            f = p.rest_feedback(pos, pos.shape[:-1])
        if not start:
            if p.stage == "loop":
                # An episode's first state starts from f = rest even when a collector
                # carried the last episode's state across the reset.
                fresh = p.is_episode_start(td.get(keys.TIME)).reshape(-1, 1, 1)
                f = torch.where(fresh, f, p.feedback.adapt(td.get(REC_PI)))
            f = torch.where(reason.reshape(-1, 1, 1), f, td.get(REC_FEEDBACK))
        td.set(keys.FEEDBACK, f)
        return td


class ReasonStep(_Step):
    """z = φ(P ‖ T ‖ f ‖ g) of the fleets that reason (:meth:`CompassPolicy.reason`); the
    others hold theirs."""

    def __init__(self, policy: CompassPolicy):
        super().__init__(policy)
        self.in_keys = [keys.FEEDBACK, keys.PROMPT_INDEX, REASONING, REC_Z]
        self.out_keys = [keys.Z]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        held, reason = td.get(REC_Z, None), td.get(REASONING)
        if held is not None and not bool(reason.any()):
            td.set(keys.Z, held)
            return td
        z = self.policy.reason(td.get(keys.FEEDBACK), td.get(keys.PROMPT_INDEX), td)
        if held is not None:
            z = torch.where(reason.reshape(-1, *([1] * (z.ndim - 1))), z, held)
        td.set(keys.Z, z)
        return td


class ContextStep(_Step):
    """What the backbone reads (:meth:`CompassPolicy.context`): the true command (oracle),
    z (``latent``), or the reader's estimate of the command from z (``command``)."""

    def __init__(self, policy: CompassPolicy, *, out_key=keys.CONTEXT):
        super().__init__(policy)
        self.in_keys = ([keys.TARGET_HEADING, keys.TARGET_SPEED] if policy.stage == "oracle"
                        else [keys.Z])
        self.out_keys = [out_key]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(self.out_keys[0], self.policy.context(td, td.get(keys.Z, None)))
        return td


class CarryState(_Step):
    """The recurrent state the next control step reads: z, f (past the oracle) and π."""

    def __init__(self, policy: CompassPolicy):
        super().__init__(policy)
        oracle = policy.stage == "oracle"
        self.in_keys = [keys.PI] if oracle else [keys.Z, keys.FEEDBACK, keys.PI]
        self.out_keys = [REC_PI] if oracle else [REC_Z, REC_FEEDBACK, REC_PI]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for source, target in zip(self.in_keys, self.out_keys):
            td.set(target, td.get(source))
        return td
