"""A training run's folder and settings: what a run may start with, what a resume may
change, and the config record written once a run is accepted."""

import math
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from compass_rl.checkpoint import flat_config
from compass_rl.errors import ConfigError, one_line
from compass_rl.config import ModelConfig
from compass_rl.inputs import check_memory, finite, flight_bytes, seed
from compass_rl.io import write_text_atomic
from compass_rl.log import get_logger
from compass_rl.precision import INT8, resolve_engine_dtype
from compass_rl.language.draws import PROMPT_DRAW

log = get_logger(__name__)

#: Settings a resumed run may change (``out_dir``: a moved run folder; ``traces.cache_gb``:
#: the programs' cache bound). They steer no training step, but ``train.epochs``, which
#: re-plans the schedule
#: (:func:`plan_resumed_schedule`).
RESUME_MAY_CHANGE = ("resume", "progress", "out_dir", "train.epochs", "logger.",
                     "traces.cache_gb", "traces.prefix_dir")

#: Counts of a training run that must be at least 1.
COUNTS = ("train.epochs", "train.updates_per_epoch", "checkpoint.every", "eval.every",
          "env.fleets", "env.reason_every", "buffer.capacity", "buffer.batch_slices",
          "buffer.slice_reasoning_steps", "eval.n_agents", "traces.k")


def check_counts(cfg: DictConfig) -> None:
    """Refuse a count below 1 (``train.epochs=0`` would train nothing and save nothing)."""
    for key in COUNTS:
        value = OmegaConf.select(cfg, key)
        if value is not None and (not isinstance(value, int) or value < 1):
            raise ConfigError(f"{key}={value} must be a whole number of at least 1")
    sizes = list(cfg.env.team_sizes)
    if not sizes or any(not isinstance(n, int) or n < 1 for n in sizes):
        raise ConfigError(f"env.team_sizes={sizes} must list fleet sizes of at least 1 robot")


#: What a training robot holds beside its flight, with an LM: z, f, pi and their gradients
#: through a slice (an upper bound for LMs up to 2048 wide).
TRAIN_BYTES_PER_ROBOT = 64 * 2 ** 10


def check_training_memory(cfg: DictConfig) -> None:
    """Refuse team sizes, fleets or an evaluation N whose flights would not fit in memory.

    Raises:
        ConfigError: the estimate and the memory available, in one line.
    """
    steps = round(finite(cfg.env.episode_seconds, "env.episode_seconds", above=0, unit="s")
                  / cfg.env.dt)
    per_robot = TRAIN_BYTES_PER_ROBOT if cfg.stage != "oracle" else 0
    need = sum(flight_bytes(n, cfg.env.fleets, steps, per_robot=per_robot)
               for n in cfg.env.team_sizes)
    final = finite(cfg.eval.final_duration, "eval.final_duration", at_least=0, unit="s")
    need += flight_bytes(cfg.eval.n_agents, 1, round(final / cfg.env.dt), per_robot=per_robot)
    check_memory(need, f"training fleets of {list(cfg.env.team_sizes)} robots x "
                       f"{cfg.env.fleets} and evaluation flights of {cfg.eval.n_agents}",
                 fix="give smaller env.team_sizes, env.fleets or eval.n_agents")


def check_run_config(cfg: DictConfig, *, stages: tuple[str, ...]) -> None:
    """Refuse a run config no training could start from (counts, stage, workers, a frozen
    backbone with nothing to take it from)."""
    check_counts(cfg)
    if cfg.stage not in stages:
        raise ConfigError(f"stage={cfg.stage!r} is unknown: choose one of {stages}")
    seed(cfg.seed)
    check_training_memory(cfg)
    if cfg.collector.workers < 0:
        raise ConfigError(f"collector.workers={cfg.collector.workers} is invalid: use 0 (collect "
                          "in this process) or the number of collector processes")
    try:
        model = ModelConfig.from_mapping(cfg.model)
        if cfg.stage != "oracle" and cfg.engine.dtype == INT8:  # every LM stage learns through it
            resolve_engine_dtype(INT8, gradients=True)  # refused: the int8 LM has no backward
    except ValueError as err:
        raise ConfigError(str(err)) from None
    eval_seed = cfg.eval.get("seed")
    if eval_seed is not None and (isinstance(eval_seed, bool) or not isinstance(eval_seed, int)
                                  or eval_seed < 0):
        raise ConfigError(f"eval.seed={eval_seed} must be a whole number of at least 0, or null "
                          "(the run's seed)")
    kl = cfg.loss.reader_kl_weight
    if isinstance(kl, bool) or not isinstance(kl, (int, float)) or kl < 0 or (
            kl > 0 and model.reader.anchors == 0):
        raise ConfigError(f"loss.reader_kl_weight={kl} must be a number >= 0, and 0 with "
                          f"model.reader.anchors=0 (got {model.reader.anchors})")
    for key in ("train.lr", "train.feedback_lr", "train.backbone_lr", "train.goal_lr",
                "pretrain.lr"):
        value = OmegaConf.select(cfg, key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or value < 0):
            raise ConfigError(f"{key}={value} must be a learning rate of at least 0")
    if cfg.loss.replay_z and (cfg.backbone.name != "language_only" or cfg.loss.aux_weight != 0):
        raise ConfigError("loss.replay_z=true trains the language-only ablation on the z its "
                          "collector stored: use it with backbone=language_only and "
                          f"loss.aux_weight=0 (got backbone={cfg.backbone.name}, "
                          f"aux_weight={cfg.loss.aux_weight})")
    if cfg.train.backbone_lr == 0 and (cfg.stage == "oracle" or not (cfg.init_from or cfg.resume)):
        raise ConfigError("train.backbone_lr=0 keeps a trained backbone: use it with "
                          "stage=language or loop and init_from=<an earlier stage's checkpoint>")


def _plain(value):
    """A config value as plain Python (a mapping as a dict), as a checkpoint stores it."""
    return OmegaConf.to_container(value) if isinstance(value, DictConfig) else value


def run_fingerprint(cfg: DictConfig, *, world_size: int) -> dict:
    """What a run's checkpoints must agree on to be resumed or continued: the settings that
    shape the data, the policy and its weights."""
    lm = cfg.stage != "oracle"
    part = OmegaConf.to_container
    traces = {k: v for k, v in part(cfg.traces).items() if k not in ("cache_gb", "prefix_dir")}
    return {"stage": cfg.stage, "backbone": part(cfg.backbone), "expert": part(cfg.expert),
            "classes": list(cfg.data.classes),
            "prompts_per_class": _plain(cfg.data.prompts_per_class),
            "team_sizes": list(cfg.env.team_sizes), "reason_every": cfg.env.reason_every,
            "engine": part(cfg.engine) if lm else None, "traces": traces if lm else None,
            "context": cfg.model.context if lm else None,
            "feedback_rest": cfg.model.feedback.rest if lm else None,
            "freeze_backbone": cfg.train.backbone_lr == 0,
            "compute_dtype": cfg.compute_dtype, "world_size": world_size,
            "prompt_draw": PROMPT_DRAW,
            # keys at their default are left out, so a fingerprint names only what was set
            # a separate backbone or goal rate adds an optimizer group: a resume must keep it
            **({"backbone_lr": True} if cfg.train.backbone_lr is not None else {}),
            **({"goal_lr": True} if lm and cfg.train.goal_lr is not None else {}),
            # g frozen and the buffer holding z: a resume must keep both
            **({"replay_z": True} if cfg.loss.replay_z else {}),
            # g's layer vectors are weights of their own
            **({"deep_goal": True} if lm and cfg.model.goal.deep else {})}


def open_run(cfg: DictConfig, checkpoints, *, fingerprint: dict) -> dict | None:
    """The checkpoint a ``resume=true`` run continues from (None: a new run).

    Raises:
        ConfigError: a new run in a folder that holds one, or a resume whose settings differ
            from the run's (nothing is overwritten either way).
    """
    out_dir = checkpoints.folder.parent
    if cfg.resume and not checkpoints.exists():  # killed before its first checkpoint
        log.info(f"no checkpoint in {out_dir} yet: starting the run")
        return None
    if not cfg.resume:
        if checkpoints.exists():
            raise ConfigError(f"{out_dir} already holds a run: pass resume=true to continue it "
                              "or choose another out_dir (nothing was overwritten)")
        return None
    check_scalar_logs(out_dir)
    resumed = checkpoints.resume(fingerprint=fingerprint, team_sizes=cfg.env.team_sizes)
    check_resumed_epochs(done=resumed["epoch"], epochs=cfg.train.epochs)
    changed = resume_changes(resumed["config"], OmegaConf.to_container(cfg, resolve=True))
    if changed:
        raise ConfigError(f"resume=true with settings that differ from the run's: {changed}; "
                          "resume with the run's settings (train.epochs may change) or start "
                          "a new out_dir with init_from= (nothing was overwritten)")
    return resumed


def check_scalar_logs(out_dir: Path) -> None:
    """Refuse to resume a run whose CSV scalar logs (``logs/scalars/*/*.csv``, appended to
    by the resumed run and read for its curves) are not text.

    Raises:
        ConfigError: the file, before any training.
    """
    for path in sorted((out_dir / "logs" / "scalars").glob("*/*.csv")):
        try:
            path.read_text()
        except (UnicodeDecodeError, OSError) as err:
            raise ConfigError(f"{path} is not a readable log ({one_line(err)[:80]}): delete or "
                              "repair it and resume again (the checkpoints hold the run; only "
                              "that curve's history is lost)") from None


def resume_changes(saved: dict, now: dict) -> list[str]:
    """The settings ``now`` changes against a checkpoint's ``saved`` config, as
    ``key: old -> new``, leaving out :data:`RESUME_MAY_CHANGE`."""
    old, new = flat_config(saved), flat_config(now)
    changed = []
    for key in sorted(set(old) | set(new)):
        if any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUME_MAY_CHANGE):
            continue
        if old.get(key) != new.get(key):
            changed.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r}")
    return changed


def check_resumed_epochs(*, done: int, epochs: int) -> None:
    """Refuse a resume whose ``train.epochs`` is below the ``done`` epochs it has trained.

    Raises:
        ConfigError: ``epochs`` < ``done``.
    """
    if epochs < done:
        raise ConfigError(f"train.epochs={epochs} is below the {done} epochs the checkpoint "
                          "has trained: resume with train.epochs >= that")


def plan_resumed_schedule(optimizer, scheduler, *, done: int, total: int) -> None:
    """Put a resumed run's cosine schedule (``torch.optim.lr_scheduler.CosineAnnealingLR``)
    on the curve over a new number of updates ``total``, after ``done`` updates: each
    learning rate steps to that curve's value at ``done``, and follows it from there, down
    to 0 at ``total`` (it never rises again)."""
    for group, base in zip(optimizer.param_groups, scheduler.base_lrs):
        group["lr"] = scheduler.eta_min + (base - scheduler.eta_min) * (
            1 + math.cos(math.pi * done / total)) / 2
    before = scheduler.T_max
    scheduler.T_max = total
    log.info(f"the cosine schedule now spans {total} updates (was {before}): the learning rate "
             f"continues at {optimizer.param_groups[0]['lr']:.3g} and falls to 0")


def claim_run_folder(out_dir: Path, cfg: DictConfig, *, resumed: bool) -> None:
    """Write the accepted run's config into ``out_dir/.hydra`` (hydra itself writes nothing
    into run folders): ``config.yaml`` and ``overrides.yaml`` of a new run, and nothing on a
    resume, so a refused or failed command leaves the folder as it was."""
    if resumed:
        return
    from hydra.core.hydra_config import HydraConfig

    folder = out_dir / ".hydra"
    folder.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder / "config.yaml", OmegaConf.to_yaml(cfg))
    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    write_text_atomic(folder / "overrides.yaml", OmegaConf.to_yaml(overrides))

