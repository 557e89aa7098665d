"""Training aids and training data: calibrating z, pretraining the reader, the fit
schedules, warm starts from another checkpoint, and the seeded prompt draws."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from tqdm.auto import tqdm

from compass_rl.checkpoint import load_checkpoint
from compass_rl.language.corpus import Prompt, build_corpus
from compass_rl.language.draws import draw_prompts
from compass_rl.modules.policy import CompassPolicy
from compass_rl.modules.reader import ORACLE_DIM, oracle_context


@torch.no_grad()
def calibrate_reasoner(policy: CompassPolicy, prompts: list[Prompt] | None = None, *,
                       chunk: int = 64, sample: int = 2048, seed: int = 0,
                       progress: bool = False) -> None:
    """Standardise z per dimension with the statistics at f = rest of the programs of
    ``prompts`` (the training prompts: programs loaded only to validate or test never shape
    them; ``None``: every loaded program): all of them when every program is stored, else
    ``sample`` of them (seeded), so that a bounded prefix cache is not swept through the
    whole corpus."""
    reasoner = policy.reasoner
    reasoner.reset_standardisation()
    if prompts is None:
        picked = torch.arange(reasoner.num_programs)
    else:
        rows = policy.programs.rows()
        picked = torch.tensor(sorted({r for p in prompts for r in rows[p.index]}),
                              dtype=torch.long)
        if not len(picked):
            raise ValueError("calibrate_reasoner: no prompts given to take z's statistics from")
    n = len(picked)
    if reasoner.cache.plan.budget_bytes is not None and n > sample:
        picked = picked[torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:sample]]
    chunk = min(chunk, reasoner.cache.plan.slots)
    raw = torch.cat([policy.z_at_rest(rows)
                     for rows in tqdm(picked.split(chunk), desc="calibrate z", unit="chunk",
                                      disable=not progress)])
    if n < 2:
        raw = torch.cat([raw, raw + 1e-3])
    reasoner.calibrate(raw)


def balance_classes(prompts: list[Prompt]) -> list[Prompt]:
    """Each class's prompts repeated (in turn) up to the size of the largest class, so that
    uniform draws fly every class equally often (the corpus has 864 Plain prompts in its
    train split but 13 Hold ones)."""
    by_class: dict[str, list[Prompt]] = {}
    for p in prompts:
        by_class.setdefault(p.klass, []).append(p)
    most = max((len(v) for v in by_class.values()), default=0)
    return [group[i % len(group)] for group in by_class.values() for i in range(most)]


def pretrain_reader(policy: CompassPolicy, prompts: list[Prompt], *, steps: int, lr: float,
                    weight_decay: float = 1e-4, batch: int = 64, seed: int = 0,
                    kl_weight: float = 0.0, progress: bool = False,
                    on_step: Callable[[int], None] | None = None) -> list[float]:
    """Fit the goal token g and the :class:`CommandReader` to regress each training prompt's
    commanded velocity from z at f = rest, before any flight (the auxiliary task alone: no
    rollout, one LM step per sampled program). Each step draws ``batch`` programs, classes
    balanced (:func:`balance_classes`), at ``lr`` throughout; the loss is the reader's
    :meth:`~compass_rl.modules.policy.CommandReader.error` (``kl_weight``: its anchor term);
    ``on_step(k)`` runs after the k-th (1-based).

    Returns:
        The loss of every step.
    """
    if steps <= 0:
        return []
    rows, targets = [], []
    for p in balance_classes(prompts):
        count = int(policy.programs.count[p.index])
        rows += policy.programs.table[p.index, :count].tolist()
        heading = torch.tensor([[[p.heading if p.heading is not None else 0.0]]])
        targets += [oracle_context(heading, torch.tensor([[[float(p.speed)]]]))[0, 0]] * count
    rows_t, target = torch.tensor(rows), torch.stack(targets)
    params = [*policy.reasoner.parameters(), *policy.reader.parameters()]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(seed)
    batch = min(batch, len(rows))
    losses = []
    for _ in tqdm(range(steps), desc="pretrain reader", unit="step", disable=not progress):
        pick = torch.randint(len(rows), (batch,), generator=gen)
        z = policy.z_at_rest(rows_t[pick])
        loss = policy.reader.error(z, target[pick], kl_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if on_step is not None:
            on_step(len(losses))
    return losses


#: Steps whose mean loss is a reader fit's final loss (the last ones of its pretraining).
FIT_WINDOW = 50


def reader_fit_loss(losses: list[float]) -> float:
    """The final loss of a :func:`pretrain_reader` fit: the mean of its last
    :data:`FIT_WINDOW` steps (one step alone moves with its batch)."""
    tail = losses[-FIT_WINDOW:]
    return sum(tail) / len(tail)


def reader_fit_summary(losses: list[float]) -> str:
    """A fit's first and final loss, as the log gives them."""
    return (f"loss {losses[0]:.4f} -> {reader_fit_loss(losses):.4f} (mean of its last "
            f"{min(len(losses), FIT_WINDOW)} steps)")


#: The final reader-fit loss above which a fit misreads most commands (docs/training.md).
READER_WARN_LOSS = 0.1


def reader_fit_warning(losses: list[float], limit: float = READER_WARN_LOSS) -> str | None:
    """A one-line warning when a reader fit ends above ``limit``, else None."""
    if not losses or reader_fit_loss(losses) <= limit:
        return None
    return (f"reader pretraining ended at {reader_fit_summary(losses)}, above {limit:g}: "
            "g and the reader have not fitted their programs and will misread many commands; "
            "rerun with another seed, a model.goal.init token or more pretrain.steps")


def run_prompts(cfg) -> tuple[list[Prompt], list[Prompt]]:
    """A run's training and validation prompts: ``data.prompts_per_class`` and
    ``data.val_prompts_per_class`` of each class in ``data.classes``, seeded by ``seed``."""
    corpus = build_corpus(cfg.data.corpus_seed)
    classes = list(cfg.data.classes)
    return (draw_prompts(corpus, classes=classes, split="train",
                         per_class=cfg.data.prompts_per_class, seed=cfg.seed),
            draw_prompts(corpus, classes=classes, split="val",
                         per_class=cfg.data.val_prompts_per_class, seed=cfg.seed))


def init_weights_from(policy: CompassPolicy, path: str | Path) -> list[str]:
    """Copy every tensor of checkpoint ``path`` whose name and shape match; returns the
    names that did not.

    The backbone's input layer reads ``[context ‖ observation]``; when only the context's
    width changed (oracle → language), its observation columns and bias are still copied and
    the new context columns start at zero, so the backbone first flies as it learnt to with
    an all-zero command and the new context (z) gains influence as it learns (random
    context columns would drown the observation). When the checkpoint's backbone read the
    command from a linear :class:`CommandReader` (``reader_hidden=0``) and this policy's
    backbone reads z (``model.context=latent``), the reader is folded into the z columns
    (``W_c W_r``, bias ``b + W_c b_r``): the paper's wiring then starts as the flown policy.
    """
    state = load_checkpoint(path)["policy"]
    own = policy.state_dict()
    taken = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    first, bias = "backbone.encoder.0.weight", "backbone.encoder.0.bias"
    obs_dim = policy.backbone.obs_dim
    if first in state and first not in taken and state[first].shape[0] == own[first].shape[0]:
        weight = torch.zeros_like(own[first])
        weight[:, -obs_dim:] = state[first][:, -obs_dim:]
        linear = state.get("reader.net.0.weight")
        if (linear is not None and linear.shape[0] == ORACLE_DIM
                and "reader.net.2.weight" not in state and state[first].shape[1] - obs_dim ==
                ORACLE_DIM and own[first].shape[1] - obs_dim == linear.shape[1]):
            # a backbone read the linear reader's command c = W_r z + b_r: fold it, so the
            # backbone reads z and flies exactly as before
            w_c = state[first][:, :ORACLE_DIM]
            weight[:, :-obs_dim] = w_c @ linear
            taken[bias] = state[bias] + w_c @ state["reader.net.0.bias"]
        taken[first] = weight
    policy.load_state_dict(taken, strict=False)
    return sorted(set(own) - set(taken))


