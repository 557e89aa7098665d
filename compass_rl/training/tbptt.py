"""Truncated BPTT through the feedback loop, on slices of stored DAgger episodes.

A slice is ``L`` consecutive fleet-steps of one episode of one fleet. The loss re-runs the
policy's own control step (:attr:`~compass_rl.modules.policy.CompassPolicy.pipeline`) over
it with gradients: at the slice's first step the reasoning state is rebuilt from the
feedback token stored in the rollout (the truncation: no gradient reaches past it), and at
every later reasoning step ``f = ψ(π)`` from the π of the step before, so gradients flow
z → backbone → π → ψ → f → z across reasoning steps within the slice. Each step's
acceleration is regressed on the expert's label (behaviour cloning, L2; torchrl's
``BCLoss`` scores one step of a feed-forward actor, not a recurrent slice).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from compass_rl import keys
from compass_rl.envs.dynamics import clip_norm
from compass_rl.modules.policy import REASONING, REC_START, CompassPolicy
from compass_rl.modules.reader import oracle_context

#: The keys the pipeline's steps after reasoning start from (context -> backbone).
_ACTING_INPUTS = [keys.Z, keys.OBSERVATION, keys.POSITION, keys.TARGET_HEADING,
                  keys.TARGET_SPEED]


class SliceLoss(LossModule):
    """The TBPTT loss of a ``[S * L]`` batch of slices, as a torchrl ``LossModule``.

    ``loss(batch)`` returns a TensorDict with ``loss_bc``, the mean squared error of the
    policy's accelerations against the expert's labels, and with ``aux_weight`` > 0
    ``loss_aux``, ``aux_weight`` times the reader's mean error over the slices' reasoning
    steps. Every path runs the policy's pipeline or the part of it that applies:

    * the recurrent stages (``policy.z_changes``: the loop, the language-only ablation)
      step the whole pipeline through each slice, carrying its recurrent state
      (:meth:`unroll`);
    * where z is fixed within a slice (the oracle: no z; the language stage: f at rest)
      the reasoning steps run once, on each slice's first step, and the steps after them
      (context, backbone) once over all ``S * L`` steps with that z;
    * ``replay_z`` gives those steps the z stored with every step instead.

    The batch's entries are read at :attr:`tensor_keys` (``set_keys`` renames them); the
    pipeline reads them at the policy's own keys (:mod:`compass_rl.keys`).

    Args:
        policy: the CompassPolicy whose learnable parts are trained.
        slice_steps: ``L``, fleet-steps per slice.
        a_max: labels are norm-clipped to the env's limit, as executed.
        aux_weight: weight of the auxiliary loss, the squared error of the policy's
            :class:`~compass_rl.modules.policy.CommandReader` against the commanded velocity at
            every reasoning state of the slice (0: off; needs a reader when > 0).
        replay_z: read the z stored with every step (``keys.Z``, written by a collector
            with ``store_z``) instead of running the LM again: the language-only
            ablation with g fixed, whose every update would otherwise encode each robot's
            neighbour text anew. No gradient reaches g.
        reader_kl_weight: the anchor term of the auxiliary loss
            (:meth:`~compass_rl.modules.policy.CommandReader.error`).
    """

    @dataclass
    class _AcceptedKeys:
        """Where the loss reads the batch's entries.

        Attributes:
            action: where the pipeline writes the policy's acceleration (the backbone's
                action key).
            expert_action: the expert's label.
            observation, position, target_heading, target_speed, prompt_index, time: the
                state the pipeline reads.
            feedback: the feedback token stored with every step (the loop stage starts
                each slice from it).
            z: the z stored with every step (read with ``replay_z``).
        """

        action: NestedKey = keys.ACTION
        expert_action: NestedKey = keys.EXPERT_ACTION
        observation: NestedKey = keys.OBSERVATION
        position: NestedKey = keys.POSITION
        target_heading: NestedKey = keys.TARGET_HEADING
        target_speed: NestedKey = keys.TARGET_SPEED
        prompt_index: NestedKey = keys.PROMPT_INDEX
        time: NestedKey = keys.TIME
        feedback: NestedKey = keys.FEEDBACK
        z: NestedKey = keys.Z

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: The accepted keys the pipeline reads, at the policy's keys (their defaults).
    PIPELINE_INPUTS = ("observation", "position", "target_heading", "target_speed",
                       "prompt_index", "time", "feedback", "z")

    def __init__(self, *, policy: CompassPolicy, slice_steps: int, a_max: float,
                 aux_weight: float = 0.0, replay_z: bool = False, reader_kl_weight: float = 0.0):
        super().__init__()
        if slice_steps < 1:
            raise ValueError(f"slice_steps={slice_steps} is invalid: it must be >= 1")
        if aux_weight < 0 or (aux_weight > 0 and policy.reader is None):
            raise ValueError(f"aux_weight={aux_weight} needs to be >= 0, and > 0 only with a "
                             "policy that has a CommandReader")
        self.policy, self.slice_steps, self.a_max = policy, slice_steps, a_max
        self.aux_weight = float(aux_weight) if policy.stage != "oracle" else 0.0
        if replay_z and (policy.stage != "language" or self.aux_weight > 0):
            raise ValueError("replay_z reads stored z in the language stage with aux_weight=0: "
                             f"got stage={policy.stage!r}, aux_weight={aux_weight}")
        if reader_kl_weight and self.aux_weight > 0 and (policy.reader is None
                                                         or not policy.reader.anchors):
            raise ValueError(f"reader_kl_weight={reader_kl_weight} fits an anchor reader's scores: "
                             "set model.reader.anchors > 0 or loss.reader_kl_weight=0")
        self.replay_z, self.reader_kl_weight = replay_z, float(reader_kl_weight)
        self.out_keys = ["loss_bc"] + (["loss_aux"] if self.aux_weight > 0 else [])

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    @property
    def in_keys(self) -> list[NestedKey]:
        """The batch entries the loss reads."""
        names = ["expert_action", "observation", "position", "target_heading", "target_speed"]
        if self.policy.stage != "oracle":
            names += ["prompt_index", "time"] + (["z"] if self.replay_z else [])
        if self.policy.stage == "loop":
            names.append("feedback")
        return [getattr(self.tensor_keys, name) for name in names]

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        """``loss_bc`` (and ``loss_aux``) of a ``[S * L]`` batch of slices."""
        present = set(batch.keys(include_nested=True))
        missing = [k for k in self.in_keys if k not in present]
        if missing:
            raise KeyError(f"the batch lacks {missing}: name where it holds them with "
                           "SliceLoss.set_keys(...)")
        L = self.slice_steps
        slices = self.pipeline_input(batch).reshape(-1, L)
        if self.replay_z or not self.policy.z_changes:
            actions, aux = self.feed_forward(slices)
        else:
            actions, aux = self.unroll(slices)
        label = batch.get(self.tensor_keys.expert_action)
        target = clip_norm(label.reshape(*slices.shape, *label.shape[batch.ndim:]), self.a_max)
        out = TensorDict({"loss_bc": (actions - target).square().sum(-1).mean()}, [])
        if self.aux_weight > 0:
            out.set("loss_aux", self.aux_weight * torch.stack(aux).mean())
        return out

    def pipeline_input(self, batch: TensorDictBase) -> TensorDictBase:
        """The entries of ``batch`` the pipeline reads, moved from :attr:`tensor_keys` to
        the policy's keys (a new tensordict; ``batch`` is left as it is)."""
        default = self.default_keys()
        names = [n for n in self.PIPELINE_INPUTS if n != "z" or self.replay_z]
        td = batch.select(*(getattr(self.tensor_keys, n) for n in names), strict=False)
        for name in names:
            source, target = getattr(self.tensor_keys, name), getattr(default, name)
            if source != target and source in td.keys(include_nested=True):
                td.rename_key_(source, target)
        return td

    def feed_forward(self, slices: TensorDictBase) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The actions ``[S, L, N, 2]`` of ``[S, L]`` slices whose z is fixed within a slice,
        and the reader's errors: z from the pipeline's reasoning steps on each slice's first
        step (none in the oracle; the stored z of every step with ``replay_z``), then the
        steps after reasoning over all ``S * L`` steps at once, the same values as
        stepping through them (tests/test_training.py) in one backbone call."""
        p, td, aux = self.policy, slices.copy(), []
        if self.replay_z:
            td.set(keys.Z, td.get(keys.Z).float())
        elif p.stage != "oracle":
            reasoning = p.pipeline.select_subsequence(out_keys=[keys.Z])
            first = reasoning(slices[:, 0].exclude(keys.RECURRENT))
            z = first.get(keys.Z)
            td.set(keys.Z, z.unsqueeze(1).expand(-1, slices.shape[1], *z.shape[1:]))
            if self.aux_weight > 0:
                aux.append(self._aux_error(first, z))
        acting = p.pipeline.select_subsequence(in_keys=_ACTING_INPUTS,
                                               out_keys=[self.tensor_keys.action])
        return acting(td).get(self.tensor_keys.action), aux

    def unroll(self, slices: TensorDictBase) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The policy's pipeline (the rollout's own control step) re-run over ``[S, L]``
        slices (at the policy's keys), carrying its recurrent state from step to step, from
        each slice's stored feedback token: the actions ``[S, L, N, 2]`` and the auxiliary
        errors of every reasoning step."""
        p = self.policy
        carry = None
        actions, aux = [], []
        for t in range(slices.shape[1]):
            step = slices[:, t].exclude(keys.RECURRENT)
            if carry is not None:
                step.set(keys.RECURRENT, carry)
            elif p.stage == "loop":  # the truncation: start from the f the rollout stored
                step.set(REC_START, step.get(keys.FEEDBACK))
            out = p.pipeline(step)
            carry = out.get(keys.RECURRENT).exclude(REC_START[1])
            if self.aux_weight > 0 and bool(out.get(REASONING).any()):
                aux.append(self._aux_error(step, out.get(keys.Z)))
            actions.append(out.get(self.tensor_keys.action))
        return torch.stack(actions, dim=1), aux

    def _aux_error(self, td: TensorDictBase, z: torch.Tensor) -> torch.Tensor:
        """The reader's error against the commanded velocity of ``td``."""
        command = oracle_context(td.get(keys.TARGET_HEADING), td.get(keys.TARGET_SPEED))
        return self.policy.reader.error(z, command, self.reader_kl_weight)


class _LossEntries(nn.Module):
    """A loss module whose TensorDict comes out as a dict: ``DistributedDataParallel``
    looks for the output tensors its gradient hooks wait on in dicts, not in TensorDicts."""

    def __init__(self, loss: SliceLoss):
        super().__init__()
        self.loss = loss

    def forward(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        return dict(self.loss(batch).items())


class TBPTTTrainer:
    """One optimisation step per call on a batch of slices.

    Args:
        policy: the CompassPolicy (its learnable parts are optimised).
        optimizer: over the policy's trainable parameters.
        scheduler: a learning-rate scheduler stepped after every update (or ``None``).
        slice_steps: ``L``, fleet-steps per slice.
        a_max: labels are norm-clipped to the env's limit, as executed.
        grad_clip: max gradient norm.
        aux_weight: weight of the auxiliary command loss (see :class:`SliceLoss`).
        replay_z: train on the z stored in the buffer (see :class:`SliceLoss`).
        reader_kl_weight: the auxiliary loss's anchor term (see :class:`SliceLoss`).
        wrap: applied to the loss module (its entries as a dict), e.g.
            :func:`compass_rl.distributed.wrap_ddp` to average gradients across ranks.
    """

    def __init__(self, *, policy: CompassPolicy, optimizer, scheduler, slice_steps: int,
                 a_max: float, grad_clip: float = 1.0, aux_weight: float = 0.0,
                 replay_z: bool = False, reader_kl_weight: float = 0.0, wrap=None):
        self.policy, self.optimizer, self.scheduler = policy, optimizer, scheduler
        self.slice_steps, self.grad_clip = slice_steps, grad_clip
        self.loss_module = SliceLoss(policy=policy, slice_steps=slice_steps, a_max=a_max,
                                     aux_weight=aux_weight, replay_z=replay_z,
                                     reader_kl_weight=reader_kl_weight)
        self.model = self.loss_module if wrap is None else wrap(_LossEntries(self.loss_module))

    def losses(self, batch: TensorDictBase) -> TensorDictBase:
        """The loss module's entries (``loss_bc``, ``loss_aux``) for a ``[S * L]`` batch."""
        out = self.model(batch)
        return out if isinstance(out, TensorDictBase) else TensorDict(out, [])

    @staticmethod
    def total(losses: TensorDictBase) -> torch.Tensor:
        """The sum of the ``loss_*`` entries: what is minimised."""
        return sum(v for k, v in losses.items() if k.startswith("loss_"))

    def loss(self, batch: TensorDictBase) -> torch.Tensor:
        """The loss minimised on a ``[S * L]`` batch of slices."""
        return self.total(self.losses(batch))

    def step(self, batch: TensorDictBase) -> dict:
        """Backward and update; returns ``loss`` (the sum), ``loss_bc``, ``loss_aux``
        (``None`` when off), the gradient norm and the learning rate.

        Raises:
            FloatingPointError: a non-finite loss (nothing is updated).
        """
        device = next(self.policy.parameters()).device
        losses = self.losses(batch.to(device))
        loss = self.total(losses)
        finite = torch.isfinite(loss.detach()).reshape(1).to(torch.int32)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # every rank stops together, or the others would wait forever in backward
            torch.distributed.all_reduce(finite, op=torch.distributed.ReduceOp.MIN)
        if not bool(finite):
            raise FloatingPointError(f"non-finite loss {loss.item()} (on this or another rank): "
                                     "lower train.lr or check the data; the last good "
                                     "checkpoint is kept")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [q for g in self.optimizer.param_groups for q in g["params"]]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        return {"loss": loss.item(), "loss_aux": None,
                **{k: float(v.detach()) for k, v in losses.items()},
                "grad_norm": float(grad_norm), "lr": self.optimizer.param_groups[0]["lr"]}
