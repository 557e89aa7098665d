"""Decentralised execution: each robot computes only its own token, layer by layer.

This is how a trained backbone runs on real robots. At every layer each robot broadcasts a
message computed from its own token (``layer.send``) and updates its own token from the
messages of the neighbours it hears within ``r_c`` (at most ``max_neighbors``, the nearest
first, itself included) and their displacements ``p_j - p_i`` as it measures them
(``layer.receive``). No robot ever sees the fleet's state, absolute positions or another
robot's rows of any matrix. It equals the batched pass (tested to 1e-5).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from compass_rl.keys import ACTION, PI
from compass_rl.modules.backbone import Backbone


class DecentralizedExecutor:
    """Run a :class:`Backbone` robot by robot.

    Args:
        backbone: a built backbone (its weights are used as they are).

    Examples:
        >>> executor = DecentralizedExecutor(policy)  # doctest: +SKIP
        >>> td = executor(td)                          # writes ("agents", "pi"/"action")
    """

    def __init__(self, backbone: Backbone):
        if not isinstance(backbone, Backbone):
            raise TypeError(f"backbone must be a compass_rl Backbone, got {type(backbone).__name__}")
        self.backbone = backbone

    def heard_by(self, pos: torch.Tensor, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Robots robot ``i`` hears (itself first) and their displacements ``p_j - p_i``."""
        c = self.backbone.config
        disp = pos - pos[i]
        if not self.backbone.communicates:
            return torch.tensor([i]), disp[i:i + 1]
        dist = disp.norm(dim=-1)
        dist[i] = -1.0  # itself first, always heard
        inside = torch.nonzero(dist <= c.r_c).squeeze(-1)
        nearest = inside[dist[inside].argsort(stable=True)][: c.max_neighbors]
        return nearest, disp[nearest]

    def run(self, context: torch.Tensor, obs: torch.Tensor, pos: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor]:
        """π ``[N, d]`` and actions ``[N, 2]`` of one fleet (``[N, ...]`` inputs)."""
        bb = self.backbone
        bb.check_inputs(context, obs, pos)
        if pos.ndim != 2:
            raise ValueError(f"run takes one fleet [N, ...]; got positions {tuple(pos.shape)}")
        n = pos.shape[0]
        heard = [self.heard_by(pos, i) for i in range(n)]
        tokens = [bb.encode(context[i], obs[i]) for i in range(n)]
        for layer in bb.blocks:
            outbox = [layer.send(tokens[j]) for j in range(n)]
            tokens = [layer.receive(tokens[i],
                                    {key: torch.stack([outbox[j][key] for j in idx.tolist()])
                                     for key in outbox[i]},
                                    disp, bb.config.r_c)
                      for i, (idx, disp) in enumerate(heard)]
        pi = torch.stack(tokens)
        return pi, torch.stack([bb.act(t) for t in tokens])

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Every fleet of ``tensordict`` (agents ``[*, N]``), robot by robot."""
        context, obs, pos = (tensordict.get(k) for k in self.backbone.in_keys)
        lead, n = pos.shape[:-2], pos.shape[-2]
        outs = [self.run(c, o, p) for c, o, p in zip(context.reshape(-1, n, context.shape[-1]),
                                                     obs.reshape(-1, n, obs.shape[-1]),
                                                     pos.reshape(-1, n, 2))]
        tensordict.set(PI, torch.stack([pi for pi, _ in outs]).reshape(*lead, n, -1))
        tensordict.set(ACTION, torch.stack([a for _, a in outs]).reshape(*lead, n, -1))
        return tensordict
