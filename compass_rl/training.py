"""The policy and its data: programs, building a policy, calibrating and pretraining its
reader, drawing prompts, and rebuilding a trained policy from its checkpoint."""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from tqdm.auto import tqdm

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.corpus import Prompt
from compass_rl.errors import ConfigError
from compass_rl.modules import (FeedbackAdapter, LanguageOnlyConfig, LMReasoner, NeighbourText,
                                make_backbone, unique_programs)
from compass_rl.modules.registry import backbone_config
from compass_rl.precision import resolve_dtype
from compass_rl.modules.policy import (CONTEXTS, ORACLE_DIM, STAGES, CommandReader,
                                       CompassPolicy, ProgramTable, oracle_context)
from compass_rl.traces import TraceStore, generate_traces, programs_for


def cue_texts(cue) -> list[str]:
    """The cues a run's programs end with: ``traces.cue`` as one text or a list of texts.

    Raises:
        ConfigError: an empty list, or an entry that is not text.
    """
    cues = [cue] if isinstance(cue, str) else [""] if cue is None else list(cue)
    if not cues or not all(isinstance(c, str) for c in cues):
        raise ConfigError(f"traces.cue={cue!r} is invalid: give one text (e.g. 'The fleet "
                          "should fly') or a non-empty list of texts, one per robot in turn")
    return cues


def cue_token_ids(engine, cue) -> list[list[int]]:
    """Token ids of each of ``traces.cue``'s texts (:func:`cue_texts`; ``""``: no tokens)."""
    return [engine.tokenizer(c, add_special_tokens=False)["input_ids"] if c else []
            for c in cue_texts(cue)]


def load_programs(engine, store: TraceStore, prompts: list[Prompt], *, k: int, sampling,
                  seed: int, rose: int = 8, cue: str | list[str] = "",
                  mix_prompts: bool = False,
                  progress: bool = False) -> tuple[list[list[int]], dict[int, list[int]], dict]:
    """Programs P ‖ T ‖ cue of ``k`` traces per prompt (sampling the missing ones).

    ``cue`` is fixed text the program ends with after the trace, before f and g (e.g.
    "The fleet should fly"): the reply's opening words, which make the LM's state at the
    end of the program a prediction of the answer. A list of W cues gives every prompt
    ``k × W`` programs, trace-major: the j-th robot to read a prompt reads row ``j mod kW``
    (:class:`~compass_rl.modules.policy.ProgramTable`), i.e. cue ``j mod W`` after trace
    ``(j // W) mod k``, so that neighbouring robots read the command under different cues.
    ``mix_prompts``: see :func:`~compass_rl.traces.generate_traces`.

    Returns:
        ``(distinct programs, {corpus index: program rows}, trace-generation counts)``.
    """
    texts = [p.text for p in prompts]
    cue_ids = cue_token_ids(engine, cue)
    stats = generate_traces(engine, store, texts, k=k, sampling=sampling, seed=seed, rose=rose,
                            mix_prompts=mix_prompts, progress=progress)
    flat, owner = [], []
    for p in prompts:
        traces = store.get(store.key(p.text, rose=rose, sampling=sampling, seed=seed))
        progs = [prog + list(ids) for prog in programs_for(engine, traces, rose=rose)[:k]
                 for ids in cue_ids]
        flat += progs
        owner += [p.index] * len(progs)
    programs, index = unique_programs(flat)
    rows: dict[int, list[int]] = {}
    for o, i in zip(owner, index.tolist()):
        rows.setdefault(o, []).append(i)
    return programs, rows, stats


def build_policy(*, stage: str, policy_name: str, policy_settings: dict, obs_dim: int,
                 engine=None, programs=None, rows=None, feedback_hidden: int = 256,
                 context: str = "latent", reader_hidden: int = 256, reader_anchors: int = 0,
                 reason_every: int = 10, dt: float = 0.1, seed: int = 0,
                 prompt_texts: dict[int, str] | None = None, rose: int = 8,
                 cue: str | list[str] = "",
                 feedback_rest: str = "", goal_tokens: int = 1, goal_init: str = "",
                 deep_goal: bool = False,
                 compute_dtype: str = "float32",
                 prefix_cache_gb: float | None = None, progress: bool = False) -> CompassPolicy:
    """A CompassPolicy for ``stage`` with backbone ``policy_name`` (sizes from the specs);
    ``context`` says how z enters the backbone (see :class:`CompassPolicy`).

    ``policy_name="language_only"`` (the ablation) also needs ``prompt_texts`` ({corpus
    index: command text}), the wrapper ``rose`` and the ``cue``: its programs are written
    at every reasoning step from the robots' states. ``feedback_rest`` is the text whose
    last token's embedding is ψ's rest token (``""``: f rests at 0, the paper's ψ).
    ``goal_tokens`` learned tokens follow f in each reasoning step (:class:`LMReasoner`);
    g starts at the embedding of ``goal_init``'s last token (``""``: a random direction);
    ``deep_goal`` also learns a vector of g's per layer (:mod:`~compass_rl.modules.goal_depth`).
    ``compute_dtype`` (``auto``, ``float32``, ``bfloat16``) is the autocast dtype of the
    backbone, the reader and ψ (:meth:`CompassPolicy.set_compute_dtype`).
    ``prefix_cache_gb`` bounds the stored programs' keys and values (None: every program is
    encoded up front; see :class:`~compass_rl.modules.prefix_cache.ProgramCache`).
    """
    if stage not in STAGES:
        raise ValueError(f"stage={stage!r} is unknown: choose one of {STAGES}")
    config = backbone_config(policy_name, policy_settings)
    if stage not in config.stages:
        raise ValueError(f"policy={policy_name} trains only in stage {' or '.join(config.stages)}"
                         f", not stage={stage}")
    if stage != "oracle" and context in CONTEXTS and context not in config.contexts:
        raise ValueError(f"policy={policy_name} takes context {' or '.join(config.contexts)}: "
                         f"pass context={config.contexts[0]}")
    language_only = isinstance(config, LanguageOnlyConfig)
    if language_only and not prompt_texts:
        raise ValueError("policy=language_only needs prompt_texts (the command of every prompt)")
    if stage == "oracle":
        backbone = make_backbone(config, context_dim=ORACLE_DIM, obs_dim=obs_dim)
        policy = CompassPolicy(backbone=backbone, stage=stage, reason_every=reason_every, dt=dt)
        policy.label = f"{stage}-{policy_name}"
        return policy.set_compute_dtype(resolve_dtype(compute_dtype))
    if engine is None or programs is None or rows is None:
        raise ValueError(f"stage={stage!r} needs an engine and its programs")
    if context not in CONTEXTS:
        raise ValueError(f"context={context!r} is unknown: choose one of {CONTEXTS}")
    width = ORACLE_DIM if context == "command" else engine.hidden_size
    backbone = make_backbone(config, context_dim=width, obs_dim=obs_dim)
    reasoner = LMReasoner(engine=engine, seed=seed, goal_tokens=goal_tokens,
                          goal_init=engine.token_embedding(goal_init) if goal_init else None,
                          deep_goal=deep_goal)
    if prefix_cache_gb is not None and not prefix_cache_gb > 0:
        raise ValueError(f"prefix_cache.budget_gb={prefix_cache_gb} is invalid: give a positive "
                         "size in GB, or null to store every program")
    reasoner.set_programs(programs, budget_bytes=None if prefix_cache_gb is None
                          else int(prefix_cache_gb * 1e9), progress=progress)
    psi = FeedbackAdapter(in_features=config.hidden, embedding_dim=engine.hidden_size,
                          token_norm=engine.embedding_norm(), hidden=feedback_hidden, seed=seed,
                          rest=engine.token_embedding(feedback_rest) if feedback_rest else None)
    reader = CommandReader(embedding_dim=engine.hidden_size, hidden=reader_hidden,
                           anchors=reader_anchors, seed=seed)
    describer = None
    if language_only:
        cue_ids = cue_token_ids(engine, cue)
        if len(cue_ids) > 1:
            raise ConfigError(f"policy=language_only writes one program per robot: give "
                              f"traces.cue one text, not {len(cue_ids)}")
        describer = NeighbourText(engine=engine, prompts=prompt_texts, config=config, rose=rose,
                                  cue_ids=cue_ids[0])
    policy = CompassPolicy(backbone=backbone, stage=stage, reasoner=reasoner, feedback=psi,
                           programs=ProgramTable(rows), reader=reader, context=context,
                           reason_every=reason_every, dt=dt, describer=describer)
    policy.label = f"{stage}-{policy_name}"  # how flights and reports name it
    policy.to(engine.device)  # backbone, reader and psi beside the LM
    return policy.set_compute_dtype(resolve_dtype(compute_dtype, engine.device))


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


#: how a fit's learning rate moves over its steps (the reader pretraining, the fold's
#: distillation): constant, or cosine-annealed to 0
FIT_SCHEDULES = ("constant", "cosine")


def check_schedule(schedule: str, key: str = "train.reader_schedule") -> None:
    """Refuse a schedule (config ``key``) that is not one of :data:`FIT_SCHEDULES`."""
    if schedule not in FIT_SCHEDULES:
        raise ConfigError(f"{key}={schedule!r} is unknown: choose one of {list(FIT_SCHEDULES)}")


def fit_schedule(opt: torch.optim.Optimizer, schedule: str, steps: int,
                 key: str = "train.reader_schedule"
                 ) -> torch.optim.lr_scheduler.LRScheduler | None:
    """The learning-rate schedule of a fit of ``steps`` steps (None: constant); ``key``
    names the setting in the error a wrong ``schedule`` raises."""
    check_schedule(schedule, key)
    if schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    return None


def pretrain_reader(policy: CompassPolicy, prompts: list[Prompt], *, steps: int, lr: float,
                    weight_decay: float = 1e-4, batch: int = 64, seed: int = 0,
                    schedule: str = "constant", kl_weight: float = 0.0, progress: bool = False,
                    on_step: Callable[[int], None] | None = None) -> list[float]:
    """Fit the goal token g and the :class:`CommandReader` to regress each training prompt's
    commanded velocity from z at f = rest, before any flight (the auxiliary task alone: no
    rollout, one LM step per sampled program). Each step draws ``batch`` programs, classes
    balanced (:func:`balance_classes`), at ``lr`` throughout (``schedule="constant"``) or
    cosine-annealed to 0 over the steps (``"cosine"``); the loss is the reader's
    :meth:`~compass_rl.modules.policy.CommandReader.error` (``kl_weight``: its anchor term);
    ``on_step(k)`` runs after the k-th (1-based).

    Returns:
        The loss of every step.
    """
    from tqdm.auto import tqdm

    check_schedule(schedule)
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
    anneal = fit_schedule(opt, schedule, steps)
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
        if anneal is not None:
            anneal.step()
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


def reader_fit_warning(losses: list[float], limit: float) -> str | None:
    """A one-line warning when a reader fit ends above ``limit`` (``train.reader_warn_loss``;
    0 or less: never), else None."""
    if not losses or limit <= 0 or reader_fit_loss(losses) <= limit:
        return None
    return (f"reader pretraining ended at {reader_fit_summary(losses)}, above "
            f"train.reader_warn_loss={limit:g}: "
            "g and the reader have not fitted their programs and will misread many commands; "
            "rerun with another seed, a train.goal_init token or more "
            "train.reader_pretrain_steps")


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


def draw_prompts(corpus, *, classes: list[str], split: str, per_class: int | None,
                 seed: int, sizes: dict[str, int | None] | None = None) -> list[Prompt]:
    """A seeded draw of ``per_class`` prompts of each class from ``split`` (None: all),
    balanced over the rose (:func:`balanced_pick`) and seeded per class (:func:`class_seed`);
    ``sizes`` overrides the count for the classes it names."""
    sizes = dict(sizes or {})
    unknown = sorted(set(sizes) - set(classes))
    if unknown:
        raise ConfigError(f"data.prompts_by_class names {unknown}, which are not in "
                          f"data.classes={classes}: name classes the run trains on")
    out = []
    for klass in classes:
        pool = corpus.select(split=split, klass=klass)
        if not pool:
            raise ValueError(f"class {klass!r} has no {split} prompts: vague and secondary are "
                             "test-only; train on the seven training classes")
        n = sizes.get(klass, per_class)
        if n is not None and (not isinstance(n, int) or n < 1):
            raise ConfigError(f"{klass} would draw {n!r} prompts: a per-class count is a whole "
                              "number of at least 1, or null for all of them")
        if n is not None and n < len(pool):
            pool = balanced_pick(pool, n, class_seed(seed, klass))
        out += pool
    return out


def run_prompts(cfg) -> tuple[list[Prompt], list[Prompt]]:
    """A run's training and validation prompts: ``data.prompts_per_class`` (or the class's
    entry in ``data.prompts_by_class``) and ``data.val_prompts_per_class`` of each class in
    ``data.classes``, seeded by ``seed``."""
    from compass_rl.corpus import build_corpus

    corpus = build_corpus(cfg.data.corpus_seed)
    classes = list(cfg.data.classes)
    by_class = cfg.data.get("prompts_by_class") or {}
    if not isinstance(by_class, Mapping):
        raise ConfigError(f"data.prompts_by_class={by_class} must map classes to counts, "
                          "e.g. data.prompts_by_class={numeric:960}")
    phrasings = cfg.data.get("phrasings_per_fleet", 1)
    if not isinstance(phrasings, int) or isinstance(phrasings, bool) or phrasings < 1:
        raise ConfigError(f"data.phrasings_per_fleet={phrasings!r} is invalid: use a whole "
                          "number >= 1 (1: every robot of a fleet reads the fleet's prompt)")
    return (draw_prompts(corpus, classes=classes, split="train",
                         per_class=cfg.data.prompts_per_class, seed=cfg.seed, sizes=by_class),
            draw_prompts(corpus, classes=classes, split="val",
                         per_class=cfg.data.val_prompts_per_class, seed=cfg.seed))


def init_weights_from(policy: CompassPolicy, path: str | Path) -> list[str]:
    """Copy every tensor of checkpoint ``path`` whose name and shape match; returns the
    names that did not.

    The backbone's input layer reads ``[context ‖ observation]``; when only the context's
    width changed (oracle → language), its observation columns and bias are still copied and
    the new context columns start at zero, so the backbone first flies as it learnt to with
    an all-zero command and the new context (z) gains influence as it learns. Random
    576-wide context columns drowned the observation and broke the flock apart (measured:
    32-60 fragments at N = 64 after 10 epochs). When the checkpoint's backbone read the
    command from a linear :class:`CommandReader` (``reader_hidden=0``) and this policy's
    backbone reads z (``context=latent``), the reader is folded into the z columns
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


def load_trained_policy(path: str | Path, *, commands, progress: bool = False,
                        rose: int | None = None, engine_dtype: str | None = None,
                        compute_dtype: str | None = None) -> CompassPolicy:
    """Rebuild a trained CompassPolicy from its checkpoint for flying ``commands``.

    The engine, backbone and stage come from the checkpoint's config; the thinking traces
    of every commanded prompt are read from the run's trace store, or sampled now (free
    text that is not in the corpus included: it is index -1 of the program table).
    ``rose`` overrides the multiple-choice wrapper the run trained with (16: the
    zero-shot 16-point rose). ``engine_dtype`` and ``compute_dtype`` fly it in another
    precision than it trained in (None: the checkpoint's).
    """
    from compass_rl.corpus import build_corpus
    from compass_rl.engines import EngineConfig, make_engine
    from compass_rl.envs.dynamics import OBS_DIM
    from compass_rl.config import dataclass_from_mapping
    from compass_rl.traces import SamplingConfig
    from compass_rl.builders import policy_kwargs

    state = load_checkpoint(path, expect=RUN_KEYS)
    cfg = state["config"]
    common = {**policy_kwargs(cfg), "obs_dim": OBS_DIM}
    if compute_dtype:
        common["compute_dtype"] = compute_dtype
    if cfg["stage"] == "oracle":
        policy = build_policy(**common)
    else:
        engine_cfg = {**cfg["engine"], **({"dtype": engine_dtype} if engine_dtype else {})}
        engine = make_engine(dataclass_from_mapping(EngineConfig, engine_cfg))
        traces = {**cfg["traces"], **({"rose": rose} if rose else {})}
        store = TraceStore(traces["dir"], engine=engine.identity)
        corpus = build_corpus(cfg["data"]["corpus_seed"])
        prompts = []
        for c in commands:
            found = corpus.find(c.text)
            prompts.append(found or Prompt(index=-1, klass="free", text=c.text, surface=c.text,
                                           template=-1, heading=c.heading, speed=c.speed,
                                           split="test", heldout_template=True))
        programs, rows, _ = load_programs(engine, store, prompts, k=traces["k"],
                                          sampling=SamplingConfig(**traces["sampling"]),
                                          seed=traces["seed"], rose=traces["rose"],
                                          cue=traces["cue"], progress=progress)
        policy = build_policy(**{**common, "rose": traces["rose"]}, engine=engine,
                              programs=programs, rows=rows,
                              prompt_texts={p.index: p.text for p in prompts}, progress=progress)
    policy.load_state_dict(state["policy"])
    return policy.eval()
