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

from compass_rl import keys
from compass_rl.envs.dynamics import clip_norm
from compass_rl.policy import CompassPolicy


class TBPTTTrainer:
    """One optimisation step per call on a batch of slices.

    Args:
        policy: the CompassPolicy (its learnable parts are optimised).
        optimizer: over the policy's trainable parameters.
        scheduler: a learning-rate scheduler stepped after every update (or ``None``).
        slice_steps: ``L``, fleet-steps per slice.
        a_max: labels are norm-clipped to the env's limit, as executed.
        grad_clip: max gradient norm.
    """

    def __init__(self, *, policy: CompassPolicy, optimizer, scheduler, slice_steps: int,
                 a_max: float, grad_clip: float = 1.0):
        if slice_steps < 1:
            raise ValueError(f"slice_steps={slice_steps} is invalid: it must be >= 1")
        self.policy, self.optimizer, self.scheduler = policy, optimizer, scheduler
        self.slice_steps, self.a_max, self.grad_clip = slice_steps, a_max, grad_clip

    def loss(self, batch: TensorDictBase) -> torch.Tensor:
        """Mean squared acceleration error over a ``[S * L]`` batch of slices."""
        L = self.slice_steps
        slices = batch.reshape(-1, L)
        p = self.policy
        z = pi = None
        total = 0.0
        for t in range(L):
            step = slices[:, t]
            if p.stage != "oracle":
                prompt = step.get(keys.PROMPT_INDEX)
                if t == 0:
                    f = (step.get(keys.FEEDBACK) if p.stage == "loop"
                         else step.get(keys.POSITION).new_zeros(*prompt.shape, p.reasoner.embedding_dim))
                    z = p.reason(f, prompt)
                elif p.stage == "loop":  # with f = 0 (language) z stays what it was
                    reason = p.is_reasoning_step(step.get(keys.TIME))
                    if bool(reason.any()):
                        z = torch.where(reason[:, None, None],
                                        p.reason(p.feedback.adapt(pi), prompt), z)
            pi = p.backbone.tokens(p.context(step, z), step.get(keys.OBSERVATION),
                                   step.get(keys.POSITION))
            target = clip_norm(step.get(keys.EXPERT_ACTION), self.a_max)
            total = total + (p.backbone.act(pi) - target).square().sum(-1).mean()
        return total / L

    def step(self, batch: TensorDictBase) -> dict:
        """Backward and update; returns the loss and gradient norm.

        Raises:
            FloatingPointError: a non-finite loss (nothing is updated).
        """
        loss = self.loss(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()}: lower train.lr or check "
                                     "the data; the last good checkpoint is kept")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [q for g in self.optimizer.param_groups for q in g["params"]]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        return {"loss": loss.item(), "grad_norm": float(grad_norm),
                "lr": self.optimizer.param_groups[0]["lr"]}
