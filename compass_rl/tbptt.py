"""Truncated BPTT through the feedback loop, on slices of stored DAgger episodes.

A slice is ``L`` consecutive fleet-steps of one episode of one fleet. The trainer re-runs
the recurrent loop over it with gradients: at the slice's first step the reasoning state
is rebuilt from the feedback token stored in the rollout (the truncation: no gradient
reaches past it), and at every later reasoning step ``f = ψ(π)`` from the π of the step
before, so gradients flow z → backbone → π → ψ → f → z across reasoning steps within the
slice. Each step's acceleration is regressed on the expert's label (behaviour cloning, L2;
torchrl's ``BCLoss`` scores one step of a feed-forward actor, not a recurrent slice).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from compass_rl import keys
from compass_rl.envs.dynamics import clip_norm
from compass_rl.modules.policy import REASONING, REC_START, CompassPolicy, oracle_context


class SliceLoss(nn.Module):
    """The TBPTT loss as a module (so ``DistributedDataParallel`` can wrap it).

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
        if reader_kl_weight and (policy.reader is None or not policy.reader.anchors):
            raise ValueError(f"reader_kl_weight={reader_kl_weight} fits an anchor reader's scores: "
                             "set train.reader_anchors > 0 or train.reader_kl_weight=0")
        self.replay_z, self.reader_kl_weight = replay_z, float(reader_kl_weight)
        self.last_aux = None  # the last auxiliary loss (for logging)

    def forward(self, batch: TensorDictBase) -> torch.Tensor:
        """Mean squared acceleration error over a ``[S * L]`` batch of slices."""
        L = self.slice_steps
        slices = batch.reshape(-1, L)
        p = self.policy
        if self.replay_z:  # z as flown, every step through the backbone at once
            _, loss = self._bc_error(slices, p.context(slices, slices.get(keys.Z).float()))
            return loss
        if not p.z_changes:  # feed-forward: z (if any) is fixed per slice, one backbone call
            return self._feed_forward(slices)
        actions, aux = self.unroll(slices)
        target = clip_norm(slices.get(keys.EXPERT_ACTION), self.a_max)
        loss = (actions - target).square().sum(-1).mean()
        if aux:
            self.last_aux = float(sum(aux).detach()) / len(aux)
            loss = loss + self.aux_weight * sum(aux) / len(aux)
        return loss

    def unroll(self, slices: TensorDictBase) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The policy's pipeline (the rollout's own control step) re-run over ``[S, L]``
        slices, carrying its recurrent state from step to step, from each slice's stored
        feedback token: the actions ``[S, L, N, 2]`` and the auxiliary errors of every
        reasoning step."""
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
            actions.append(out.get(keys.ACTION))
        return torch.stack(actions, dim=1), aux

    def _feed_forward(self, slices: TensorDictBase) -> torch.Tensor:
        """The loss of a stage without recurrence (oracle, language): every step of the
        ``[S, L]`` slices through the backbone at once, the same value as stepping through
        them (tests/test_training.py) in one call."""
        p = self.policy
        if p.stage == "oracle":
            _, loss = self._bc_error(slices, p.context(slices, None))
            return loss
        first = slices[:, 0]  # f at rest and a fixed program: z of the slice's first step
        rest = p.rest_feedback(first.get(keys.POSITION), first.get(keys.PROMPT_INDEX).shape)
        z = p.reason(rest, first.get(keys.PROMPT_INDEX), first)
        context = p.context(first, z).unsqueeze(1).expand(-1, slices.shape[1], -1, -1)
        _, loss = self._bc_error(slices, context)
        if self.aux_weight > 0:
            aux = self._aux_error(first, z)
            self.last_aux = float(aux.detach())
            loss = loss + self.aux_weight * aux
        return loss

    def _bc_error(self, td: TensorDictBase, context: torch.Tensor):
        """π and the mean squared error of the backbone's accelerations against the
        expert's labels (norm-clipped to ``a_max``, as executed) for the states ``td``."""
        p = self.policy
        pi = p.backbone.tokens(context, td.get(keys.OBSERVATION), td.get(keys.POSITION))
        target = clip_norm(td.get(keys.EXPERT_ACTION), self.a_max)
        return pi, (p.backbone.act(pi) - target).square().sum(-1).mean()

    def _aux_error(self, td: TensorDictBase, z: torch.Tensor) -> torch.Tensor:
        """The reader's error against the commanded velocity of ``td``."""
        command = oracle_context(td.get(keys.TARGET_HEADING), td.get(keys.TARGET_SPEED))
        return self.policy.reader.error(z, command, self.reader_kl_weight)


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
        wrap: applied to the :class:`SliceLoss` module, e.g.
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
        self.model = self.loss_module if wrap is None else wrap(self.loss_module)

    def loss(self, batch: TensorDictBase) -> torch.Tensor:
        """Mean squared acceleration error over a ``[S * L]`` batch of slices."""
        return self.model(batch)

    def step(self, batch: TensorDictBase) -> dict:
        """Backward and update; returns the loss and gradient norm.

        Raises:
            FloatingPointError: a non-finite loss (nothing is updated).
        """
        device = next(self.policy.parameters()).device
        loss = self.loss(batch.to(device))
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
        return {"loss": loss.item(), "aux_loss": self.loss_module.last_aux,
                "grad_norm": float(grad_norm),
                "lr": self.optimizer.param_groups[0]["lr"]}
