"""Deep goal token: g carries a learned vector into every layer of the frozen LM.

The paper learns g at the LM's input only; what g gathers from the program at each layer is
then set by the frozen weights. With ``model.goal.deep=true`` the reasoner also learns one
vector per layer after the first, added to g's residual stream just before that layer
(deep prompt tuning: Liu et al. 2022, *P-Tuning v2*, whose small models gain most from it).
A vector is in units of g's own root-mean-square at that layer: the residual stream's scale
grows several hundredfold through the layers (g's norm on Gemma 3 270M: about 110 before
layer 1, 33,000 before layer 17), so one learning rate moves every layer's share alike.
The LM's weights stay frozen, and the programs' cached keys and values stay valid: causal
masking keeps every program token from attending to g, so nothing upstream of g changes.

:func:`install` puts one forward pre-hook on each of the LM's decoder layers after the
first (once per model); a hook adds its layer's vector to the last token row only inside :func:`active`,
which :class:`~compass_rl.modules.LMReasoner` opens for its latent steps. Everywhere else
(prefix encoding, f's kept keys, thinking, generation) the hooks do nothing.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools

import torch
from torch import nn

_OFFSETS: contextvars.ContextVar[torch.Tensor | None] = contextvars.ContextVar(
    "compass_goal_offsets", default=None)
#: attribute marking a decoder-layer list whose hooks are installed
_MARK = "_compass_goal_depth_hooks"


def _pre_hook(layer: int, module: nn.Module, args: tuple, kwargs: dict):
    """Pre-hook of decoder layer ``layer``: adds the active offset of that layer, times the
    root-mean-square of g's hidden state there, to the hidden state of the last token (g).
    Bound to its layer with ``functools.partial``, so a hooked LM pickles (a collector
    worker's copy of the policy)."""
    offsets = _OFFSETS.get()
    if offsets is None or layer > offsets.shape[0]:
        return None
    hidden = kwargs["hidden_states"] if "hidden_states" in kwargs else args[0]
    goal = hidden[:, -1:]
    scale = goal.detach().float().square().mean(dim=-1, keepdim=True).sqrt()
    goal = goal + (offsets[layer - 1] * scale).to(hidden.dtype)
    hidden = torch.cat([hidden[:, :-1], goal], dim=1)
    if "hidden_states" in kwargs:
        return args, {**kwargs, "hidden_states": hidden}
    return (hidden, *args[1:]), kwargs


def install(layers: nn.ModuleList) -> None:
    """Hook every layer of ``layers`` (the LM's decoder stack) after the first; a second
    call is a no-op."""
    if getattr(layers, _MARK, False):
        return
    for index, layer in enumerate(layers):
        if index:  # g's input embedding is what layer 0 reads
            layer.register_forward_pre_hook(functools.partial(_pre_hook, index), with_kwargs=True)
    setattr(layers, _MARK, True)


@contextlib.contextmanager
def active(offsets: torch.Tensor | None):
    """Add ``offsets[l - 1]`` (``[ℓ - 1, d_LM]``, in units of the token's root-mean-square)
    to the last token before layer ``l`` (l = 1 … ℓ - 1) inside the block; None: the
    paper's g."""
    token = _OFFSETS.set(offsets)
    try:
        yield
    finally:
        _OFFSETS.reset(token)
