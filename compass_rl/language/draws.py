"""Seeded prompt draws: the training, validation and test prompts of a run, spread evenly
over the rose and seeded per class."""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import torch

from compass_rl.language.corpus import Prompt
from compass_rl.errors import ConfigError


#: The prompt draw a run's fingerprint names: a run drawn another way does not resume.
PROMPT_DRAW = "rose-balanced, seeded per class"
#: Heading strata of a draw: the eight rose sectors, 45° wide, centred on the rose points.
DRAW_SECTORS = 8


def class_seed(seed: int, klass: str) -> int:
    """The seed of ``klass``'s draw: the run's seed and the class's name, so that classes whose
    pools are laid out alike do not pick the same positions."""
    return zlib.crc32(f"{seed}:{klass}".encode())  # torch's CPU generator keeps 32 bits


def balanced_pick(pool: list[Prompt], n: int, seed: int,
                  sectors: int = DRAW_SECTORS) -> list[Prompt]:
    """``n`` prompts of ``pool`` spread evenly over the rose: each of the ``sectors`` heading
    sectors (centred on the points of a ``sectors``-point rose) that holds prompts, and stop,
    gives ``n / occupied sectors`` of them, ±1, and within a sector in-training and held-out
    templates alternate; at random otherwise, returned in the pool's order."""
    gen = torch.Generator().manual_seed(seed)

    def sector(i: int) -> int:
        h = pool[i].heading
        return -1 if h is None else round(h / (360 / sectors)) % sectors

    def spread(items: list[int], key) -> list[list[int]]:
        """``items`` grouped by ``key``, each group and the groups' order shuffled."""
        groups: dict = {}
        for j in torch.randperm(len(items), generator=gen).tolist():
            groups.setdefault(key(items[j]), []).append(items[j])
        values = list(groups.values())
        return [values[j] for j in torch.randperm(len(values), generator=gen).tolist()]

    by_sector = [_round_robin(spread(members, lambda i: pool[i].heldout_template))
                 for members in spread(list(range(len(pool))), sector)]
    return [pool[i] for i in sorted(_round_robin(by_sector)[:n])]


def _round_robin(queues: list[list[int]]) -> list[int]:
    """The queues' items taken one from each in turn, until all are empty."""
    longest = max(map(len, queues), default=0)
    return [q[k] for k in range(longest) for q in queues if k < len(q)]


def draw_prompts(corpus, *, classes: list[str], split: str,
                 per_class: int | None | Mapping[str, int | None], seed: int) -> list[Prompt]:
    """A seeded draw of ``per_class`` prompts of each class from ``split`` (None: all; a
    mapping: each class its own count, every class of ``classes`` named), balanced over the
    rose (:func:`balanced_pick`) and seeded per class (:func:`class_seed`)."""
    if isinstance(per_class, Mapping):
        missing = [k for k in classes if k not in per_class]
        if missing:
            raise ConfigError(f"the per-class counts {dict(per_class)} name no count for "
                              f"{', '.join(missing)}: give every class of data.classes a count, "
                              "or one count for all")
    out = []
    for klass in classes:
        pool = corpus.select(split=split, klass=klass)
        if not pool:
            raise ValueError(f"class {klass!r} has no {split} prompts: vague and secondary are "
                             "test-only; train on the seven training classes")
        n = per_class[klass] if isinstance(per_class, Mapping) else per_class
        if n is not None and (not isinstance(n, int) or n < 1):
            raise ConfigError(f"{klass} would draw {n!r} prompts: a per-class count is a whole "
                              "number of at least 1, or null for all of them")
        if n is not None and n < len(pool):
            pool = balanced_pick(pool, n, class_seed(seed, klass))
        out += pool
    return out
