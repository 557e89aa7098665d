"""How sure each robot's reading of its command is, and the gate that holds a fleet whose
command was not understood.

The confidence of a reading is the command reader's
(:class:`~compass_rl.modules.reader.CommandReader`, an anchor reader) on the robot's z:
with anchor weights ``w`` over K headings at cruise speed and stop,
``max(w_stop, |sum_k w_k u_k|)``, the larger of the stop weight and the mean resultant
length of the read headings. It is 1 for a reading that lands on one
anchor or between two neighbouring ones (a heading between compass points), and falls as
the weight spreads round the rose or between moving and stopping: two equal weights
``2 delta`` apart give ``cos delta`` (0.9: ``delta`` = 26°).

:class:`ConfidenceStep` writes it for every robot at every control step; :class:`GateStep`
(``CompassPolicy(min_confidence=...)``) decides, at the first reasoning step of a fleet's
command (the episode's first step, and the first one after the robots' command changes),
whether the mean confidence of the fleet's robots reading that command reaches
``min_confidence``. Robots whose command fails it hold position (they brake at the
acceleration limit and stay stopped) until they are given another command.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from compass_rl import keys
from compass_rl.inputs import finite

#: The gate's threshold where a flight recipe is given none (``min_confidence=null``).
MIN_CONFIDENCE = 0.9
#: The gate's recurrent state: the command each robot's decision is for, whether it is
#: still to be taken (at the next reasoning step), and the decision.
REC_GATE_PROMPT = (keys.RECURRENT, "gate_prompt")
REC_GATE_PENDING = (keys.RECURRENT, "gate_pending")
REC_HELD = (keys.RECURRENT, "held")
#: What a held fleet's operator is told.
NOT_UNDERSTOOD = "command not understood: rephrase, or give the heading in degrees"


def check_min_confidence(value) -> float:
    """``value`` as a threshold in [0, 1], or a one-line error saying what to change."""
    return finite(value, "min_confidence", at_least=0, at_most=1)


def group_mean(values: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """``[B, N]`` values -> ``[B, N]``: each robot gets the mean of the values of the robots of
    its fleet (row) in the same group (e.g. reading the same prompt)."""
    b, n = values.shape
    fleet = torch.arange(b, device=values.device)[:, None].expand(b, n)
    pairs = torch.stack([fleet.reshape(-1), groups.reshape(-1)], dim=-1)
    _, ids = torch.unique(pairs, dim=0, return_inverse=True)
    flat = values.reshape(-1)
    means = torch.zeros(int(ids.max()) + 1, dtype=flat.dtype, device=flat.device)
    means.scatter_reduce_(0, ids, flat, reduce="mean", include_self=False)
    return means[ids].reshape(b, n)


class ConfidenceStep(TensorDictModuleBase):
    """z ``[B, N, d_LM]`` -> ``("agents", "confidence")`` ``[B, N, 1]``: the reader's
    confidence in each robot's reading (no gradient; the reader is trained by the loss)."""

    def __init__(self, reader):
        super().__init__()
        if not getattr(reader, "anchors", 0):
            raise ValueError("the reading's confidence needs an anchor reader "
                             "(model.reader.anchors > 0)")
        self.__dict__["reader"] = reader  # the policy's reader, not a second copy
        self.in_keys, self.out_keys = [keys.Z], [keys.CONFIDENCE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            td.set(keys.CONFIDENCE, self.reader.confidence(td.get(keys.Z))[..., None])
        return td


class GateStep(TensorDictModuleBase):
    """Holds the robots whose command's reading is below ``min_confidence``: their action
    becomes the braking one ``-v / dt`` (the env clips it to ``a_max``), and
    ``("agents", "held")`` ``[B, N, 1]`` says which robots hold.

    Args:
        min_confidence: the threshold in [0, 1] on the fleet's mean confidence in a command.
        dt: the control period [s].
        reasoning_key: the ``[B]`` key saying which fleets reason at this control step.
    """

    def __init__(self, min_confidence: float, *, dt: float, reasoning_key):
        super().__init__()
        self.min_confidence, self.dt = check_min_confidence(min_confidence), float(dt)
        self.reasoning_key = reasoning_key
        self.in_keys = [keys.CONFIDENCE, keys.PROMPT_INDEX, keys.VELOCITY, keys.ACTION,
                        reasoning_key, REC_GATE_PROMPT, REC_GATE_PENDING, REC_HELD]
        self.out_keys = [keys.ACTION, keys.HELD, REC_GATE_PROMPT, REC_GATE_PENDING, REC_HELD]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        conf = td.get(keys.CONFIDENCE)[..., 0]
        prompt = td.get(keys.PROMPT_INDEX).long()
        last = td.get(REC_GATE_PROMPT, None)
        if last is None:  # the episode's first step: every robot's command is new
            pending = torch.ones_like(prompt, dtype=torch.bool)
            held = torch.zeros_like(pending)
        else:
            pending = td.get(REC_GATE_PENDING) | (prompt != last)
            held = td.get(REC_HELD)
        decide = pending & td.get(self.reasoning_key).reshape(-1, 1)
        if bool(decide.any()):
            low = group_mean(conf, torch.where(decide, prompt, -3 - prompt)) < self.min_confidence
            held = torch.where(decide, low, held)
        action = td.get(keys.ACTION)
        brake = (-td.get(keys.VELOCITY) / self.dt).to(action.dtype)
        td.set(keys.ACTION, torch.where(held[..., None], brake, action))
        td.set(keys.HELD, held[..., None])
        td.set(REC_GATE_PROMPT, prompt)
        td.set(REC_GATE_PENDING, pending & ~decide)
        td.set(REC_HELD, held)
        return td
