"""Building a COMPASS policy: the one path from a run config to a policy, for training, for
flying a checkpoint and for the released weights.

:func:`make_policy` goes engine → trace store → programs (P ‖ T ‖ cue of every prompt the
policy reads, sampled where the store lacks them) → :func:`build_policy` (backbone, reasoner,
ψ, reader) from a :class:`PolicySpec`, the policy's part of a run config;
:func:`load_trained_policy` builds the policy its checkpoint's config names and loads its
weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.config import ModelConfig, dataclass_from_mapping
from compass_rl.language.corpus import Prompt, build_corpus
from compass_rl.language.engines import EngineConfig, make_engine
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.errors import CheckpointError, ConfigError
from compass_rl.log import get_logger
from compass_rl.modules import (FeedbackAdapter, LanguageOnlyConfig, LMReasoner, NeighbourText,
                                make_backbone, unique_programs)
from compass_rl.modules.policy import STAGES, CompassPolicy, ProgramTable
from compass_rl.modules.reader import ORACLE_DIM, CommandReader
from compass_rl.modules.registry import backbone_config, backbone_name
from compass_rl.precision import resolve_dtype
from compass_rl.language.traces import SamplingConfig, TraceStore, generate_traces, programs_for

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
    ``mix_prompts``: see :func:`~compass_rl.language.traces.generate_traces`.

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


@dataclass(frozen=True)
class PolicySpec:
    """What a run config says about its policy: the stage, the backbone's config (one of
    ``BACKBONES``), the COMPASS model around it (:class:`~compass_rl.config.ModelConfig`),
    the control and reasoning periods, the programs' wrapper and cue, and the compute dtype
    (``auto``, ``float32``, ``bfloat16``) of the backbone, the reader and ψ."""

    stage: str
    backbone: Any
    model: ModelConfig = field(default_factory=ModelConfig)
    reason_every: int = 10
    dt: float = 0.1
    seed: int = 0
    rose: int = 8
    cue: Any = ""
    compute_dtype: str = "float32"

    @classmethod
    def from_config(cls, cfg: Mapping) -> "PolicySpec":
        """The spec a run config (resolved, or a checkpoint's) names.

        Raises:
            CheckpointError: the config lacks a key (a checkpoint of another version).
        """
        try:
            settings = dict(cfg["backbone"])
            return cls(stage=cfg["stage"], backbone=backbone_config(settings.pop("name"), settings),
                       model=ModelConfig.from_mapping(cfg["model"]),
                       reason_every=cfg["env"]["reason_every"], dt=cfg["env"]["dt"],
                       seed=cfg["seed"], rose=cfg["traces"]["rose"], cue=cfg["traces"]["cue"],
                       compute_dtype=cfg["compute_dtype"])
        except KeyError as err:
            raise CheckpointError(f"the run config lacks {err}: it was written by another "
                                  "version of compass_rl; retrain it with this one") from None


def build_policy(spec: PolicySpec, *, obs_dim: int, engine=None, programs=None, rows=None,
                 prompt_texts: dict[int, str] | None = None,
                 prefix_cache_gb: float | None = None, prefix_dir: str | None = None,
                 progress: bool = False) -> CompassPolicy:
    """The CompassPolicy ``spec`` describes (sizes from the specs): past the oracle stage
    with ``engine`` and its ``programs`` (``rows``: {corpus index: program rows}).

    ``backbone=language_only`` (the ablation) also needs ``prompt_texts`` ({corpus index:
    command text}): its programs are written at every reasoning step from the robots'
    states. ``prefix_cache_gb`` bounds the stored programs' keys and values (None: every
    program is encoded up front; see :class:`~compass_rl.modules.prefix_cache.ProgramCache`),
    and ``prefix_dir`` is where an unbounded cache is kept for the next policy of the same
    engine and programs (None: encoded here).
    """
    stage, config, model = spec.stage, spec.backbone, spec.model
    name = backbone_name(config)
    if stage not in STAGES:
        raise ValueError(f"stage={stage!r} is unknown: choose one of {STAGES}")
    if stage not in config.stages:
        raise ValueError(f"backbone={name} trains only in stage "
                         f"{' or '.join(config.stages)}, not stage={stage}")
    if stage != "oracle" and model.context not in config.contexts:
        raise ValueError(f"backbone={name} takes context {' or '.join(config.contexts)}: "
                         f"pass model.context={config.contexts[0]}")
    language_only = isinstance(config, LanguageOnlyConfig)
    if language_only and not prompt_texts:
        raise ValueError("backbone=language_only needs prompt_texts (the command of every prompt)")
    label = f"{stage}-{name}"  # how flights and reports name it
    if stage == "oracle":
        backbone = make_backbone(config, context_dim=ORACLE_DIM, obs_dim=obs_dim)
        policy = CompassPolicy(backbone=backbone, stage=stage, reason_every=spec.reason_every,
                               dt=spec.dt)
        policy.label = label
        return policy.set_compute_dtype(resolve_dtype(spec.compute_dtype))
    if engine is None or programs is None or rows is None:
        raise ValueError(f"stage={stage!r} needs an engine and its programs")
    width = ORACLE_DIM if model.context == "command" else engine.hidden_size
    backbone = make_backbone(config, context_dim=width, obs_dim=obs_dim)
    goal, feedback = model.goal, model.feedback
    reasoner = LMReasoner(engine=engine, seed=spec.seed, goal_tokens=goal.tokens,
                          goal_init=engine.token_embedding(goal.init) if goal.init else None,
                          deep_goal=goal.deep)
    if prefix_cache_gb is not None and not prefix_cache_gb > 0:
        raise ValueError(f"traces.cache_gb={prefix_cache_gb} is invalid: give a positive "
                         "size in GB, or null to store every program")
    reasoner.set_programs(programs, budget_bytes=None if prefix_cache_gb is None
                          else int(prefix_cache_gb * 1e9), progress=progress,
                          store_dir=prefix_dir)
    psi = FeedbackAdapter(in_features=config.hidden, embedding_dim=engine.hidden_size,
                          token_norm=engine.embedding_norm(), hidden=feedback.hidden,
                          seed=spec.seed,
                          rest=engine.token_embedding(feedback.rest) if feedback.rest else None)
    reader = CommandReader(embedding_dim=engine.hidden_size, hidden=model.reader.hidden,
                           anchors=model.reader.anchors, seed=spec.seed)
    describer = None
    if language_only:
        cue_ids = cue_token_ids(engine, spec.cue)
        if len(cue_ids) > 1:
            raise ConfigError(f"backbone=language_only writes one program per robot: give "
                              f"traces.cue one text, not {len(cue_ids)}")
        describer = NeighbourText(engine=engine, prompts=prompt_texts, config=config,
                                  rose=spec.rose, cue_ids=cue_ids[0])
    policy = CompassPolicy(backbone=backbone, stage=stage, reasoner=reasoner, feedback=psi,
                           programs=ProgramTable(rows), reader=reader, context=model.context,
                           reason_every=spec.reason_every, dt=spec.dt, describer=describer)
    policy.label = label
    policy.to(engine.device)  # backbone, reader and psi beside the LM
    return policy.set_compute_dtype(resolve_dtype(spec.compute_dtype, engine.device))


def make_policy(cfg: Mapping, *, obs_dim: int, prompts: list[Prompt],
                engine_dtype: str | None = None, compute_dtype: str | None = None,
                rose: int | None = None, prefix_dir: str | None = None,
                progress: bool = False) -> CompassPolicy:
    """The COMPASS policy of run config ``cfg`` (a plain mapping: a resolved run config or a
    checkpoint's), past the oracle stage with its engine and the programs of ``prompts``.

    Args:
        obs_dim: the env's observation width.
        prompts: every prompt the policy will read (free text as index -1).
        engine_dtype: the LM's precision instead of the config's (None: the config's).
        compute_dtype: the backbone's, reader's and ψ's autocast dtype instead of the config's.
        rose: the multiple-choice wrapper instead of the config's (16: the 16-point rose).
        prefix_dir: where the encoded programs are kept and read back (a training run's
            ``traces.prefix_dir``; never taken from ``cfg``, which may name another
            machine's folder); None: encoded here.
    """
    spec = PolicySpec.from_config(cfg)
    if compute_dtype:
        spec = replace(spec, compute_dtype=compute_dtype)
    if spec.stage == "oracle":
        return build_policy(spec, obs_dim=obs_dim)
    engine = make_engine(dataclass_from_mapping(
        EngineConfig, {**cfg["engine"], **({"dtype": engine_dtype} if engine_dtype else {})}))
    traces = {**cfg["traces"], **({"rose": rose} if rose else {})}
    store = TraceStore(traces["dir"], engine=engine.identity)
    programs, rows, stats = load_programs(
        engine, store, prompts, k=traces["k"],
        sampling=dataclass_from_mapping(SamplingConfig, traces["sampling"]), seed=traces["seed"],
        rose=traces["rose"], cue=traces["cue"], progress=progress)
    log.info(f"traces: {stats}; {len(programs)} programs")
    policy = build_policy(replace(spec, rose=traces["rose"]), obs_dim=obs_dim, engine=engine,
                          programs=programs, rows=rows,
                          prompt_texts={p.index: p.text for p in prompts},
                          prefix_cache_gb=traces.get("cache_gb"), prefix_dir=prefix_dir,
                          progress=progress)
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
