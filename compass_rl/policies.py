"""Building a COMPASS policy: the one path from a run config to a policy, for training, for
flying a checkpoint and for the released weights.

:func:`make_policy` goes engine → trace store → programs (P ‖ T ‖ cue of every prompt the
policy reads, sampled where the store lacks them) → :func:`build_policy` (backbone, reasoner,
ψ, reader); :func:`load_trained_policy` builds the policy its checkpoint's config names and
loads its weights. :func:`policy_kwargs` reads the policy's settings from a run config.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.config import dataclass_from_mapping
from compass_rl.corpus import Prompt, build_corpus
from compass_rl.engines import EngineConfig, make_engine
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.errors import CheckpointError, ConfigError
from compass_rl.log import get_logger
from compass_rl.modules import (FeedbackAdapter, LanguageOnlyConfig, LMReasoner, NeighbourText,
                                make_backbone, unique_programs)
from compass_rl.modules.policy import (CONTEXTS, ORACLE_DIM, STAGES, CommandReader,
                                       CompassPolicy, ProgramTable)
from compass_rl.modules.registry import backbone_config
from compass_rl.precision import resolve_dtype
from compass_rl.traces import SamplingConfig, TraceStore, generate_traces, programs_for

log = get_logger(__name__)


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


def policy_kwargs(cfg: Mapping) -> dict:
    """The :func:`build_policy` arguments a run config names: stage,
    backbone, context, reader, ψ, control period, wrapper and compute dtype. Training and
    flying a checkpoint both build their policy from this one mapping.

    Raises:
        CheckpointError: the config lacks a key (a checkpoint of another version).
    """
    try:
        policy, train, env = dict(cfg["policy"]), cfg["train"], cfg["env"]
        name = policy.pop("name")
        return dict(stage=cfg["stage"], policy_name=name, policy_settings=policy,
                    context=cfg["context"], feedback_hidden=train["feedback_hidden"],
                    reader_hidden=train["reader_hidden"], reader_anchors=train["reader_anchors"],
                    feedback_rest=train["feedback_rest"], reason_every=env["reason_every"],
                    goal_tokens=train.get("goal_tokens", 1), goal_init=train.get("goal_init", ""),
                    deep_goal=train.get("deep_goal", False),
                    dt=env["dt"], seed=cfg["seed"], compute_dtype=cfg["compute_dtype"],
                    rose=cfg["traces"]["rose"], cue=cfg["traces"]["cue"])
    except KeyError as err:
        raise CheckpointError(f"the run config lacks {err}: it was written by another version "
                              "of compass_rl; retrain it with this one") from None


def make_policy(cfg: Mapping, *, obs_dim: int, prompts: list[Prompt],
                engine_dtype: str | None = None, compute_dtype: str | None = None,
                rose: int | None = None, prefix_cache_gb: float | None = None,
                progress: bool = False) -> CompassPolicy:
    """The COMPASS policy of run config ``cfg`` (a plain mapping: a resolved run config or a
    checkpoint's), past the oracle stage with its engine and the programs of ``prompts``.

    Args:
        obs_dim: the env's observation width.
        prompts: every prompt the policy will read (free text as index -1).
        engine_dtype: the LM's precision instead of the config's (None: the config's).
        compute_dtype: the backbone's, reader's and ψ's autocast dtype instead of the config's.
        rose: the multiple-choice wrapper instead of the config's (16: the 16-point rose).
        prefix_cache_gb: bound on the stored programs' keys and values (None: all stored).
    """
    kwargs = policy_kwargs(cfg)
    if compute_dtype:
        kwargs["compute_dtype"] = compute_dtype
    if cfg["stage"] == "oracle":
        return build_policy(**kwargs, obs_dim=obs_dim)
    engine = make_engine(dataclass_from_mapping(
        EngineConfig, {**cfg["engine"], **({"dtype": engine_dtype} if engine_dtype else {})}))
    traces = {**cfg["traces"], **({"rose": rose} if rose else {})}
    store = TraceStore(traces["dir"], engine=engine.identity)
    programs, rows, stats = load_programs(
        engine, store, prompts, k=traces["k"],
        sampling=dataclass_from_mapping(SamplingConfig, traces["sampling"]), seed=traces["seed"],
        rose=traces["rose"], cue=traces["cue"], mix_prompts=bool(traces.get("mix_prompts", False)),
        progress=progress)
    log.info(f"traces: {stats}; {len(programs)} programs")
    policy = build_policy(**{**kwargs, "rose": traces["rose"]}, obs_dim=obs_dim, engine=engine,
                          programs=programs, rows=rows,
                          prompt_texts={p.index: p.text for p in prompts},
                          prefix_cache_gb=prefix_cache_gb, progress=progress)
    log.info(policy.reasoner.cache.plan.describe())
    return policy


def command_prompts(commands, corpus) -> list[Prompt]:
    """The prompt of each command: its corpus entry, or a free-text prompt (index -1)."""
    return [corpus.find(c.text) or Prompt(index=-1, klass="free", text=c.text, surface=c.text,
                                          template=-1, heading=c.heading, speed=c.speed,
                                          split="test", heldout_template=True)
            for c in commands]


def load_trained_policy(path: str | Path, *, commands, progress: bool = False,
                        rose: int | None = None, engine_dtype: str | None = None,
                        compute_dtype: str | None = None) -> CompassPolicy:
    """Rebuild a trained CompassPolicy from its checkpoint for flying ``commands``
    (:func:`make_policy` on the checkpoint's config, then its weights), in eval mode.

    The thinking traces of every commanded prompt are read from the run's trace store, or
    sampled now (free text that is not in the corpus included). ``rose``, ``engine_dtype``
    and ``compute_dtype`` fly it with another wrapper or precision than it trained with.
    """
    state = load_checkpoint(path, expect=RUN_KEYS)
    cfg = state["config"]
    prompts = ([] if cfg["stage"] == "oracle"
               else command_prompts(commands, build_corpus(cfg["data"]["corpus_seed"])))
    policy = make_policy(cfg, obs_dim=OBS_DIM, prompts=prompts, engine_dtype=engine_dtype,
                         compute_dtype=compute_dtype, rose=rose, progress=progress)
    policy.load_state_dict(state["policy"])
    return policy.eval()
