"""The paper's two ablations of COMPASS, as registered backbones (``backbone=<name>``).

* ``nocomm``: COMPASS without communication, MAST with ``r_c = 0``: every robot attends
  only to itself, and its observation's neighbour statistics are those of a robot
  without neighbours (see :meth:`Backbone.observe`).
* ``language_only``: language-only communication. A frozen LM reads each robot's
  neighbourhood as text, front-loaded into its prompt at every reasoning step ("My state:
  pos (x, y), velocity (vx, vy), Neighbor1: relative pos (x, y), velocity (vx, vy), …,
  Average neighbor vel (vx, vy)"); the learned goal token g is the register whose state z
  a per-robot MLP readout (no communication, of MAST's size) maps to the acceleration.
  :class:`NeighbourText` writes the text.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from compass_rl.modules.mlp import MlpConfig
from compass_rl.modules.mast import MastConfig


@dataclass(frozen=True, kw_only=True)
class NoCommConfig(MastConfig):
    """MAST with ``r_c = 0`` (the no-communication ablation)."""

    r_c: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if self.r_c != 0:
            raise ValueError(f"backbone=nocomm has r_c = 0 by definition, got r_c={self.r_c}: use "
                             "backbone=mast for a radius > 0")


@dataclass(frozen=True, kw_only=True)
class LanguageOnlyConfig(MlpConfig):
    """The readout of the language-only ablation and what its prompt text holds.

    Attributes:
        r_c: 0: the readout hears nobody (neighbours reach a robot only as text).
        text_radius: neighbours within this distance [m] are written into the prompt.
        text_neighbors: at most this many of them, the nearest first (bounds the prompt).
        decimals: decimals of the numbers in the text.
    """

    r_c: float = 0.0
    text_radius: float = 4.0
    text_neighbors: int = 6
    decimals: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.r_c != 0:
            raise ValueError(f"backbone=language_only communicates through text only: r_c must "
                             f"be 0, got {self.r_c} (set text_radius instead)")
        if not self.text_radius > 0 or self.text_neighbors < 0 or self.decimals < 0:
            raise ValueError(f"text_radius={self.text_radius} must be > 0 and text_neighbors="
                             f"{self.text_neighbors}, decimals={self.decimals} >= 0")

    #: The readout reads z directly and there is no feedback loop.
    stages = ("language",)
    contexts = ("latent",)


class NeighbourText:
    """Each robot's neighbourhood as text, front-loaded into its prompt.

    Args:
        engine: the reasoning engine (tokenizer and prompt wrapper).
        prompts: ``{corpus index: command text}`` (``-1``: free text not in the corpus).
        config: what the text holds.
        rose: the multiple-choice wrapper (8 or 16).
        cue_ids: token ids appended after the prompt (the recipe's ``traces.cue``).
    """

    def __init__(self, *, engine, prompts: dict[int, str], config: LanguageOnlyConfig,
                 rose: int = 8, cue_ids: list[int] | None = None):
        if not prompts:
            raise ValueError("NeighbourText needs the command text of every prompt flown")
        self.engine, self.prompts, self.config = engine, dict(prompts), config
        self.rose, self.cue_ids = rose, list(cue_ids or [])

    def describe(self, pos: torch.Tensor, vel: torch.Tensor) -> list[str]:
        """One text per robot of a fleet (``pos``, ``vel`` ``[N, 2]``)."""
        c = self.config
        num = f"{{:.{c.decimals}f}}"

        def pair(v) -> str:
            return f"({num.format(float(v[0]))}, {num.format(float(v[1]))})"

        disp = pos[None, :, :] - pos[:, None, :]  # [i, j] = p_j - p_i
        dist = disp.norm(dim=-1)
        dist.fill_diagonal_(float("inf"))
        out = []
        for i in range(pos.shape[0]):
            near = torch.nonzero(dist[i] <= c.text_radius).flatten()
            near = near[dist[i, near].argsort()]
            parts = [f"My state: pos {pair(pos[i])}, velocity {pair(vel[i])}"]
            parts += [f"Neighbor{k + 1}: relative pos {pair(disp[i, j])}, velocity {pair(vel[j])}"
                      for k, j in enumerate(near[: c.text_neighbors].tolist())]
            parts.append(f"Average neighbor vel {pair(vel[near].mean(0))}" if len(near)
                         else "No neighbors")
            out.append(", ".join(parts) + ".")
        return out

    def programs(self, pos: torch.Tensor, vel: torch.Tensor, prompt_index: torch.Tensor
                 ) -> list[list[int]]:
        """Token ids of every robot's program, fleets flattened (``[B, N, ...]`` inputs)."""
        out = []
        for b in range(pos.shape[0]):
            texts = self.describe(pos[b].detach().cpu(), vel[b].detach().cpu())
            for text, p in zip(texts, prompt_index[b].tolist()):
                if p not in self.prompts:
                    raise KeyError(f"prompt {p} has no command text: pass it in prompts=")
                out.append(self.engine.prompt_ids(f"{text}\n{self.prompts[p]}", rose=self.rose)
                           + self.cue_ids)
        return out
